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
from sim.envs.render import TopDownRenderer
from sim.errors import BadInputError


class DroneRacingEnv(gym.Env):
    """One drone race. Observation: the study's 36 values (+ extras); action in [-1, 1]^4."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self, config: RacingConfig | dict | None = None, *, render_mode: str | None = None, **overrides: Any
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise BadInputError(f"unknown render_mode {render_mode!r}; known: {', '.join(self.metadata['render_modes'])} "
                                "(replay logged races in Rerun for 3-D)", where="DroneRacing-v0")
        self.config = make_config(config, overrides)
        self.env = RacingEnv(self.config, num_envs=1)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.env.observation_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.config.physics.control_hz}
        self._renderer: TopDownRenderer | None = None

    def render(self) -> np.ndarray | None:
        """``rgb_array``: a top-down [256, 256, 3] uint8 picture of the race (see sim/envs/render.py)."""
        if self.render_mode != "rgb_array":
            return None
        if self.env.state is None:
            raise gym.error.ResetNeeded("call reset() before render()")
        if self._renderer is None:
            self._renderer = TopDownRenderer(self.env.track)
        state = self.env.state
        return self._renderer.frame(state.p_world_m[0].cpu().numpy(), state.v_world_mps[0].cpu().numpy(),
                                    int(self.env.next_gate[0]))

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        obs = self.env.reset(seed=seed)
        if self._renderer is not None:
            self._renderer.reset()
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
