"""The batched racing environment: a thin stateful shell around the pure physics and race step.

``RacingEnv`` holds N envs in torch tensors and has no autoreset: ``reset(mask)`` restarts the
envs in ``mask``. The gymnasium and torchrl adapters (sim.envs) add their own reset semantics.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch
from torch import Tensor

from sim import task
from sim.compiled import compile_step, jit
from sim.config import RacingConfig
from sim.drone import DroneSpec, load_drone
from sim.errors import BadInputError, InvalidActionError
from sim.initial_states import GatePassBuffer, ReferenceStarts, sample_starts
from sim.models import MODELS
from sim.quadrotor import QuadParams, QuadState, history_length, hover_state
from sim.race import RaceRules, RaceState, StepInfo, observe, race_step
from sim.randomization import randomize
from sim.track import TrackGeometry, load_track

__all__ = ["RacingEnv", "StepInfo", "StepResult"]


class StepResult(NamedTuple):
    observation: Tensor  # [N, D]
    reward: Tensor  # [N]
    terminated: Tensor  # [N] bool: crash or finished
    truncated: Tensor  # [N] bool: time limit
    info: StepInfo
    command: Tensor  # [N, 4] the applied command (collective m/s^2, body rates rad/s) before the delay line


COMPILE_BACKEND = "inductor"
"""torch.compile's backend for ``compile=True`` (tests trace with "eager": Dynamo's guards, no Inductor)."""


class RacingEnv:
    """N drone races in lock-step on one device.

    ``compile``: False (eager), True or "jit" (torch.compile of the whole race step, physics and
    task fused, for any number of envs: ~60-75 s once per machine at 8 substeps, then cached by
    Inductor; envs of the same rules in one process share it), "aot" (the physics ahead-of-time
    compiled and cached on disk, the task eager: the one-drone real-time path).
    """

    action_dim = 4

    def __init__(
        self,
        config: RacingConfig | None = None,
        *,
        num_envs: int = 1,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        compile: bool | str = False,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        mode = {False: "eager", True: "jit"}.get(compile, compile)  # type: ignore[call-overload]
        if mode not in ("eager", "jit", "aot"):
            raise ValueError(f"unknown compile mode {compile!r}; known: False, True, 'jit', 'aot'")
        self.config = config if config is not None else RacingConfig()
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.dtype = dtype
        self.drone: DroneSpec = load_drone(self.config.drone)
        self.track = TrackGeometry.from_spec(load_track(self.config.track), device=self.device, dtype=dtype)
        physics = self.config.physics
        self.control_dt_s = physics.control_dt_s
        self.history = history_length(self.config.max_delay_s, self.control_dt_s)
        self.model = MODELS.get(self.config.model)
        self.nominal_params = self.model.make_params(self.drone, num_envs, delay_s=physics.delay_s, device=self.device, dtype=dtype)
        self.rules = RaceRules(
            track=self.track,
            control_dt_s=self.control_dt_s,
            collision_radius_m=self.drone.collision_radius_m,
            laps=self.config.laps,
            max_time_s=self.config.max_time_s,
            reward=self.config.reward,
            observation_extras=self.config.observation.extras,
            observation_frame=self.config.observation.frame,
        )
        example = None
        if mode == "aot":
            zeros = torch.zeros(num_envs, 3, dtype=dtype, device=self.device)
            probe = self.model.initial_state(hover_state(self.nominal_params, zeros, zeros[:, 0], history=self.history),
                                             self.nominal_params)
            example = (self.nominal_params, probe, probe.command_history[:, 0])
        physics_step = compile_step(
            self.model.step,
            control_dt_s=self.control_dt_s,
            substeps=physics.substeps,
            integrator=physics.integrator,
            mode="aot" if mode == "aot" else "eager",
            example=example,
        )
        step_fn = functools.partial(race_step, self.rules, physics_step)
        self._physics_step = physics_step  # eager or AOT; under jit it is compiled fused into the race step
        self._race_step = (jit(step_fn, backend=COMPILE_BACKEND, vectorise=self.model.vectorised_compile)
                           if mode == "jit" else step_fn)
        self._mark_batch_dynamic = mode == "jit"  # at the first step; see step()
        init = self.config.initial_state
        self.buffer = (
            GatePassBuffer(init.buffer_capacity, dtype=dtype, device=self.device) if init.buffer_weight > 0 else None
        )
        self.reference_starts = None
        if init.reference_weight > 0:
            if init.reference == "planned":
                raise BadInputError("initial_state.reference 'planned' is resolved to the plan's file by the trainer "
                                    "(controllers.rl.plans.resolve_plans) before the env is built; give an .npz file here",
                                    where="initial_state.reference")
            self.reference_starts = ReferenceStarts.from_file(
                init.reference, self.track, dtype=dtype, device=self.device, noise_m=init.reference_noise_m,
                velocity_noise_mps=init.reference_velocity_noise_mps)
        self.observation_dim = task.observation_dim(self.config.observation.extras)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(0 if seed is None else seed)
        self.params: QuadParams = self.nominal_params
        self.state: QuadState | None = None
        self.race: RaceState | None = None

    # -- views of the race state -------------------------------------------------------------------

    @property
    def t_s(self) -> Tensor:
        return self.race.t_s

    @property
    def next_gate(self) -> Tensor:
        return self.race.next_gate

    @property
    def gates_passed(self) -> Tensor:
        return self.race.gates_passed

    @property
    def lap_timed(self) -> Tensor:
        return self.race.lap_timed

    # -- reset -------------------------------------------------------------------------------------

    def reset(self, mask: Tensor | None = None, *, seed: int | None = None) -> Tensor:
        """Restart the envs in ``mask`` ([N] bool; all when None) and return every observation."""
        if seed is not None:
            self.generator.manual_seed(seed)
        first = self.state is None or self.race is None
        new_params = randomize(self.nominal_params, self.config.randomize, self.generator)
        starts = sample_starts(
            self.config.initial_state, self.track, new_params, self.buffer, history=self.history, generator=self.generator,
            extend_state=self.model.extend_state, reference=self.reference_starts,
        )
        n, zero = self.num_envs, torch.zeros(self.num_envs, dtype=self.dtype, device=self.device)
        fresh = RaceState(
            t_s=zero,
            steps=torch.zeros(n, dtype=torch.long, device=self.device),
            next_gate=starts.next_gate,
            gates_passed=torch.zeros(n, dtype=torch.long, device=self.device),
            laps_completed=torch.zeros(n, dtype=torch.long, device=self.device),
            lap_start_s=zero.clone(),  # not t_s itself: compiled steps guard on which inputs alias
            lap_timed=starts.from_race_start,
            last_action=torch.zeros(n, 4, dtype=self.dtype, device=self.device),
        )
        if first or mask is None:
            self.params, self.state, self.race = new_params, starts.state, fresh
        else:
            mask = mask.to(device=self.device, dtype=torch.bool).reshape(n)
            self.params = self.params.where(mask, new_params)
            self.state = self.state.where(mask, starts.state)
            self.race = self.race.where(mask, fresh)
        return self.observe()

    def observe(self) -> Tensor:
        return observe(self.rules, self.state, self.race)

    # -- step --------------------------------------------------------------------------------------

    def step(self, action: Tensor) -> StepResult:
        """Apply actions in [-1, 1]^4 (clipped) to every env for one control step.

        Actions containing NaN or infinities are rejected with :class:`InvalidActionError` before
        anything changes, so they never reach the state.
        """
        if self.state is None or self.race is None:
            raise RuntimeError("call reset() before step()")
        action = torch.as_tensor(action, dtype=self.dtype, device=self.device)
        if action.shape != (self.num_envs, 4):
            raise InvalidActionError(f"action must have shape ({self.num_envs}, 4), got {tuple(action.shape)}")
        bad = ~torch.isfinite(action).all(-1)
        if bool(bad.any()):
            envs = torch.nonzero(bad).flatten()[:8].tolist()
            raise InvalidActionError(f"non-finite action for envs {envs} (of {int(bad.sum())})")
        if self._mark_batch_dynamic:
            # compiled for any number of envs: another env with the same rules (an evaluation's 50
            # envs beside training's 4096) then reuses this compilation instead of paying its own
            for t in (*self.params, *self.state, *self.race, action):
                torch._dynamo.maybe_mark_dynamic(t, 0)
            self._mark_batch_dynamic = False
        out = self._race_step(self.params, self.state, self.race, action)
        self.state, self.race = out.quad, out.race
        if self.buffer is not None:
            keep = out.info.gate_passed & ~out.info.success
            if bool(keep.any()):
                self.buffer.add(self.state, self.race.next_gate, keep)
        return StepResult(out.observation, out.reward, out.terminated, out.truncated, out.info, out.command)
