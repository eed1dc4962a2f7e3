"""A single-race gymnasium Env (``gymnasium.make("DroneRacing-v0", ...)``) over a one-env RacingEnv."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from sim.config import RacingConfig
from sim.env import RacingEnv
from sim.envs.gym_vector import make_config


class DroneRacingEnv(gym.Env):
    """One drone race. Observation: the study's 36 values (+ extras); action in [-1, 1]^4."""

    metadata = {"render_modes": []}

    def __init__(
        self, config: RacingConfig | dict | None = None, *, render_mode: str | None = None, **overrides: Any
    ) -> None:
        if render_mode is not None:
            raise ValueError("DroneRacing-v0 has no render modes; replay logged races in Rerun instead")
        self.config = make_config(config, overrides)
        self.env = RacingEnv(self.config, num_envs=1)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.env.observation_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        obs = self.env.reset(seed=seed)
        return obs[0].numpy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        result = self.env.step(torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(1, 4))
        # event fields (pass_*, lap_time_s) are NaN in steps without the event: leave them out
        info = {name: value[0].item() for name, value in result.info._asdict().items()}
        info = {name: value for name, value in info.items() if not (isinstance(value, float) and math.isnan(value))}
        return (
            result.observation[0].numpy(),
            float(result.reward[0]),
            bool(result.terminated[0]),
            bool(result.truncated[0]),
            info,
        )
