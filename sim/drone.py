"""Drone definitions (``sim/drones/*.yaml``): the physical parameters of a quadrotor."""

from __future__ import annotations

from itertools import pairwise
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from sim.registry import FileRegistry

PositiveFloat = Annotated[float, Field(gt=0)]
Vec3Positive = tuple[PositiveFloat, PositiveFloat, PositiveFloat]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class RotorSpec(_Strict):
    name: str
    position_m: tuple[float, float]
    """Rotor hub in the body x-y plane (FLU), metres."""
    spin: Literal["cw", "ccw"]
    """Spin direction seen from above; a ccw rotor's drag torque yaws the body clockwise."""

    @property
    def yaw_sign(self) -> float:
        """Sign of the body-z torque the rotor's drag exerts per newton of thrust."""
        return 1.0 if self.spin == "cw" else -1.0


class RotorAeroSpec(_Strict):
    """One propeller for blade-element momentum theory (sim.realistic); every rotor is the same."""

    radius_m: PositiveFloat
    solidity: PositiveFloat
    """Blade area / disc area."""
    root_pitch_deg: PositiveFloat
    """Blade pitch theta0 of the linear-twist law theta(r) = theta0 + twist * r / R."""
    twist_deg: float
    """Pitch change from root to tip (theta_tw, negative = washout)."""
    lift_slope_per_rad: PositiveFloat
    drag_coef_min: Annotated[float, Field(ge=0)]
    """Profile drag coefficient at zero angle of attack."""
    drag_coef_per_rad2: Annotated[float, Field(ge=0)]
    """Profile drag growth with the square of the 3/4-radius angle of attack: cd = min + this * alpha^2."""
    air_density_kgpm3: PositiveFloat


class BodyDragSpec(_Strict):
    linear_coef_nspm: tuple[Annotated[float, Field(ge=0)], ...] = Field(min_length=3, max_length=3)
    """Body-frame linear drag (the rotors' own drag is modelled apart, as H-force)."""
    quadratic_coef_nspm2: tuple[Annotated[float, Field(ge=0)], ...] = Field(min_length=3, max_length=3)
    """Body-frame quadratic drag, F = -c v |v| per axis (1/2 rho Cd A)."""


class MotorSpec(_Strict):
    """The motors' speed per pack volt is not given: it is derived so that full throttle on a static
    rotor, drawing from a fresh pack (full charge, RC branch relaxed), gives thrust_max_per_motor_n."""

    efficiency: Annotated[float, Field(gt=0, le=1)]
    """Shaft power / electrical power (motor and ESC)."""
    avionics_power_w: Annotated[float, Field(ge=0)]
    """Electrical power drawn besides the motors (flight controller, receiver, camera, VTX)."""


class BatterySpec(_Strict):
    cells: Annotated[int, Field(ge=1, le=14)]
    """LiPo cells in series."""
    capacity_ah: PositiveFloat
    ocv_coefs_v: tuple[float, float, float, float]
    """Open-circuit cell voltage c0 + c1 d + c2 d^2 + c3 d^3 of the depth of discharge d in [0, 1]
    (consumed charge / capacity)."""
    series_resistance_ohm_per_cell: PositiveFloat
    rc_resistance_ohm_per_cell: Annotated[float, Field(ge=0)]
    rc_time_constant_s: PositiveFloat
    initial_state_of_charge: Annotated[float, Field(ge=0, le=1)] = 1.0

    @model_validator(mode="after")
    def _discharge_curve(self) -> BatterySpec:
        c0, c1, c2, c3 = self.ocv_coefs_v
        values = [c0 + c1 * d + c2 * d * d + c3 * d**3 for d in (i / 100 for i in range(101))]
        if min(values) <= 0 or any(b > a + 1e-9 for a, b in pairwise(values)):
            raise ValueError("the open-circuit voltage must be positive and non-increasing over d in [0, 1]")
        return self


class RealisticSpec(_Strict):
    """The realistic model's parameters (sim.realistic): rotors, body drag, motors, battery."""

    rotor: RotorAeroSpec
    body_drag: BodyDragSpec
    motor: MotorSpec
    battery: BatterySpec


class DroneSpec(_Strict):
    name: str
    description: str = ""
    mass_kg: PositiveFloat
    inertia_kgm2: Vec3Positive
    """Diagonal of the inertia tensor in the body axes."""
    rotors: tuple[RotorSpec, RotorSpec, RotorSpec, RotorSpec]
    thrust_max_per_motor_n: PositiveFloat
    motor_time_constant_s: PositiveFloat
    yaw_torque_per_thrust_m: PositiveFloat
    linear_drag_coef_nspm: tuple[Annotated[float, Field(ge=0)], ...] = Field(min_length=3, max_length=3)
    body_rate_limit_radps: Vec3Positive
    rate_controller_gain_per_s: Vec3Positive
    collision_radius_m: Annotated[float, Field(ge=0)] = 0.15
    realistic: RealisticSpec | None = None
    """Parameters of the realistic model (BEM rotors, motors, battery); absent: nominal model only."""

    @model_validator(mode="after")
    def _check_geometry(self) -> DroneSpec:
        xs = sorted(rotor.position_m[0] for rotor in self.rotors)
        ys = sorted(rotor.position_m[1] for rotor in self.rotors)
        if xs[0] >= 0 or xs[-1] <= 0 or ys[0] >= 0 or ys[-1] <= 0:
            raise ValueError("rotors must surround the centre of mass (both signs of x and of y)")
        if abs(sum(r.position_m[0] for r in self.rotors)) > 1e-9 or abs(sum(r.position_m[1] for r in self.rotors)) > 1e-9:
            raise ValueError("rotor positions must be centred on the centre of mass (sum of x and of y = 0)")
        if sum(rotor.yaw_sign for rotor in self.rotors) != 0:
            raise ValueError("two rotors must spin cw and two ccw")
        if self.thrust_to_weight <= 1.0:
            raise ValueError(f"thrust-to-weight {self.thrust_to_weight:.2f} cannot hover")
        return self

    @property
    def thrust_max_total_n(self) -> float:
        return 4 * self.thrust_max_per_motor_n

    @property
    def thrust_to_weight(self) -> float:
        return self.thrust_max_total_n / (self.mass_kg * 9.81)


DRONES: FileRegistry[DroneSpec] = FileRegistry("drone", Path(__file__).parent / "drones", DroneSpec)


def load_drone(name_or_path: str | Path) -> DroneSpec:
    """A drone by registered name (``race_4s``) or by the path of a YAML file."""
    return DRONES.load(name_or_path)
