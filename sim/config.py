"""Typed configuration of the racing environment (owned by sim/, composed into specs by platform/).

Every field has a unit in its name or docstring; unknown keys are rejected; names of tracks,
drones and models are checked against their registries when the config is built.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

from sim.drone import DRONES
from sim.track import TRACKS

NonNegative = Annotated[float, Field(ge=0)]


def _registered(load):  # noqa: ANN001, ANN202 - a registry lookup that raises with the known names
    def check(value: str) -> str:
        load(value)
        return value

    return AfterValidator(check)


def _known_model(value: str) -> str:
    from sim.models import MODELS  # late: models import the physics

    MODELS.get(value)
    return value


TrackName = Annotated[str, _registered(TRACKS.load)]
"""A registered track name or the path of a track YAML file."""
DroneName = Annotated[str, _registered(DRONES.load)]
"""A registered drone name or the path of a drone YAML file."""
ModelName = Annotated[str, AfterValidator(_known_model)]
"""A dynamics model of the sim.models registry."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Range(_Strict):
    """A closed interval [low, high] to sample uniformly from."""

    low: float
    high: float

    @model_validator(mode="before")
    @classmethod
    def _from_pair(cls, value: object) -> object:
        if isinstance(value, list | tuple):
            if len(value) != 2:
                raise ValueError("a range is [low, high]")
            return {"low": value[0], "high": value[1]}
        return value

    @model_validator(mode="after")
    def _ordered(self) -> Range:
        if self.low > self.high:
            raise ValueError(f"low {self.low} is above high {self.high}")
        return self


class PhysicsConfig(_Strict):
    control_hz: Annotated[float, Field(gt=0, le=1000)] = 100.0
    """Rate of the commands (collective thrust + body rates)."""
    substeps: Annotated[int, Field(ge=1, le=64)] = 4
    """Integration steps per control step; the rate controller runs at every one (400 Hz default)."""
    integrator: Literal["euler", "rk4"] = "euler"
    """Semi-implicit Euler with exact first-order motors, or classic RK4."""
    delay_s: Annotated[float, Field(ge=0, le=0.5)] = 0.04
    """Actuation delay of every command (per-env when randomised)."""
    delay_line_s: Annotated[float, Field(ge=0, le=0.5)] | None = None
    """The delay line's length (None: the largest delay the env may draw). A longer line changes no
    flight, only the state's shapes: an evaluation env keeps its randomised training env's line,
    so the training's compiled step serves it (controllers.rl.config.TrainConfig.evaluation_env)."""

    @property
    def control_dt_s(self) -> float:
        return 1.0 / self.control_hz


class RewardConfig(_Strict):
    """Gate progress ``|g - p_prev| - |g - p|`` minus ``bodyrate_coef * |omega|``, plus events (and,
    with ``passage_refund``, a correction at each passage)."""

    progress_coef: float = 1.0
    bodyrate_coef: float = 0.01
    crash_reward: float = -10.0
    finish_reward: float = 10.0
    gate_reward: float = 0.0
    """Added at every gate passed (0 in the study)."""
    passage_refund: bool = False
    """At each gate passage, add back what measuring progress to the gate's centre forgoes there:
    ``|c_k - p| + |c_k+1 - c_k| - |c_k+1 - p|`` (p the position after the passing step, between 0 and
    twice p's distance to the centre). A lap's progress then sums to the centre-to-centre path's length
    wherever the gates are crossed (a potential-based correction), instead of paying most for central
    passages. False: the study's reward."""


