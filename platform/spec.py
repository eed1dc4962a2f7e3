"""The submission schema: one YAML file describes an experiment (train, evaluate, flight jobs).

Composed from the configs the other packages own: training jobs carry overrides of
:class:`controllers.rl.config.TrainConfig`, evaluations and flights of
:class:`sim.config.RacingConfig`. Unknown keys are rejected everywhere; every error names the file,
line and field path (:func:`load_spec`). Nothing here talks to Ray.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from controllers.registry import CONTROLLERS, entry_type
from sim.config import DroneName, ModelName, TrackName
from sim.config_io import format_validation_error, parse_yaml, read_yaml, validate
from sim.errors import BadInputError

NAME = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
Name = Annotated[str, Field(pattern=NAME)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# -- sweeps -------------------------------------------------------------------------------------------


class Distribution(_Strict):
    kind: Literal["uniform", "log_uniform", "int_uniform", "normal"]
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: Annotated[float, Field(gt=0)] | None = None

    @model_validator(mode="after")
    def _bounds(self) -> Distribution:
        if self.kind == "normal":
            if self.mean is None or self.std is None:
                raise ValueError("a normal distribution needs mean and std")
        else:
            if self.low is None or self.high is None:
                raise ValueError(f"a {self.kind} distribution needs low and high")
            if self.low >= self.high:
                raise ValueError(f"low {self.low} must be below high {self.high}")
            if self.kind == "log_uniform" and self.low <= 0:
                raise ValueError("log_uniform needs low > 0")
        return self


class Parameter(_Strict):
    """Exactly one of ``value`` (fixed), ``values`` (grid axis / random choice) or ``distribution``."""

    value: Any = None
    values: list[Any] | None = Field(None, min_length=1)
    distribution: Distribution | None = None

    @model_validator(mode="before")
    @classmethod
    def _shorthand(cls, data: Any) -> Any:
        # {distribution: uniform, low: 0, high: 1} as well as {distribution: {kind: uniform, ...}}
        if isinstance(data, dict) and isinstance(data.get("distribution"), str):
            rest = {k: v for k, v in data.items() if k in ("low", "high", "mean", "std")}
            others = {k: v for k, v in data.items() if k not in rest and k != "distribution"}
            return {**others, "distribution": {"kind": data["distribution"], **rest}}
        return data

    @model_validator(mode="after")
    def _exactly_one(self) -> Parameter:
        given = [name for name in ("value", "values", "distribution") if getattr(self, name) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of value, values, distribution (got {given or 'none'})")
        return self


class Metric(_Strict):
    name: str = "eval_success_rate"
    goal: Literal["maximize", "minimize"] = "maximize"


class EarlyStop(_Strict):
    """ASHA: stop the worse trials at rungs of ``grace_iterations`` x reduction_factor^k."""

    kind: Literal["asha"] = "asha"
    grace_iterations: Annotated[int, Field(ge=1)] = 10
    reduction_factor: Annotated[float, Field(gt=1)] = 3.0


class Budget(_Strict):
    max_concurrent_trials: Annotated[int, Field(ge=1)] | None = None
    time_s: Annotated[float, Field(gt=0)] | None = None
    """Wall-clock limit of the whole sweep."""


class Sweep(_Strict):
    method: Literal["grid", "random"] = "grid"
    parameters: dict[str, Parameter] = Field(default_factory=dict)
    """Dotted keys into the job's training config (``ppo.learning_rate``) or its environment
    (``reward.bodyrate_coef``, ``randomize.thrust_scale``: keys not of the training config are
    looked up in ``env``)."""
    num_samples: Annotated[int, Field(ge=1)] = 1
    """random: trials drawn; grid: repeats of the grid."""
    seed: int = 0
    """Seeds the random draws, so the trial list is the same at every submission and resume."""
    metric: Metric = Metric()
    early_stop: EarlyStop | None = None
    budget: Budget = Budget()

    @field_validator("parameters")
    @classmethod
    def _keys(cls, value: dict[str, Parameter]) -> dict[str, Parameter]:
        for key in value:
            if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*", key):
                raise ValueError(f"parameter key {key!r} is not a dotted field path")
        return value


# -- controllers --------------------------------------------------------------------------------------


class PolicyRef(_Strict):
    """A trained policy: from an earlier training job of this spec, or a checkpoint file."""

    from_job: Name | None = None
    select: Literal["best", "last"] = "best"
    """best: the trial with the best sweep metric; last: the last trial of the list."""
    seed: int | None = None
    """Only that seed's trials (one of the training job's ``seeds``): a seeds table evaluates each
    seed's policy as a controller of its own."""
    snapshot: Literal["best_eval", "final"] = "best_eval"
    """Which of that trial's policies: best_eval, the one of its best evaluation during training
    (success rate, then gates, then lap time; ranks trials by their best evaluation when the sweep
    metric is an eval_ metric); final, its last checkpoint."""
    checkpoint: Path | None = None

    @model_validator(mode="after")
    def _one_source(self) -> PolicyRef:
        if (self.from_job is None) == (self.checkpoint is None):
            raise ValueError("give exactly one of from_job or checkpoint")
        return self


