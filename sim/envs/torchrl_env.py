"""torchrl ``EnvBase`` over the native batched RacingEnv (``batch_size=[N]``).

Keys: ``observation`` [N, D], ``action`` [N, 4] in [-1, 1], ``reward`` [N, 1], ``done`` /
``terminated`` / ``truncated`` [N, 1], and per-step race events (``gate_passed``, ``lap_time_s``,
``crash_reason``, ``success``) [N, 1]. Partial resets follow torchrl: ``td["_reset"]`` [N, 1].
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from sim.config import RacingConfig
from sim.env import RacingEnv
from sim.envs.gym_vector import make_config

EVENT_KEYS = ("gate_passed", "lap_time_s", "crash_reason", "success")


class DroneRacingTorchRLEnv(EnvBase):
    """N races as one torchrl env."""

    batch_locked = True

    def __init__(
        self,
        config: RacingConfig | dict | None = None,
        *,
        num_envs: int = 256,
        seed: int | None = None,
        device: str = "cpu",
        compile: bool = False,  # noqa: A002
        **overrides: Any,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.config = make_config(config, overrides)
        self.racing_env = RacingEnv(self.config, num_envs=num_envs, seed=seed, device=device, compile=compile)
        n, dim = num_envs, self.racing_env.observation_dim
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, dim), dtype=torch.float32, device=device),
            gate_passed=Categorical(2, shape=(n, 1), dtype=torch.bool, device=device),
            lap_time_s=Unbounded(shape=(n, 1), dtype=torch.float32, device=device),
            crash_reason=Unbounded(shape=(n, 1), dtype=torch.int64, device=device),
            success=Categorical(2, shape=(n, 1), dtype=torch.bool, device=device),
            shape=(n,),
            device=device,
        )
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(n, 4), dtype=torch.float32, device=device)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(n, 1), dtype=torch.bool, device=device),
            terminated=Categorical(2, shape=(n, 1), dtype=torch.bool, device=device),
            truncated=Categorical(2, shape=(n, 1), dtype=torch.bool, device=device),
            shape=(n,),
            device=device,
        )

    def _events(self, info: Any | None) -> dict[str, torch.Tensor]:
        n = self.racing_env.num_envs
        if info is None:
            return {
                "gate_passed": torch.zeros(n, 1, dtype=torch.bool, device=self.device),
                "lap_time_s": torch.full((n, 1), float("nan"), device=self.device),
                "crash_reason": torch.zeros(n, 1, dtype=torch.int64, device=self.device),
                "success": torch.zeros(n, 1, dtype=torch.bool, device=self.device),
            }
        return {
            "gate_passed": info.gate_passed[:, None],
            "lap_time_s": info.lap_time_s[:, None].float(),
            "crash_reason": info.crash_reason[:, None].long(),
            "success": info.success[:, None],
        }

    def _reset(self, tensordict: TensorDictBase | None, **kwargs: Any) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(-1)
        obs = self.racing_env.reset(mask)
        n = self.racing_env.num_envs
        false = torch.zeros(n, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {"observation": obs.float(), "done": false, "terminated": false.clone(), "truncated": false.clone(), **self._events(None)},
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        result = self.racing_env.step(tensordict.get("action"))
        terminated = result.terminated[:, None]
        truncated = result.truncated[:, None]
        return TensorDict(
            {
                "observation": result.observation.float(),
                "reward": result.reward[:, None].float(),
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
                **self._events(result.info),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> int | None:
        if seed is not None:
            self.racing_env.generator.manual_seed(seed)
            self.racing_env.state = None  # a new seed restarts every race at the next reset
        return seed