SCALED_PARAMS: dict[str, tuple[str, ...]] = {
    "motor_time_constant_scale": ("motor_time_constant_s",),
    "air_density_scale": ("air_density_kgpm3",),
    "rotor_radius_scale": ("rotor_radius_m",),
    "rotor_solidity_scale": ("rotor_solidity",),
    "rotor_pitch_scale": ("rotor_root_pitch_rad",),
    "rotor_twist_scale": ("rotor_twist_rad",),
    "rotor_lift_slope_scale": ("rotor_lift_slope_per_rad",),
    "rotor_drag_scale": ("rotor_drag_coef_min", "rotor_drag_coef_per_rad2"),
    "quadratic_drag_scale": ("quadratic_drag_coef_nspm2",),
    "motor_speed_per_volt_scale": ("motor_speed_per_volt_radps",),
    "motor_efficiency_scale": ("motor_efficiency",),
    "avionics_power_scale": ("avionics_power_w",),
    "battery_resistance_scale": ("battery_series_resistance_ohm", "battery_rc_resistance_ohm"),
    "battery_capacity_scale": ("battery_capacity_ah",),
    "battery_time_constant_scale": ("battery_rc_time_constant_s",),
}
"""Randomisation keys that multiply model parameters (one factor per env for all the fields named),
after thrust_scale, drag_scale, mass_scale and delay_s, in this order."""
VALUE_PARAMS: dict[str, str] = {"battery_initial_soc": "battery_initial_soc", "translational_lift_s2pm2": "lift_coef_s2pm2"}
"""Randomisation keys whose sample replaces a model parameter."""


class RandomizationConfig(_Strict):
    """Per-env uniform samples, redrawn at every reset of that env; null keeps the nominal value.

    The keys after delay_s apply to the models whose parameters they name (``realistic``; the
    motor time constant to every model): a key a model lacks is rejected with the config.
    """

    thrust_scale: Range | None = None
    """True thrust / commanded thrust (thrust-map error), e.g. [0.9, 1.1]."""
    drag_scale: Range | None = None
    """Multiplier of the drone's linear drag coefficients."""
    mass_scale: Range | None = None
    """Multiplier of the true mass; the low-level controller keeps the nominal mass."""
    delay_s: Range | None = None
    """Actuation delay in seconds, replacing physics.delay_s."""
    motor_time_constant_scale: Range | None = None
    """Multiplier of the motors' time constant (thrust in nominal, speed in realistic)."""
    air_density_scale: Range | None = None
    """realistic: multiplier of the air density (altitude, temperature)."""
    rotor_radius_scale: Range | None = None
    rotor_solidity_scale: Range | None = None
    rotor_pitch_scale: Range | None = None
    """realistic: multiplier of the blades' root pitch theta0."""
    rotor_twist_scale: Range | None = None
    rotor_lift_slope_scale: Range | None = None
    rotor_drag_scale: Range | None = None
    """realistic: multiplier of the blades' profile-drag polar (both coefficients)."""
    quadratic_drag_scale: Range | None = None
    """realistic: multiplier of the body's quadratic drag."""
    motor_speed_per_volt_scale: Range | None = None
    """realistic: multiplier of the motors' full-throttle speed per volt (the flight controller keeps
    the nominal value in its thrust map)."""
    motor_efficiency_scale: Range | None = None
    avionics_power_scale: Range | None = None
    battery_resistance_scale: Range | None = None
    """realistic: multiplier of the pack's series and RC resistances (a worn pack: > 1)."""
    battery_capacity_scale: Range | None = None
    """realistic: multiplier of the pack's capacity (a worn pack: < 1)."""
    battery_time_constant_scale: Range | None = None
    """realistic: multiplier of the RC branch's time constant."""
    battery_initial_soc: Range | None = None
    """realistic: state of charge at reset, in [0, 1] (0.5: a half-empty pack)."""
    translational_lift_s2pm2: Range | None = None
    """nominal: c in s^2/m^2 of a collective thrust x (1 + c |v_body_xy|^2), the extra thrust rotors
    give in edgewise flow (0 in the nominal model). The realistic model's BEM rotors, level at 50 %
    collective, give 1.04 / 1.13 / 1.26 / 1.40 x the nominal thrust at 5 / 10 / 15 / 20 m/s,
    c = 1.0-1.4e-3 (sim.realistic; benchmarks.lift_probe)."""

    @field_validator("battery_initial_soc")
    @classmethod
    def _soc(cls, value: Range | None) -> Range | None:
        return _within(value, 0.0, 1.0, "states of charge must lie in [0, 1]")

    @field_validator("thrust_scale", "drag_scale", "mass_scale", *SCALED_PARAMS)
    @classmethod
    def _positive(cls, value: Range | None) -> Range | None:
        if value is not None and value.low <= 0:
            raise ValueError("scales must be positive")
        return value

    @field_validator("translational_lift_s2pm2")
    @classmethod
    def _lift(cls, value: Range | None) -> Range | None:
        return _within(value, 0.0, 0.01, "translational lift coefficients must lie in [0, 0.01] s^2/m^2")

    @field_validator("delay_s")
    @classmethod
    def _delay(cls, value: Range | None) -> Range | None:
        return _within(value, 0.0, 0.5, "delays must lie in [0, 0.5] s")


