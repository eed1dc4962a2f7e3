"""gymnasium VectorEnv over the native batched RacingEnv (numpy in, numpy out)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from sim.config import RacingConfig
from sim.config_io import validate
from sim.env import RacingEnv
from sim.race import StepInfo


def _key(name: str) -> str:
    return name.lower().replace("_", "").replace("-", "")


_MODES = {_key(mode.value): mode for mode in AutoresetMode}


def _autoreset_mode(value: str | AutoresetMode) -> AutoresetMode:
    if isinstance(value, AutoresetMode):
        return value
    try:
        return _MODES[_key(value)]
    except (KeyError, AttributeError):
        raise ValueError(f"unknown autoreset_mode {value!r}; known: {', '.join(m.value for m in AutoresetMode)}") from None


def make_config(config: RacingConfig | dict | None, overrides: dict[str, Any], *,
                source: str = "DroneRacing-v0") -> RacingConfig:
    """A RacingConfig from a config (or dict) and keyword overrides (``track="split_s"``,
    ``physics={"delay_s": 0.04}``: nested fields merge into the config's), validated as every
    config is: :class:`~sim.errors.BadInputError` (a ValueError) naming each bad field."""
    if isinstance(config, RacingConfig):
        if not overrides:
            return config
        config = config.model_dump(mode="json")
    return validate(RacingConfig, _merged(dict(config or {}), overrides), source=source)


def _merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        out[key] = _merged(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
    return out


def info_dict(info: StepInfo) -> dict[str, np.ndarray]:
    return {name: value.cpu().numpy() for name, value in info._asdict().items()}


def _restarted_info(info: StepInfo, restart: torch.Tensor, env: RacingEnv) -> StepInfo:
    """Step info where the envs in ``restart`` show their fresh episode instead of a wasted step."""
    keep = ~restart
    nan = torch.full_like(info.pass_time_s, float("nan"))
    return StepInfo(
        t_s=env.t_s,
        next_gate=env.next_gate,
        gates_passed=env.gates_passed,
        laps_completed=env.race.laps_completed,
        gate_passed=info.gate_passed & keep,
        passed_gate=torch.where(keep, info.passed_gate, -1),
        pass_time_s=torch.where(keep, info.pass_time_s, nan),
        pass_speed_mps=torch.where(keep, info.pass_speed_mps, nan),
        pass_margin_m=torch.where(keep, info.pass_margin_m, nan),
        lap_completed=info.lap_completed & keep,
        lap_time_s=torch.where(keep, info.lap_time_s, nan),
        lap_timed=info.lap_timed & keep,
        crash_reason=torch.where(keep, info.crash_reason, 0),
        success=info.success & keep,
    )


class DroneRacingVectorEnv(VectorEnv):
    """``num_envs`` races stepped together; ``autoreset_mode`` is next_step, same_step or disabled
    (or gymnasium's AutoresetMode / its names, case-insensitive).

    In ``disabled`` mode reset envs with ``reset(options={"reset_mask": mask})``.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 64,
        config: RacingConfig | dict | None = None,
        *,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        seed: int | None = None,
        device: str = "cpu",
        compile: bool = False,  # noqa: A002
        **overrides: Any,
    ) -> None:
        self.config = make_config(config, overrides)
        self.env = RacingEnv(self.config, num_envs=num_envs, seed=seed, device=device, compile=compile)
        self.num_envs = num_envs
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (self.env.observation_dim,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._autoreset = np.zeros(num_envs, dtype=bool)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        mask = None
        if options and "reset_mask" in options:
            if self.autoreset_mode != AutoresetMode.DISABLED:
                raise ValueError("reset_mask is only for autoreset_mode 'disabled'")
            mask = torch.as_tensor(np.asarray(options["reset_mask"], dtype=bool))
        obs = self.env.reset(mask, seed=seed)
        if mask is None:
            self._autoreset[:] = False
        return obs.cpu().numpy(), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        action = torch.as_tensor(np.asarray(actions, dtype=np.float32))
        if self.autoreset_mode == AutoresetMode.NEXT_STEP and self._autoreset.any():
            # envs that finished last step are reset now and ignore their action
            restart = torch.as_tensor(self._autoreset)
            action = torch.where(restart[:, None], torch.zeros_like(action), action)
            result = self.env.step(action)
            obs = self.env.reset(restart)
            reward = torch.where(restart, 0.0, result.reward)
            terminated = result.terminated & ~restart
            truncated = result.truncated & ~restart
            result = result._replace(info=_restarted_info(result.info, restart, self.env))
        else:
            result = self.env.step(action)
            obs, reward, terminated, truncated = result.observation, result.reward, result.terminated, result.truncated
        info = info_dict(result.info)
        done = (terminated | truncated).cpu().numpy()
        obs_np = obs.cpu().numpy()
        if self.autoreset_mode == AutoresetMode.SAME_STEP and done.any():
            info["final_obs"] = obs_np.copy()
            info["_final_obs"] = done.copy()
            obs_np = self.env.reset(torch.as_tensor(done)).cpu().numpy()
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._autoreset = done
        return obs_np, reward.cpu().numpy(), terminated.cpu().numpy(), truncated.cpu().numpy(), info
