"""PPO checkpoints: one torch file of tensors and plain values, loaded with ``weights_only=True``.

A checkpoint holds the networks and observation normaliser (``model``), the optimiser, the
counters, the config (JSON), the state of every env, the objective and every random generator:
enough to act (:func:`load_policy`) and to resume the same curve (``train(resume=path)``).
Writes go to a temporary name renamed into place, so a killed writer never leaves half a file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from controllers.rl.config import TrainConfig
from controllers.rl.policy import ActorCritic
from sim.env import RacingEnv
from sim.errors import BadInputError
from sim.race import RaceState

FORMAT = "racing-ppo-checkpoint/1"
FILE_NAME = "checkpoint.pt"


def save(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` to ``path`` (a file, or a directory that gets :data:`FILE_NAME`)."""
    path = Path(path)
    if path.is_dir() or not path.suffix:
        path.mkdir(parents=True, exist_ok=True)
        path = path / FILE_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def load(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        path = path / FILE_NAME
    if not path.is_file():
        raise BadInputError(f"no checkpoint at {path}", where=str(path))
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
        raise BadInputError(f"not a readable checkpoint: {exc}", where=str(path)) from exc
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise BadInputError(f"not a {FORMAT} file", where=str(path))
    return state


def policy_only(state: dict[str, Any]) -> dict[str, Any]:
    """The part of a checkpoint needed to act (networks, normaliser, config, counters): small, not resumable."""
    keep = ("format", "config", "model", "iteration", "env_steps", "elapsed_s")
    return {key: state[key] for key in keep} | {"resumable": False}


def config_of(state: dict[str, Any]) -> TrainConfig:
    return TrainConfig.model_validate_json(state["config"])


def check_compatible(state: dict[str, Any], config: TrainConfig) -> None:
    """Resuming needs the same env batch and networks (other fields, e.g. the budget, may change)."""
    if state.get("resumable") is False:
        raise BadInputError("this checkpoint holds a policy only and cannot resume training")
    saved = config_of(state)
    for name in ("env", "policy", "objective"):
        if getattr(saved, name) != getattr(config, name):
            raise BadInputError(f"checkpoint was trained with another {name} config", where=name)
    if saved.ppo.num_envs != config.ppo.num_envs or saved.ppo.rollout_steps != config.ppo.rollout_steps:
        raise BadInputError("checkpoint was trained with another num_envs / rollout_steps", where="ppo")


def load_policy(path: str | Path) -> tuple[ActorCritic, TrainConfig]:
    """The trained actor-critic (normaliser included) and its config, in eval mode."""
    state = load(path)
    config = config_of(state)
    return policy_of(state, config), config


def policy_of(state: dict[str, Any], config: TrainConfig) -> ActorCritic:
    """The actor-critic of a (policy-only or full) checkpoint's state, in eval mode."""
    model = ActorCritic(int(state["model"]["norm.mean"].shape[0]), config.policy)
    model.load_state_dict(state["model"])
    return model.eval()


def env_state(env: RacingEnv, observation: Tensor) -> dict[str, Any]:
    return {
        "params": [t.clone() for t in env.params],
        "quad": [t.clone() for t in env.state],
        "race": [t.clone() for t in env.race],
        "observation": observation.clone(),
        "generator": env.generator.get_state(),
        "buffer": None if env.buffer is None else env.buffer.state(),
    }


def restore_env(env: RacingEnv, state: dict[str, Any]) -> Tensor:
    params = list(state["params"])
    fields = env.model.params_type._fields
    if len(params) == len(fields) - 1 and fields[-1] == "lift_coef_s2pm2":  # written before 2026-12-24: no lift
        params.append(torch.zeros_like(params[0]))
    env.params = env.model.params_type(*params)
    env.state = env.model.state_type(*state["quad"])
    env.race = RaceState(*state["race"])
    env.generator.set_state(state["generator"])
    if env.buffer is not None and state["buffer"] is not None:
        env.buffer.load_state(state["buffer"])
    return state["observation"].clone()