def _inapplicable(model_name: str) -> dict[str, str]:
    """The randomisation keys that do not apply to a model, each with the parameter it lacks."""
    from sim.models import MODELS  # late: models import the physics

    fields = set(MODELS.get(model_name).params_type._fields)
    needed = {key: SCALED_PARAMS.get(key) or (VALUE_PARAMS[key],) for key in (*SCALED_PARAMS, *VALUE_PARAMS)}
    return {key: next(f for f in names if f not in fields) for key, names in needed.items() if not fields.issuperset(names)}


def _within(value: Range | None, low: float, high: float, message: str) -> Range | None:
    """``value`` if it lies in [low, high] (or is None), else ValueError(message)."""
    if value is not None and (value.low < low or value.high > high):
        raise ValueError(message)
    return value


class InitialStateConfig(_Strict):
    """Where episodes start; the weights are relative (normalised), buffer starts only once filled."""

    race_start_weight: NonNegative = 1.0
    """Hover at the track's race start."""
    segment_weight: NonNegative = 0.0
    """Hover near the middle of a random path segment (start -> g1, g1 -> g2, ..., last -> g1)."""
    buffer_weight: NonNegative = 0.0
    """A state recorded at a successful gate passage (the initial-state buffer)."""
    reference_weight: NonNegative = 0.0
    """A state of a planned reference (``reference``: the time-optimal plan's position, velocity,
    attitude, body rates, rotor thrusts and command at one of its nodes, drawn uniformly), with the
    gate it flies to next: the episode starts on the optimal line, anywhere along the lap."""
    reference: str | None = None
    """The planned reference of reference starts: a file in controllers/oc/reference.py's layout
    (.npz), or ``planned``: the env's time-optimal plan, which the trainer (controllers.rl.plans)
    plans once, caches and puts in its place before the env is built."""
    reference_noise_m: NonNegative = 0.2
    """Half-width of the uniform position noise of reference starts, per axis."""
    reference_velocity_noise_mps: NonNegative = 0.5
    """Half-width of the uniform velocity noise of reference starts, per axis."""
    race_start_noise_m: NonNegative = 0.0
    """Standard deviation of the race-start position, per axis (Monte-Carlo starts)."""
    segment_noise_m: NonNegative = 0.5
    """Half-width of the uniform position noise around segment midpoints."""
    segment_fraction: Range = Range(low=0.5, high=0.5)
    """Where along the segment (0: its beginning, 1: the gate at its end) segment starts are drawn,
    uniformly; the study's hovers at the centres are [0.5, 0.5]."""
    segment_speed_mps: Range = Range(low=0.0, high=0.0)
    """Initial speed of segment starts towards their gate (0: the study's hovers)."""
    buffer_capacity: Annotated[int, Field(ge=1)] = 10_000
    buffer_min_size: Annotated[int, Field(ge=1)] = 100
    """Buffer starts are used once the buffer holds this many states."""

    @field_validator("segment_fraction")
    @classmethod
    def _fraction(cls, value: Range) -> Range:
        if value.low < 0 or value.high > 1:
            raise ValueError("segment fractions must lie in [0, 1]")
        return value

    @field_validator("segment_speed_mps")
    @classmethod
    def _speed(cls, value: Range) -> Range:
        if value.low < 0:
            raise ValueError("speeds must be non-negative")
        return value

    @model_validator(mode="after")
    def _some_weight(self) -> InitialStateConfig:
        if self.race_start_weight + self.segment_weight + self.buffer_weight + self.reference_weight <= 0:
            raise ValueError("at least one initial-state weight must be positive")
        if self.reference_weight > 0 and not self.reference:
            raise ValueError("reference starts (reference_weight > 0) need a reference: a planned .npz file or 'planned'")
        if self.buffer_weight > 0 and self.race_start_weight + self.segment_weight + self.reference_weight <= 0:
            raise ValueError("buffer starts need race-start, segment or reference starts until the buffer fills")
        return self


