"""Training objectives: the env's gate-progress reward, or the MPC's tracking cost as a reward.

An objective is called after every env step with the step's result and the state before it, and
returns the reward [N] the learner sees; it is told about resets and can save its state.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from controllers.rl.config import ObjectiveConfig, TrackingRewardConfig
from sim.env import RacingEnv, StepResult
from sim.errors import BadInputError
from sim.quadrotor import QuadState

REFERENCE_COLUMNS = ("t_s", "p_x", "p_y", "p_z", "v_x", "v_y", "v_z")


class GateProgress:
    """The study's reward, computed by the env (coefficients in ``env.reward``)."""

    def reset(self, mask: Tensor | None, env: RacingEnv) -> None:
        pass

    def __call__(self, step: StepResult, before: QuadState, env: RacingEnv) -> Tensor:
        return step.reward

    def state(self) -> dict[str, Tensor]:
        return {}

    def load_state(self, state: dict[str, Tensor]) -> None:
        pass


class TrajectoryTracking:
    """Minus the quadratic tracking cost against a reference trajectory, plus crash/finish rewards."""

    def __init__(self, config: TrackingRewardConfig, env: RacingEnv) -> None:
        self.config = config
        ref = load_reference(config.reference)
        self.p_ref = torch.as_tensor(ref[:, 1:4], dtype=env.dtype)
        self.v_ref = torch.as_tensor(ref[:, 4:7], dtype=env.dtype)
        self.index = torch.zeros(env.num_envs, dtype=torch.long)
        self.events = env.config.reward
        self.dt_s = env.control_dt_s
        window = torch.arange(config.search_window)
        self.window = window

    def _nearest(self, p_world_m: Tensor, start: Tensor, window: Tensor) -> Tensor:
        m = self.p_ref.shape[0]
        candidates = (start[:, None] + window[None]) % m  # the reference is a closed lap
        d2 = (self.p_ref[candidates] - p_world_m[:, None]).square().sum(-1)
        return candidates.gather(1, d2.argmin(-1, keepdim=True))[:, 0]

    def reset(self, mask: Tensor | None, env: RacingEnv) -> None:
        everywhere = torch.arange(self.p_ref.shape[0])
        nearest = self._nearest(env.state.p_world_m, torch.zeros_like(self.index), everywhere)
        self.index = nearest if mask is None else torch.where(mask, nearest, self.index)

    def __call__(self, step: StepResult, before: QuadState, env: RacingEnv) -> Tensor:
        c = self.config
        state = env.state
        self.index = self._nearest(state.p_world_m, self.index, self.window)
        cost = (
            c.q_position * (state.p_world_m - self.p_ref[self.index]).square().sum(-1)
            + c.q_velocity * (state.v_world_mps - self.v_ref[self.index]).square().sum(-1)
            + c.r_rates * step.command[:, 1:].square().sum(-1)
        )
        crashed = (step.info.crash_reason != 0).to(cost.dtype)
        finished = step.info.success.to(cost.dtype)
        return -cost * self.dt_s + self.events.crash_reward * crashed + self.events.finish_reward * finished

    def state(self) -> dict[str, Tensor]:
        return {"index": self.index.clone()}

    def load_state(self, state: dict[str, Tensor]) -> None:
        self.index = state["index"].clone()


def make_reward(choice: ObjectiveConfig, env: RacingEnv) -> GateProgress | TrajectoryTracking:
    if choice.name == "trajectory_tracking":
        assert choice.tracking is not None  # checked by the config
        return TrajectoryTracking(choice.tracking, env)
    return GateProgress()


def load_reference(path: str | Path) -> np.ndarray:
    """A reference trajectory [M, 7] (t_s, p_world_m xyz, v_world_mps xyz) from .npz or .csv."""
    path = Path(path)
    if not path.is_file():
        raise BadInputError(f"reference trajectory file not found: {path}", where=str(path))
    if path.suffix == ".npz":
        with np.load(path) as data:
            missing = [c for c in ("t_s", "p_world_m", "v_world_mps") if c not in data]
            if missing:
                raise BadInputError(f"reference trajectory lacks arrays {missing}", where=str(path))
            ref = np.column_stack([data["t_s"], data["p_world_m"], data["v_world_mps"]])
    elif path.suffix == ".csv":
        with path.open() as handle:
            reader = csv.DictReader(handle)
            missing = [c for c in REFERENCE_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise BadInputError(f"reference trajectory lacks columns {missing}", where=f"{path}:1")
            ref = np.array([[float(row[c]) for c in REFERENCE_COLUMNS] for row in reader])
    else:
        raise BadInputError("reference trajectory must be .npz or .csv", where=str(path))
    if ref.ndim != 2 or ref.shape[0] < 2 or not np.isfinite(ref).all():
        raise BadInputError("reference trajectory needs >= 2 finite samples", where=str(path))
    return ref


def save_reference(path: str | Path, t_s: np.ndarray, p_world_m: np.ndarray, v_world_mps: np.ndarray) -> None:
    np.savez(path, t_s=t_s, p_world_m=p_world_m, v_world_mps=v_world_mps)
