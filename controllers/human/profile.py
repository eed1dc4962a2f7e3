"""A pilot's profile (one YAML file per pilot): which joystick axis is which stick, its calibration,
deadband, rates and throttle curve.

    pilot: mck
    device: {name_contains: "TX16S", stale_after_s: 2.0}
    axes:
      roll:     {axis: 0, min: -1.0, center: 0.0, max: 1.0, deadband: 0.01}
      pitch:    {axis: 1, invert: true}
      yaw:      {axis: 3}
      throttle: {axis: 2, min: -1.0, max: 1.0}       # throttle: min -> 0, max -> 1 (no centre)
    rates:                                           # Betaflight "BETAFLIGHT" rates, per axis
      roll:  {rc_rate: 1.0, super_rate: 0.7, expo: 0.0}
      pitch: {rc_rate: 1.0, super_rate: 0.7, expo: 0.0}
      yaw:   {rc_rate: 1.0, super_rate: 0.7, expo: 0.0}
    throttle: {mid: 0.5, expo: 0.0}

``load_profile(path)`` validates it; every problem is reported as ``file:line: field.path: reason``
(:class:`sim.errors.BadInputError`). Calibration maps a raw axis value (pygame's -1..1) to a stick:
piecewise linear through min -> -1, center -> 0, max -> 1 (inverted first when ``invert``), then the
deadband around the centre (Betaflight's: the stick inside it is 0, outside it is rescaled so full
stick stays 1). Conventions of the sticks, mode 2 as pilots say: roll +1 right, pitch +1 forward
(nose down), yaw +1 right (clockwise seen from above), throttle 0 low .. 1 high.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sim.config_io import load_model

AXES = ("roll", "pitch", "yaw", "throttle")
Unit = Annotated[float, Field(ge=-1.5, le=1.5)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class AxisMap(_Strict):
    axis: Annotated[int, Field(ge=0, le=63)]
    """The joystick's axis index (pygame ``Joystick.get_axis``)."""
    invert: bool = False
    min: Unit = -1.0
    """Raw value at the stick's low end (after ``invert``)."""
    center: Unit = 0.0
    """Raw value at rest (roll, pitch, yaw; ignored for the throttle)."""
    max: Unit = 1.0
    """Raw value at the stick's high end."""
    deadband: Annotated[float, Field(ge=0, lt=0.5)] = 0.0
    """Of the normalised stick, around the centre (ignored for the throttle)."""

    @model_validator(mode="after")
    def _ordered(self) -> AxisMap:
        if not self.min < self.center < self.max:
            raise ValueError(f"calibration must have min < center < max (got {self.min}, {self.center}, {self.max})")
        return self


class ThrottleAxisMap(AxisMap):
    center: Unit = 0.0

    @model_validator(mode="after")
    def _ordered(self) -> ThrottleAxisMap:
        if not self.min < self.max:
            raise ValueError(f"calibration must have min < max (got {self.min}, {self.max})")
        return self


class Axes(_Strict):
    roll: AxisMap
    pitch: AxisMap
    yaw: AxisMap
    throttle: ThrottleAxisMap

    @model_validator(mode="after")
    def _distinct(self) -> Axes:
        used = [getattr(self, name).axis for name in AXES]
        if len(set(used)) != len(used):
            raise ValueError(f"each stick needs its own joystick axis (roll, pitch, yaw, throttle = {used})")
        return self


class Rates(_Strict):
    """Betaflight "BETAFLIGHT" rates of one axis (the configurator's numbers: 1.00, 0.70, 0.00)."""

    rc_rate: Annotated[float, Field(gt=0, le=2.55)] = 1.0
    super_rate: Annotated[float, Field(ge=0, le=0.99)] = 0.7
    expo: Annotated[float, Field(ge=0, le=1)] = 0.0


class AxisRates(_Strict):
    roll: Rates = Rates()
    pitch: Rates = Rates()
    yaw: Rates = Rates()
    rate_limit_dps: Annotated[float, Field(gt=0, le=1998)] = 1998.0
    """Betaflight's rate_limit (the drone's own body-rate limit applies after it)."""


class ThrottleCurve(_Strict):
    mid: Annotated[float, Field(ge=0, le=1)] = 0.5
    expo: Annotated[float, Field(ge=0, le=1)] = 0.0


class Device(_Strict):
    index: Annotated[int, Field(ge=0)] | None = None
    """pygame's device index; None: the first joystick whose name contains ``name_contains``."""
    name_contains: str = ""
    stale_after_s: Annotated[float, Field(gt=0)] | None = 2.0
    """The stick is lost when no axis has moved for this long (an RC link in USB mode streams
    noise; a gamepad held perfectly still may not: set null to disable for such a device)."""


class PilotProfile(_Strict):
    pilot: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
    """The pilot's name: ``pilot`` in logs, tables and pilot_comparison."""
    axes: Axes
    rates: AxisRates = AxisRates()
    throttle: ThrottleCurve = ThrottleCurve()
    device: Device = Device()
    rate_type: Literal["betaflight"] = "betaflight"
    """Only Betaflight's own rates type for now ("actual" and "kiss" rates are not built in)."""


def load_profile(path: str | Path) -> PilotProfile:
    """Read and validate a pilot profile; bad input raises BadInputError naming file:line: field."""
    return load_model(PilotProfile, path)


def calibrate(raw: np.ndarray, axis: AxisMap) -> np.ndarray:
    """A raw roll, pitch or yaw axis value -> the stick in [-1, 1] (calibration, then deadband)."""
    raw = -np.asarray(raw, dtype=np.float64) if axis.invert else np.asarray(raw, dtype=np.float64)
    stick = np.where(raw >= axis.center, (raw - axis.center) / (axis.max - axis.center),
                     (raw - axis.center) / (axis.center - axis.min))
    stick = np.clip(stick, -1.0, 1.0)
    if axis.deadband:
        magnitude = np.abs(stick)
        stick = np.where(magnitude <= axis.deadband, 0.0, np.sign(stick) * (magnitude - axis.deadband) / (1 - axis.deadband))
    return stick


def calibrate_throttle(raw: np.ndarray, axis: ThrottleAxisMap) -> np.ndarray:
    """A raw throttle axis value -> the throttle stick in [0, 1] (min -> 0, max -> 1)."""
    raw = -np.asarray(raw, dtype=np.float64) if axis.invert else np.asarray(raw, dtype=np.float64)
    return np.clip((raw - axis.min) / (axis.max - axis.min), 0.0, 1.0)