class ControllerSpec(_Strict):
    name: Name
    """How this controller is called in logs, tables and the index."""
    type: str | None = None
    """A registered controller type (controllers.registry: baseline, rl, ...). Default: rl when a
    policy is given, else baseline."""
    policy: PolicyRef | None = None
    params: dict[str, Any] = Field(default_factory=dict)
    """The type's parameters, validated against its config (load_spec reports each bad key)."""

    @field_validator("type")
    @classmethod
    def _known_type(cls, value: str | None) -> str | None:
        if value is not None and value not in CONTROLLERS:
            raise ValueError(f"unknown controller type {value!r}; known: {', '.join(CONTROLLERS.names())}")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> ControllerSpec:
        kind = CONTROLLERS.get(self.kind)
        if kind.takes_policy and self.policy is None:
            raise ValueError(f"a {kind.name} controller needs policy: {{from_job: ...}} or {{checkpoint: ...}}")
        if not kind.takes_policy and self.policy is not None:
            raise ValueError(f"a {kind.name} controller takes no policy")
        return self

    @property
    def kind(self) -> str:
        return entry_type(self.type, has_policy=self.policy is not None)

    def plan_entry(self) -> dict[str, Any]:
        """The entry as plan data, with its type resolved (workers build it through the registry)."""
        return {**self.model_dump(mode="json"), "type": self.kind}


# -- jobs ---------------------------------------------------------------------------------------------


class Resources(_Strict):
    cpus: Annotated[float, Field(gt=0)] = 1.0


class TrainJob(_Strict):
    kind: Literal["train"]
    name: Name
    total_steps: Annotated[int, Field(ge=1)] | None = None
    """Env steps per trial (TrainConfig.total_env_steps)."""
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1)
    """A repeat axis: every trial runs once per seed."""
    config: dict[str, Any] = Field(default_factory=dict)
    """Overrides of the training config (controllers.rl.config.TrainConfig), nested."""
    sweep: Sweep | None = None
    checkpoint_every: Annotated[int, Field(ge=1)] = 10
    resources: Resources = Resources(cpus=2.0)


class InitialStates(_Strict):
    count: Annotated[int, Field(ge=1)] = 20
    seed: int = 0
    noise_m: Annotated[float, Field(ge=0)] = 0.3
    """Standard deviation of the race-start position, per axis."""


