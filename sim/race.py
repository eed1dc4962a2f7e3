"""One control step of N races as a pure function: physics, gates, collisions, laps, reward.

    race_step(rules, physics_step, params, quad, race, action) -> RaceStepOutput

No hidden state and no host synchronisation, so ``torch.compile`` can fuse it whole with the
physics (``RacingEnv(compile=True)``). ``RacingEnv`` is the stateful shell around it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from sim import task
from sim.config import RewardConfig
from sim.quadrotor import QuadParams, QuadState, clip_command
from sim.task import CrashReason
from sim.track import TrackGeometry

MAX_SPEED_MPS = 150.0  # beyond this (or non-finite) a state is declared diverged
MAX_BODY_RATE_RADPS = 200.0


class RaceState(NamedTuple):
    """Per-env race bookkeeping, [N] each (last_action [N, 4])."""

    t_s: Tensor  # time since the env's reset (steps * control_dt_s, so it does not drift)
    steps: Tensor  # long: control steps since the env's reset
    next_gate: Tensor  # long: index of the gate to pass next
    gates_passed: Tensor  # long: gates passed since reset
    laps_completed: Tensor  # long
    lap_start_s: Tensor  # when the current lap began
    lap_timed: Tensor  # bool: the current lap began at the race start or at the end of a lap
    last_action: Tensor  # [N, 4]

    def where(self, mask: Tensor, other: RaceState) -> RaceState:
        return RaceState(
            *(torch.where(mask.view(-1, *([1] * (a.dim() - 1))), b, a) for a, b in zip(self, other, strict=True))
        )


class StepInfo(NamedTuple):
    """What happened in one control step, [N] each."""

    t_s: Tensor  # time since the env's reset, at the end of the step
    next_gate: Tensor  # index of the gate to pass next (after this step)
    gates_passed: Tensor  # gates passed since reset
    laps_completed: Tensor
    gate_passed: Tensor  # bool: a gate was passed in this step
    passed_gate: Tensor  # its index, -1 if none
    pass_time_s: Tensor  # interpolated time of the passage (nan if none)
    pass_speed_mps: Tensor
    pass_margin_m: Tensor  # distance of the crossing point inside the opening's edge
    lap_completed: Tensor  # bool
    lap_time_s: Tensor  # nan unless a lap was completed in this step
    lap_timed: Tensor  # bool: the lap began at the race start or at the end of a lap
    crash_reason: Tensor  # CrashReason values (0 = none)
    success: Tensor  # bool: the race is finished


class RaceStepOutput(NamedTuple):
    quad: QuadState
    race: RaceState
    observation: Tensor  # [N, D]
    reward: Tensor  # [N]
    terminated: Tensor  # [N] bool: crash or finished
    truncated: Tensor  # [N] bool: time limit
    info: StepInfo
    command: Tensor  # [N, 4] the command the actions mapped to (collective m/s^2, body rates rad/s), clipped


@dataclass(frozen=True)
class RaceRules:
    """The constants of a race: track, timing, reward and what the policy observes."""

    track: TrackGeometry
    control_dt_s: float
    collision_radius_m: float
    laps: int
    max_time_s: float
    reward: RewardConfig
    observation_extras: tuple[str, ...] = ()
    observation_frame: str = "world"


def observe(rules: RaceRules, quad: QuadState, race: RaceState) -> Tensor:
    obs = task.observe(rules.track, quad, race.next_gate, extras=rules.observation_extras, last_action=race.last_action,
                       frame=rules.observation_frame)
    return torch.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0)


def race_step(
    rules: RaceRules,
    physics_step: Callable[[QuadParams, QuadState, Tensor], QuadState],
    params: QuadParams,
    quad: QuadState,
    race: RaceState,
    action: Tensor,
) -> RaceStepOutput:
    """Advance N races by one control step under actions in [-1, 1]^4 (clipped here)."""
    track, dt = rules.track, rules.control_dt_s
    action = action.clamp(-1.0, 1.0)
    p0 = quad.p_world_m
    target = race.next_gate
    command = clip_command(params, task.action_to_command(params, action))
    quad = physics_step(params, quad, command)
    p1 = quad.p_world_m
    steps = race.steps + 1
    t0, t1 = race.t_s, steps.to(race.t_s.dtype) * dt

    # progress towards the gate that was the target when the step began
    centre = track.center_world_m[target]
    to_target_m = (centre - p1).norm(dim=-1)
    progress = (centre - p0).norm(dim=-1) - to_target_m

    # gates and collisions
    cross = task.gate_crossings(track, p0, p1, rules.collision_radius_m)
    target_1 = target[:, None]
    margin = cross.margin_m.gather(1, target_1)[:, 0]
    fraction = cross.fraction.gather(1, target_1)[:, 0]
    passed = cross.forward.gather(1, target_1)[:, 0] & (margin >= rules.collision_radius_m)
    finite = torch.isfinite(torch.cat(quad[:5], -1)).all(-1)
    speed = quad.v_world_mps.norm(dim=-1)
    diverged = ~finite | (speed > MAX_SPEED_MPS) | (quad.omega_body_radps.abs().amax(-1) > MAX_BODY_RATE_RADPS)
    crash = torch.zeros_like(target)
    for reason, hit in (
        (CrashReason.ARENA_BOUNDS, task.outside_arena(track, p1)),
        (CrashReason.GROUND, p1[:, 2] <= 0.0),
        (CrashReason.GATE_FRAME, cross.on_frame.any(-1)),
        (CrashReason.DIVERGED, diverged),
    ):  # later entries take precedence
        crash = torch.where(hit, int(reason), crash)
    crashed = crash != 0
    passed = passed & ~crashed

    nan = torch.full_like(t1, float("nan"))
    pass_time = torch.where(passed, t0 + fraction * dt, nan)
    lap_done = passed & (target == track.num_gates - 1)
    gates_passed = race.gates_passed + passed.long()
    success = gates_passed >= rules.laps * track.num_gates
    race_next = RaceState(
        t_s=t1,
        steps=steps,
        next_gate=torch.where(passed, (target + 1) % track.num_gates, target),
        gates_passed=gates_passed,
        laps_completed=race.laps_completed + lap_done.long(),
        lap_start_s=torch.where(lap_done, pass_time, race.lap_start_s),
        lap_timed=race.lap_timed | lap_done,
        last_action=action,
    )

    r = rules.reward
    if r.passage_refund:  # static (the config's): compiled steps keep one graph
        following = (target + 1) % track.num_gates
        centres = track.center_world_m
        refund = to_target_m + (centres[following] - centre).norm(dim=-1) - (centres[following] - p1).norm(dim=-1)
        progress = progress + torch.where(passed, refund, torch.zeros_like(refund))
    reward = (
        r.progress_coef * progress
        - r.bodyrate_coef * quad.omega_body_radps.norm(dim=-1)
        + r.gate_reward * passed.to(progress.dtype)
        + r.crash_reward * crashed.to(progress.dtype)
        + r.finish_reward * success.to(progress.dtype)
    )
    reward = torch.nan_to_num(reward, nan=r.crash_reward, posinf=r.crash_reward, neginf=r.crash_reward)
    terminated = crashed | success
    truncated = (t1 >= rules.max_time_s - 1e-6) & ~terminated
    info = StepInfo(
        t_s=t1,
        next_gate=race_next.next_gate,
        gates_passed=gates_passed,
        laps_completed=race_next.laps_completed,
        gate_passed=passed,
        passed_gate=torch.where(passed, target, -1),
        pass_time_s=pass_time,
        pass_speed_mps=torch.where(passed, speed, nan),
        pass_margin_m=torch.where(passed, margin, nan),
        lap_completed=lap_done,
        lap_time_s=torch.where(lap_done, pass_time - race.lap_start_s, nan),
        lap_timed=lap_done & race.lap_timed,
        crash_reason=crash,
        success=success,
    )
    return RaceStepOutput(quad, race_next, observe(rules, quad, race_next), reward, terminated, truncated, info, command)
