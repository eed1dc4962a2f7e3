"""The batched racing environment: a thin stateful shell around the pure physics and task.

``RacingEnv`` holds N envs in torch tensors and has no autoreset: ``reset(mask)`` restarts the
envs in ``mask``. The gymnasium and torchrl adapters (sim.envs) add their own reset semantics.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from sim import task
from sim.config import RacingConfig
from sim.drone import DroneSpec, load_drone
from sim.errors import InvalidActionError
from sim.initial_states import GatePassBuffer, sample_starts
from sim.models import MODELS
from sim.compiled import compile_step
from sim.quadrotor import QuadParams, QuadState, history_length, hover_state, make_params
from sim.randomization import randomize
from sim.task import CrashReason
from sim.track import TrackGeometry, load_track

MAX_SPEED_MPS = 150.0  # beyond this (or non-finite) a state is declared diverged
MAX_BODY_RATE_RADPS = 200.0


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


class StepResult(NamedTuple):
    observation: Tensor  # [N, D]
    reward: Tensor  # [N]
    terminated: Tensor  # [N] bool: crash or finished
    truncated: Tensor  # [N] bool: time limit
    info: StepInfo


class RacingEnv:
    """N drone races in lock-step on one device."""

    action_dim = 4

    def __init__(
        self,
        config: RacingConfig | None = None,
        *,
        num_envs: int = 1,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        compile: bool | str = False,  # noqa: A002 - mirrors torch.compile
    ) -> None:
        """``compile``: False (eager), True or "jit" (torch.compile), "aot" (AOTInductor, cached)."""
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.config = config if config is not None else RacingConfig()
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.dtype = dtype
        self.drone: DroneSpec = load_drone(self.config.drone)
        self.track = TrackGeometry.from_spec(load_track(self.config.track), device=self.device, dtype=dtype)
        physics = self.config.physics
        self.control_dt_s = physics.control_dt_s
        self.history = history_length(self.config.max_delay_s, self.control_dt_s)
        self.nominal_params = make_params(self.drone, num_envs, delay_s=physics.delay_s, device=self.device, dtype=dtype)
        mode = {False: "eager", True: "jit"}.get(compile, compile)  # type: ignore[call-overload]
        example = None
        if mode == "aot":
            probe = hover_state(self.nominal_params, torch.zeros(num_envs, 3, dtype=dtype, device=self.device),
                                torch.zeros(num_envs, dtype=dtype, device=self.device), history=self.history)
            example = (self.nominal_params, probe, probe.command_history[:, 0])
        self._physics_step = compile_step(
            MODELS.get(self.config.model),
            control_dt_s=self.control_dt_s,
            substeps=physics.substeps,
            integrator=physics.integrator,
            mode=mode,
            example=example,
        )
        init = self.config.initial_state
        self.buffer = (
            GatePassBuffer(init.buffer_capacity, dtype=dtype, device=self.device) if init.buffer_weight > 0 else None
        )
        self.observation_dim = task.observation_dim(self.config.observation.extras)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(0 if seed is None else seed)
        n = num_envs
        self.params: QuadParams = self.nominal_params
        self.state: QuadState = None  # type: ignore[assignment]  # set by reset()
        self.t_s = torch.zeros(n, dtype=dtype, device=self.device)
        self.next_gate = torch.zeros(n, dtype=torch.long, device=self.device)
        self.gates_passed = torch.zeros(n, dtype=torch.long, device=self.device)
        self.laps_completed = torch.zeros(n, dtype=torch.long, device=self.device)
        self.lap_start_s = torch.zeros(n, dtype=dtype, device=self.device)
        self.lap_timed = torch.zeros(n, dtype=torch.bool, device=self.device)
        self.last_action = torch.zeros(n, 4, dtype=dtype, device=self.device)
        self._needs_reset = True

    # -- reset ---------------------------------------------------------------------------------

    def reset(self, mask: Tensor | None = None, *, seed: int | None = None) -> Tensor:
        """Restart the envs in ``mask`` ([N] bool; all when None) and return every observation."""
        if seed is not None:
            self.generator.manual_seed(seed)
        if mask is None or self._needs_reset:
            mask = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        mask = mask.to(device=self.device, dtype=torch.bool).reshape(self.num_envs)
        new_params = randomize(self.nominal_params, self.config.randomize, self.generator)
        starts = sample_starts(
            self.config.initial_state, self.track, new_params, self.buffer, history=self.history, generator=self.generator
        )
        if self._needs_reset:
            self.params, self.state = new_params, starts.state
            self._needs_reset = False
        else:
            self.params = self.params.where(mask, new_params)
            self.state = self.state.where(mask, starts.state)
        zero = torch.zeros_like(self.t_s)
        self.t_s = torch.where(mask, zero, self.t_s)
        self.next_gate = torch.where(mask, starts.next_gate, self.next_gate)
        self.gates_passed = torch.where(mask, 0, self.gates_passed)
        self.laps_completed = torch.where(mask, 0, self.laps_completed)
        self.lap_start_s = torch.where(mask, zero, self.lap_start_s)
        self.lap_timed = torch.where(mask, starts.from_race_start, self.lap_timed)
        self.last_action = torch.where(mask[:, None], 0.0, self.last_action)
        return self.observe()

    def observe(self) -> Tensor:
        obs = task.observe(
            self.track, self.state, self.next_gate, extras=self.config.observation.extras, last_action=self.last_action
        )
        return torch.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0)

    # -- step ----------------------------------------------------------------------------------

    def step(self, action: Tensor) -> StepResult:
        """Apply actions in [-1, 1]^4 (clipped) to every env for one control step.

        Actions containing NaN or infinities are rejected with :class:`InvalidActionError` before
        anything changes, so they never reach the state.
        """
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        action = torch.as_tensor(action, dtype=self.dtype, device=self.device)
        if action.shape != (self.num_envs, 4):
            raise InvalidActionError(f"action must have shape ({self.num_envs}, 4), got {tuple(action.shape)}")
        bad = ~torch.isfinite(action).all(-1)
        if bool(bad.any()):
            envs = torch.nonzero(bad).flatten()[:8].tolist()
            raise InvalidActionError(f"non-finite action for envs {envs} (of {int(bad.sum())})")
        action = action.clamp(-1.0, 1.0)
        cfg, track = self.config, self.track
        command = task.action_to_command(self.params, action)
        p0 = self.state.p_world_m
        target = self.next_gate
        self.state = self._physics_step(self.params, self.state, command)
        p1 = self.state.p_world_m
        t0, t1 = self.t_s, self.t_s + self.control_dt_s
        self.t_s = t1

        # progress towards the gate that was the target when the step began
        centre = track.center_world_m[target]
        progress = (centre - p0).norm(dim=-1) - (centre - p1).norm(dim=-1)

        # gates and collisions
        cross = task.gate_crossings(track, p0, p1, self.drone.collision_radius_m)
        rows = torch.arange(self.num_envs, device=self.device)
        passed = cross.forward[rows, target] & (cross.margin_m[rows, target] >= self.drone.collision_radius_m)
        frame_hit = cross.on_frame.any(-1)
        finite = torch.isfinite(torch.cat(self.state[:5], -1)).all(-1)
        speed = self.state.v_world_mps.norm(dim=-1)
        diverged = ~finite | (speed > MAX_SPEED_MPS) | (self.state.omega_body_radps.abs().amax(-1) > MAX_BODY_RATE_RADPS)
        ground = p1[:, 2] <= 0.0
        walls = task.outside_arena(track, p1)
        crash = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        for reason, hit in (
            (CrashReason.ARENA_BOUNDS, walls),
            (CrashReason.GROUND, ground),
            (CrashReason.GATE_FRAME, frame_hit),
            (CrashReason.DIVERGED, diverged),
        ):  # later entries take precedence
            crash = torch.where(hit, int(reason), crash)
        crashed = crash != 0
        passed = passed & ~crashed

        nan = torch.full_like(t1, float("nan"))
        pass_time = torch.where(passed, t0 + cross.fraction[rows, target] * self.control_dt_s, nan)
        lap_done = passed & (target == track.num_gates - 1)
        lap_time = torch.where(lap_done, pass_time - self.lap_start_s, nan)
        lap_timed = self.lap_timed.clone()
        self.lap_start_s = torch.where(lap_done, pass_time, self.lap_start_s)
        self.lap_timed = self.lap_timed | lap_done
        self.gates_passed = self.gates_passed + passed.long()
        self.laps_completed = self.laps_completed + lap_done.long()
        self.next_gate = torch.where(passed, (target + 1) % track.num_gates, target)
        success = self.gates_passed >= cfg.laps * track.num_gates
        if self.buffer is not None and bool(passed.any()):
            self.buffer.add(self.state, self.next_gate, passed & ~success)

        r = cfg.reward
        reward = (
            r.progress_coef * progress
            - r.bodyrate_coef * self.state.omega_body_radps.norm(dim=-1)
            + r.gate_reward * passed.to(self.dtype)
            + r.crash_reward * crashed.to(self.dtype)
            + r.finish_reward * success.to(self.dtype)
        )
        reward = torch.nan_to_num(reward, nan=r.crash_reward, posinf=r.crash_reward, neginf=r.crash_reward)
        terminated = crashed | success
        truncated = (t1 >= cfg.max_time_s - 1e-6) & ~terminated
        self.last_action = action
        info = StepInfo(
            t_s=t1,
            next_gate=self.next_gate,
            gates_passed=self.gates_passed,
            laps_completed=self.laps_completed,
            gate_passed=passed,
            passed_gate=torch.where(passed, target, -1),
            pass_time_s=pass_time,
            pass_speed_mps=torch.where(passed, speed, nan),
            pass_margin_m=torch.where(passed, cross.margin_m[rows, target], nan),
            lap_completed=lap_done,
            lap_time_s=lap_time,
            lap_timed=lap_done & lap_timed,
            crash_reason=crash,
            success=success,
        )
        return StepResult(self.observe(), reward, terminated, truncated, info)
