"""Fly N races of one controller in one batched env and summarise each (the evaluation loop)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from controllers.base import Controller, ControllerInput
from datasets.sim_source import RolloutLogger
from sim.env import RacingEnv
from sim.task import CrashReason


@dataclass
class RaceSummary:
    """The outcome of one race."""

    index: int
    success: bool = False
    crash_reason: str = "none"
    truncated: bool = False
    duration_s: float = 0.0
    gates_passed: int = 0
    lap_times_s: list[float] = field(default_factory=list)
    max_speed_mps: float = 0.0
    min_gate_margin_m: float = math.inf

    @property
    def outcome(self) -> str:
        return "finished" if self.success else ("timeout" if self.truncated else f"crash: {self.crash_reason}")


def fly_races(
    env: RacingEnv, controller: Controller, *, seed: int | None = None, logger: RolloutLogger | None = None
) -> list[RaceSummary]:
    """Reset every env of ``env``, fly until each race ends, and summarise them.

    Each env flies exactly one race (no autoreset); the loop ends when all have terminated or
    been truncated. With a ``logger`` (one rollout file per env) every step is streamed to MCAP.
    """
    obs = env.reset(seed=seed)
    controller.reset()
    if logger is not None:
        logger.log_reset(env.state, env.params)
    n = env.num_envs
    summaries = [RaceSummary(index=i) for i in range(n)]
    done = torch.zeros(n, dtype=torch.bool)
    max_speed = torch.zeros(n)
    min_margin = torch.full((n,), math.inf)
    max_steps = int(math.ceil(env.config.max_time_s / env.control_dt_s)) + 1
    for _ in range(max_steps):
        action = controller.act(ControllerInput(obs, env.state, env.next_gate, env.t_s))
        result = env.step(action)
        obs, info, live = result.observation, result.info, ~done
        if logger is not None:
            logger.log_step(env.state, env.params, result.command, result.reward, info, getattr(controller, "diagnostics", None))
        speed = env.state.v_world_mps.norm(dim=-1)
        max_speed = torch.where(live, torch.maximum(max_speed, speed), max_speed)
        margin = torch.where(info.gate_passed & live, info.pass_margin_m, torch.full_like(min_margin, math.inf))
        min_margin = torch.minimum(min_margin, margin)
        for i in torch.nonzero(info.lap_completed & info.lap_timed & live).flatten().tolist():
            summaries[i].lap_times_s.append(float(info.lap_time_s[i]))
        ended = (result.terminated | result.truncated) & live
        for i in torch.nonzero(ended).flatten().tolist():
            s = summaries[i]
            s.success = bool(info.success[i])
            s.crash_reason = CrashReason(int(info.crash_reason[i])).label
            s.truncated = bool(result.truncated[i])
            s.duration_s = float(info.t_s[i])
            s.gates_passed = int(info.gates_passed[i])
            s.max_speed_mps = float(max_speed[i])
            s.min_gate_margin_m = float(min_margin[i])
        if logger is not None and bool(ended.any()):
            index = torch.nonzero(ended).flatten()
            logger.end(index.numpy(), outcome=["timeout" if result.truncated[i] else "" for i in index.tolist()])
        done |= ended
        if bool(done.all()):
            break
    if logger is not None:
        logger.close()
    return summaries