class EvaluateJob(_Strict):
    kind: Literal["evaluate"]
    name: Name
    controllers: list[ControllerSpec] = Field(min_length=1)
    models: list[ModelName] = Field(default_factory=lambda: ["nominal"], min_length=1)
    initial_states: InitialStates = InitialStates()
    delay_s: Annotated[float, Field(ge=0, le=0.5)] | list[Annotated[float, Field(ge=0, le=0.5)]] = 0.04
    """One delay, or a list: an axis of the evaluation."""
    laps: Annotated[int, Field(ge=1, le=100)] = 2
    max_time_s: Annotated[float, Field(gt=0)] = 30.0
    env: dict[str, Any] = Field(default_factory=dict)
    """Further environment overrides (sim.config.RacingConfig), e.g. randomize."""
    rollouts_per_task: Annotated[int, Field(ge=1)] = 50
    """Rollouts flown together by one Ray task (one batched env, one index fragment)."""
    log_telemetry: bool = True

    @model_validator(mode="after")
    def _unique_controllers(self) -> EvaluateJob:
        names = [c.name for c in self.controllers]
        if len(set(names)) != len(names):
            raise ValueError(f"controller names must be unique, got {names}")
        return self

    @field_validator("controllers")
    @classmethod
    def _no_humans(cls, value: list[ControllerSpec]) -> list[ControllerSpec]:
        humans = [c.name for c in value if CONTROLLERS.get(c.kind).pilot_kind == "human"]
        if humans:
            raise ValueError(f"controller {humans[0]!r} is a human pilot: humans fly flight jobs (one drone, in real "
                             "time), not Monte-Carlo evaluations")
        return value

    @property
    def delays_s(self) -> list[float]:
        return list(self.delay_s) if isinstance(self.delay_s, list) else [self.delay_s]


class FaultSpec(_Strict):
    """A fault the virtual drone injects (workers.flight.faults): ``at_s`` after the flight's start."""

    kind: Literal["link_drop", "delay_spike", "packet_loss", "weak_battery", "motor_failure"]
    at_s: Annotated[float, Field(ge=0)] = 0.0
    duration_s: Annotated[float, Field(gt=0)] | None = None
    """None: until the session ends."""
    magnitude: float | None = None
    """delay_spike: seconds (0.2); packet_loss: probability (0.5); weak_battery: volts less (3.0);
    motor_failure: the motor's index (0)."""

    @model_validator(mode="after")
    def _magnitude(self) -> FaultSpec:
        if self.kind == "packet_loss" and self.magnitude is not None and not 0 <= self.magnitude <= 1:
            raise ValueError("packet_loss: magnitude is a probability in [0, 1]")
        if self.kind == "motor_failure" and self.magnitude is not None and self.magnitude not in (0, 1, 2, 3):
            raise ValueError("motor_failure: magnitude is the motor's index, 0..3")
        return self


class VirtualDroneSpec(_Strict):
    """The virtual drone process (workers.flight.virtual_drone) the job starts on 127.0.0.1."""

    model: ModelName | None = None
    """Its dynamics model; default the job's (nominal). realistic has a battery that sags."""
    rate_hz: Annotated[float, Field(gt=0, le=1000)] = 100.0
    delay_s: Annotated[float, Field(ge=0, le=0.5)] | None = None
    """Its actuation delay; default the job's env's ``physics.delay_s`` (what its controllers are
    built for: the MPCs predict through it). The link's latency comes on top."""
    compile: Literal["auto", "aot", "eager"] = "auto"
    """Its physics: aot (compiled once, about 80 s, cached on disk), eager, auto (aot when cached)."""
    faults: list[FaultSpec] = Field(default_factory=list)
    land_speed_mps: Annotated[float, Field(gt=0, le=5)] = 1.0
    offboard_loss_s: Annotated[float, Field(gt=0, le=10)] = 0.5
    """It lands by itself when setpoints stop this long (PX4's COM_OF_LOSS_T)."""


