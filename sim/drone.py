"""Drone definitions (``sim/drones/*.yaml``): the physical parameters of a quadrotor."""

from __future__ import annotations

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
