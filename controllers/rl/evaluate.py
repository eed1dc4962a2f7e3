"""Evaluation: a policy flown from N initial states, one rollout each, results per rollout.

    results = evaluate(policy, env_config, num_starts=50, seed=0)   # deterministic (mean action)
    summary = summarize(results)

``policy`` maps observations [N, D] to actions [N, 4]: a :class:`DeterministicPolicy`, an exported
TorchScript module, or (``deterministic=False``) an :class:`ActorCritic` whose actor samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from sim.config import RacingConfig
from sim.env import RacingEnv
from sim.task import CrashReason

if TYPE_CHECKING:
    from controllers.rl.config import TrainConfig


@dataclass(frozen=True)
class RolloutResult:
    start: int  # index of the initial state
    success: bool  # finished the configured laps without crashing
    crash_reason: str  # "none", "gate_frame", "ground", "arena_bounds", "diverged"; else "timeout" or "stalled"
    gates_passed: int
    duration_s: float
    lap_times_s: tuple[float, ...]  # timed laps, in order


@dataclass(frozen=True)
class EvalSummary:
    n: int
    success_rate: float
    mean_lap_time_s: float  # over all timed laps of all rollouts (nan if none)
    best_lap_time_s: float
    mean_gates_passed: float
    crash_rate: float

    def metrics(self) -> dict[str, Any]:
        return dict(self.__dict__)


@torch.no_grad()
def evaluate(
    policy: nn.Module,
    env_config: RacingConfig,
    *,
    num_starts: int,
    seed: int = 0,
    deterministic: bool = True,
    stall_timeout_s: float | None = None,
    compile: bool = False,  # noqa: A002 - RacingEnv's argument
) -> list[RolloutResult]:
    """Fly ``policy`` once from each of ``num_starts`` initial states drawn (seeded) from ``env_config``.

    ``stall_timeout_s``: a rollout that passes no gate for this long is stopped as "stalled" (a
    hovering policy would otherwise fly out the whole time limit). ``compile``: torch.compile the
    env step (~10x faster for a few dozen envs; free when an env of the same rules already compiled
    it in this process, as the training env has, else ~60 s once per machine).
    """
    env = RacingEnv(env_config, num_envs=num_starts, seed=seed, compile=compile)
    obs = env.reset()
    active = torch.ones(num_starts, dtype=torch.bool)
    outcome = torch.zeros(num_starts, dtype=torch.long)
    success = torch.zeros(num_starts, dtype=torch.bool)
    gates = torch.zeros(num_starts, dtype=torch.long)
    duration = torch.zeros(num_starts)
    stalled = torch.zeros(num_starts, dtype=torch.bool)
    last_gate_s = torch.zeros(num_starts)
    laps: list[list[float]] = [[] for _ in range(num_starts)]
    sampler = getattr(policy, "actor", None)
    max_steps = int(math.ceil(env_config.max_time_s * env_config.physics.control_hz)) + 1
    with set_exploration_type(ExplorationType.RANDOM):
        for _ in range(max_steps):
            if deterministic or sampler is None:
                action = policy(obs)
            else:
                action = sampler(TensorDict(observation=obs, batch_size=[num_starts]))["action"]
            step = env.step(action)
            info = step.info
            timed = info.lap_completed & info.lap_timed & active
            for i in torch.nonzero(timed).flatten().tolist():
                laps[i].append(float(info.lap_time_s[i]))
            last_gate_s = torch.where(info.gate_passed, info.t_s, last_gate_s)
            stall = (info.t_s - last_gate_s >= stall_timeout_s) if stall_timeout_s else torch.zeros_like(active)
            stalled |= stall & active & ~(step.terminated | step.truncated)
            done = (step.terminated | step.truncated | stall) & active
            if bool(done.any()):
                outcome[done] = info.crash_reason[done]
                success[done] = info.success[done]
                gates[done] = info.gates_passed[done]
                duration[done] = info.t_s[done]
                active &= ~done
            if not bool(active.any()):
                break
            obs = step.observation
    labels = {int(r): r.label for r in CrashReason}
    return [
        RolloutResult(
            start=i,
            success=bool(success[i]),
            crash_reason=_reason(labels, int(outcome[i]), bool(success[i]), bool(stalled[i])),
            gates_passed=int(gates[i]),
            duration_s=float(duration[i]),
            lap_times_s=tuple(laps[i]),
        )
        for i in range(num_starts)
    ]


def _reason(labels: dict[int, str], outcome: int, success: bool, stalled: bool) -> str:
    if outcome or success:
        return labels[outcome]
    return "stalled" if stalled else "timeout"


def summarize(results: list[RolloutResult]) -> EvalSummary:
    n = len(results)
    laps = [t for r in results for t in r.lap_times_s]
    nan = float("nan")
    return EvalSummary(
        n=n,
        success_rate=sum(r.success for r in results) / n if n else nan,
        mean_lap_time_s=sum(laps) / len(laps) if laps else nan,
        best_lap_time_s=min(laps) if laps else nan,
        mean_gates_passed=sum(r.gates_passed for r in results) / n if n else nan,
        crash_rate=sum(r.crash_reason not in ("none", "timeout", "stalled") for r in results) / n if n else nan,
    )


KEPT_SUCCESS = 0.95
"""The success rate a policy needs at each of ``eval.kept_delays_s`` to be kept (the issue's bar)."""


def success_by_delay(policy: nn.Module, config: TrainConfig, delays_s: list[float] | None = None) -> dict[str, float]:
    """``policy`` flown from the evaluation's starts (``config.eval``: the same seeded starts as the
    evaluations during training) at each actuation delay, by default ``config.eval.kept_delays_s``:
    the success rate by delay, keyed ``"20ms"``."""
    delays = config.eval.kept_delays_s if delays_s is None else delays_s
    return {f"{round(d * 1000)}ms": summarize(evaluate(policy, config.evaluation_env_at(d), num_starts=config.eval.num_starts,
                                                       seed=config.eval.seed, stall_timeout_s=config.eval.stall_timeout_s,
                                                       compile=config.eval_compile)).success_rate for d in delays}


def robust(success: dict[str, float]) -> bool:
    """Whether every delay of :func:`success_by_delay`'s answer passes :data:`KEPT_SUCCESS`."""
    return all(rate >= KEPT_SUCCESS for rate in success.values())