class DroneDriver(_Strict):
    driver: Literal["virtual", "mavlink"] = "virtual"
    connection: str | None = None
    """As MAVLink users write it: udpin:0.0.0.0:14540 (PX4 SITL's offboard port), udpout:HOST:PORT,
    tcp:HOST:PORT, /dev/ttyACM0:921600. Required for mavlink; for virtual, a virtual drone already
    running (by hand) instead of one the job starts."""
    autopilot: Literal["px4", "ardupilot"] = "px4"
    hover_thrust: Annotated[float, Field(gt=0, lt=1)] | None = None
    """The normalised thrust that hovers (PX4's MPC_THR_HOVER): thrust = collective / g x hover_thrust.
    None: collective / the drone's collective maximum (right for the virtual drone)."""
    connect_timeout_s: Annotated[float, Field(gt=0, le=300)] = 30.0
    ack_timeout_s: Annotated[float, Field(gt=0, le=30)] = 1.0
    command_retries: Annotated[int, Field(ge=1, le=20)] = 3
    """Times a COMMAND_LONG (arm, mode) is sent before the sequence gives up: on a link that loses a
    fraction p of packets each way a command and its acknowledgement both pass with (1 - p)^2, so
    k tries fail with (1 - (1 - p)^2)^k (20 % loss: 4.7 % for 3 tries, 0.6 % for 5)."""
    virtual: VirtualDroneSpec | None = None

    @field_validator("connection")
    @classmethod
    def _connection(cls, value: str | None) -> str | None:
        if value is not None:
            from workers.flight.connection import parse_connection

            parse_connection(value)  # ValueError with the reason; reported with the field and line
        return value

    @model_validator(mode="after")
    def _consistent(self) -> DroneDriver:
        if self.driver == "mavlink" and self.connection is None:
            raise ValueError("the mavlink driver needs connection: (e.g. udpin:0.0.0.0:14540 or /dev/ttyACM0:921600)")
        if self.driver == "mavlink" and self.virtual is not None:
            raise ValueError("virtual: is for driver virtual")
        return self


Response = Literal["hover_land", "land", "disarm"]
Trigger = Literal["geofence", "speed_limit", "stale_state", "link_loss", "deadline_misses", "loss_of_control",
                  "controller_error", "controller_nan", "controller_stall", "stick_lost", "low_battery", "kill", "crash"]
"""workers.flight.supervisor.TRIGGERS (a unit test keeps them equal)."""


class SafetyLimits(_Strict):
    """The safety supervisor's limits (workers.flight.supervisor states each trigger's deadline)."""

    max_speed_mps: Annotated[float, Field(gt=0)] = 30.0
    max_time_s: Annotated[float, Field(gt=0)] = 120.0
    """The session ends after this long, whatever happens."""
    geofence_margin_m: Annotated[float, Field(ge=0)] = 0.5
    min_battery_v: Annotated[float, Field(ge=0)] = 14.0
    """Pre-flight: the pack must read at least this (14.0: 3.5 V a cell of a 4S pack)."""
    land_battery_v: Annotated[float, Field(ge=0)] = 13.2
    """In flight: land when below this for battery_debounce_s."""
    battery_debounce_s: Annotated[float, Field(ge=0)] = 0.3
    stale_state_s: Annotated[float, Field(gt=0)] = 0.1
    """The state in hand may be this old (by the vehicle's timestamps) while other messages arrive."""
    link_timeout_s: Annotated[float, Field(gt=0)] = 0.25
    max_consecutive_misses: Annotated[int, Field(ge=1)] = 25
    max_rate_error_radps: Annotated[float, Field(gt=0)] = 7.0
    rate_error_s: Annotated[float, Field(gt=0)] = 0.2
    """loss_of_control: a body rate off its command by max_rate_error_radps for this long (a motor failure)."""
    stall_s: Annotated[float, Field(gt=0)] = 0.1
    """The watchdog: one controller call longer than this stops the flight."""
    hover_s: Annotated[float, Field(ge=0)] = 1.0
    max_first_call_s: Annotated[float, Field(gt=0)] | None = None
    """Pre-flight: how long the controller's first call after warm-up may take (None: half a period)."""
    land_timeout_s: Annotated[float, Field(gt=0)] = 20.0
    """After a response: log until landed and disarmed, at most this long."""
    on_end: Response = "hover_land"
    """What the vehicle does when the session ends normally (laps done, time limit)."""
    responses: dict[Trigger, Response] = Field(default_factory=dict)
    """Per trigger, instead of the default (supervisor.DEFAULT_RESPONSES)."""

    @model_validator(mode="after")
    def _battery(self) -> SafetyLimits:
        if self.land_battery_v > self.min_battery_v:
            raise ValueError(f"land_battery_v {self.land_battery_v} is above min_battery_v {self.min_battery_v}")
        return self