class ObservationConfig(_Strict):
    frame: Literal["world", "gate"] = "world"
    """world: the study's observation in the world frame; gate: the same 36 values expressed in the
    next gate's frame (x along its passing direction, z up), so every gate looks alike to the policy
    and what is learnt at one gate transfers to the others (gates are yawed, never tilted)."""
    extras: tuple[Literal["body_rates", "last_action", "gate_frame"], ...] = ()
    """Appended after the study's 36 values: body rates (3), the previous action (4), and/or the
    drone's position and velocity in the next gate's frame (6: x along the passing direction)."""


class RacingConfig(_Strict):
    """A drone-racing environment: track, drone, dynamics model, task, randomisation."""

    track: TrackName = "split_s"
    """Registered track name or path of a track YAML file."""
    drone: DroneName = "race_4s"
    """Registered drone name or path of a drone YAML file."""
    model: ModelName = "nominal"
    """Dynamics model (sim.models registry)."""
    laps: Annotated[int, Field(ge=1, le=100)] = 2
    """The race is finished (success) after this many laps' worth of gates."""
    max_time_s: Annotated[float, Field(gt=0)] = 30.0
    """Episodes are truncated at this time."""
    physics: PhysicsConfig = PhysicsConfig()
    reward: RewardConfig = RewardConfig()
    randomize: RandomizationConfig = RandomizationConfig()
    initial_state: InitialStateConfig = InitialStateConfig()
    observation: ObservationConfig = ObservationConfig()

    @model_validator(mode="after")
    def _fits_model(self) -> RacingConfig:
        from sim.models import MODELS  # late: models import the physics

        model = MODELS.get(self.model)
        if self.physics.integrator not in model.integrators:
            raise ValueError(f"model {self.model!r} supports physics.integrator {list(model.integrators)}, "
                             f"not {self.physics.integrator!r}")
        for key, missing in _inapplicable(self.model).items():
            if getattr(self.randomize, key) is not None:
                raise ValueError(f"randomize.{key} does not apply to model {self.model!r} (it has no {missing})")
        return self

    def on_model(self, model: str) -> RacingConfig:
        """This config on another model (validated), without the randomisation keys that model lacks:
        the nominal model's ``translational_lift_s2pm2``, say, on the realistic one, whose BEM rotors
        have their own lift. For a holdout of a randomised policy on another model."""
        drop = dict.fromkeys(_inapplicable(model))
        return RacingConfig.model_validate({**self.model_dump(), "model": model,
                                            "randomize": {**self.randomize.model_dump(), **drop}})

    @property
    def max_delay_s(self) -> float:
        delay = max(self.physics.delay_s, self.physics.delay_line_s or 0.0)
        return max(delay, self.randomize.delay_s.high) if self.randomize.delay_s else delay