class LiveView(_Strict):
    """Serve the session to the Foxglove app while it flies (foxglove-sdk's WebSocket server)."""

    enabled: bool = False
    host: str = "127.0.0.1"
    """Loopback unless the arena network is meant."""
    port: Annotated[int, Field(ge=0, le=65535)] = 8765


class FlightJob(_Strict):
    kind: Literal["flight"]
    name: Name
    controller: ControllerSpec
    drone: DroneDriver = DroneDriver()
    laps: Annotated[int, Field(ge=1, le=100)] = 3
    rate_hz: Annotated[float, Field(gt=0, le=1000)] = 100.0
    """The loop's rate, paced to the wall clock (link, bookkeeping, supervisor, log, command). A
    trained policy is called at the rate it was trained at, every k-th cycle (k = rate_hz / that
    rate, a whole number or the plan is refused), its command held in between."""
    safety: SafetyLimits = SafetyLimits()
    live: LiveView = LiveView()
    compile: bool = False
    """Compile the loop's bookkeeping, the MPCs' motor observer and the race's step in one function
    (workers.flight.session.loop_step; torch.compile: about 30 s once, then cached): 0.3 ms a cycle
    instead of about 1.8 ms eager on a quiet day; with the observer 1.1 ms instead of 1.9 ms for the
    compiled race step beside the eager observer on a slow one (BENCHMARKS.md "One compiled loop
    step"; in a whole flight about 0.2 ms less at P50)."""
    link_delay_s: Annotated[float, Field(ge=0, le=0.5)] = 0.02
    """The link's share of the delay from a measured state to the command it causes acting: the
    state's age when it arrives plus the command's way to the vehicle. Model-based controllers (the
    MPCs, the session's motor observer) predict through the env's ``physics.delay_s`` (the
    vehicle's own) plus this; about 10 + 10 ms against the virtual drone over 127.0.0.1 at 100 Hz
    (the session's ``state_age_ms`` and ``link_latency_ms`` signals measure it on any link)."""
    realtime_priority: Annotated[int, Field(ge=0, le=99)] = 10
    """SCHED_FIFO priority of the loop (and of the virtual drone the job starts) on Linux while the
    session flies; 0: the normal scheduler. Needs CAP_SYS_NICE or an rtprio limit (ulimit -r);
    refused, the session flies on the normal scheduler and its summary says so (workers.flight.realtime)."""
    cpu_latency_us: Annotated[int, Field(ge=0, le=1_000_000)] | None = 0
    """A bound on the cores' wake-up latency while the session flies (the kernel's PM QoS,
    ``/dev/cpu_dma_latency``; 0: idle cores poll instead of halting, as ``cyclictest`` asks); None:
    the machine's own idle states. It binds the whole machine, for the session only, and needs root;
    refused, the session flies without it and its summary says so (workers.flight.realtime)."""
    seed: int = 0


Job = Annotated[TrainJob | EvaluateJob | FlightJob, Field(discriminator="kind")]


class Spec(_Strict):
    experiment: Name
    """Name of the experiment; each submission gets an id ``<experiment>-<UTC time>``."""
    track: TrackName = "split_s"
    drone: DroneName = "race_4s"
    description: str = ""
    jobs: list[Job] = Field(min_length=1)

    @model_validator(mode="after")
    def _references(self) -> Spec:
        seen: dict[str, str] = {}
        for index, job in enumerate(self.jobs):
            if job.name in seen:
                raise ValueError(f"jobs[{index}]: job name {job.name!r} is used twice")
            controllers = job.controllers if isinstance(job, EvaluateJob) else [job.controller] if isinstance(job, FlightJob) else []
            for controller in controllers:
                ref = controller.policy
                if ref is not None and ref.from_job is not None:
                    if ref.from_job not in seen:
                        known = ", ".join(n for n, k in seen.items() if k == "train") or "none"
                        raise ValueError(f"jobs[{index}] ({job.name}): controller {controller.name!r} uses "
                                         f"from_job {ref.from_job!r}, which is not an earlier training job (earlier: {known})")
                    if seen[ref.from_job] != "train":
                        raise ValueError(f"jobs[{index}] ({job.name}): from_job {ref.from_job!r} is a {seen[ref.from_job]} job, not train")
                    seeds = self.job(ref.from_job).seeds
                    if ref.seed is not None and ref.seed not in seeds:
                        raise ValueError(f"jobs[{index}] ({job.name}): controller {controller.name!r} asks for seed {ref.seed} "
                                         f"of {ref.from_job!r}, whose seeds are {seeds}")
            seen[job.name] = job.kind
        return self

    def job(self, name: str) -> TrainJob | EvaluateJob | FlightJob:
        return next(job for job in self.jobs if job.name == name)


def apply_overrides(data: Any, overrides: list[str]) -> Any:
    """``--set key.path=value`` (value parsed as YAML) applied to the parsed spec; ``jobs.NAME.x`` picks a job."""
    for item in overrides:
        if "=" not in item:
            raise BadInputError(f"--set {item!r}: expected key=value")
        key, raw = item.split("=", 1)
        value = parse_yaml(raw, source=f"--set {key}")
        node = data
        parts = key.split(".")
        for depth, part in enumerate(parts[:-1]):
            if isinstance(node, list):
                match = [j for j in node if isinstance(j, dict) and j.get("name") == part]
                if not match:
                    raise BadInputError(f"--set {key}: no job named {part!r}")
                node = match[0]
            elif isinstance(node, dict):
                node = node.setdefault(part, {})
            else:
                raise BadInputError(f"--set {key}: {'.'.join(parts[:depth + 1])} is not a mapping")
        if not isinstance(node, dict):
            raise BadInputError(f"--set {key}: cannot set a field of a {type(node).__name__}")
        node[parts[-1]] = value
    return data


def load_spec(path: str | Path, *, overrides: list[str] | None = None) -> tuple[Spec, Any]:
    """Read and validate a spec file; returns the spec and the parsed data (with line numbers)."""
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise BadInputError("a spec is a mapping with experiment and jobs", where=f"{path}:1")
    if overrides:
        data = apply_overrides(data, overrides)
    spec = validate(Spec, data, source=str(path))
    check_controller_params(spec, data, source=str(path))
    return spec, data


def _controller_entries(spec: Spec) -> list[tuple[tuple, ControllerSpec]]:
    entries = []
    for j, job in enumerate(spec.jobs):
        if isinstance(job, EvaluateJob):
            entries += [(("jobs", j, "controllers", k), c) for k, c in enumerate(job.controllers)]
        elif isinstance(job, FlightJob):
            entries.append((("jobs", j, "controller"), job.controller))
    return entries


def check_controller_params(spec: Spec, data: Any, *, source: str) -> None:
    """Every controller entry's ``params`` against its type's config: one ``file:line: field.path``
    line per problem (the same form as the spec's own errors)."""
    problems = []
    for loc, controller in _controller_entries(spec):
        try:
            CONTROLLERS.get(controller.kind).config_model().model_validate(controller.params)
        except ValidationError as exc:
            problems.append(format_validation_error(exc, data, source, prefix=(*loc, "params")))
    if problems:
        raise BadInputError("invalid controller params:\n" + "\n".join(problems), where=source)
