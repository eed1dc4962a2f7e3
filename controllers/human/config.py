"""The ``human`` controller type's params (torch-free: specs validate them without torch or pygame).

    controller:
      name: mck
      type: human
      params:
        profile: examples/pilots/gamepad.yaml          # the pilot's YAML profile (controllers.human.profile)
        sticks: {source: joystick}                     # or {source: scripted, path: tests/data/tiny_lap_sticks.csv}
        record: true                                   # optional: keep the sticks flown, as a stick file
        view: {camera: chase}                          # or fpv; null: no window

Paths are relative to the directory the job runs in (the repository root, as for policy checkpoints).
The profile is read and validated when the params are (its errors name the profile's file and line).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from controllers.human.profile import load_profile
from sim.errors import BadInputError


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class StickSourceParams(_Strict):
    source: Literal["joystick", "scripted", "autopilot"] = "joystick"
    """joystick: a person's gamepad or transmitter; scripted: a stick file replayed (open loop);
    autopilot: a robot at the sticks, the baseline pilot closed loop (controllers.human.autopilot)."""
    path: str | None = None
    """scripted: the stick file (CSV or NPZ of t_s, roll, pitch, yaw, throttle) replayed on race time."""
    on_end: Literal["lost", "hold"] = "lost"
    """scripted: what the end of the recording is: a lost stick (the failsafe) or the last sample held."""
    lookahead_m: Annotated[float, Field(gt=0)] = 2.5
    """autopilot: the baseline pilot's carrot distance along the track."""

    @model_validator(mode="after")
    def _path(self) -> StickSourceParams:
        if self.source == "scripted" and not self.path:
            raise ValueError("a scripted stick source needs path: (a stick file)")
        if self.source != "scripted" and self.path:
            raise ValueError("path: is for a scripted stick source")
        return self


class ViewParams(_Strict):
    camera: Literal["chase", "fpv"] = "chase"
    width_px: Annotated[int, Field(ge=160, le=3840)] = 960
    height_px: Annotated[int, Field(ge=120, le=2160)] = 540
    fov_deg: Annotated[float, Field(gt=20, lt=170)] = 90.0
    camera_uptilt_deg: Annotated[float, Field(ge=-30, le=60)] = 20.0
    """fpv: the camera's tilt above the body's x axis, as on a racing quad."""
    max_fps: Annotated[float, Field(ge=30, le=500)] = 120.0
    """Frames are drawn in the control loop, after each command, at most this often."""


class HumanParams(_Strict):
    profile: str
    """The pilot's profile YAML: axis mapping, calibration, rates, throttle curve and the pilot's name."""
    pilot: str | None = None
    """Overrides the profile's pilot name in logs (None: the profile's)."""
    sticks: StickSourceParams = StickSourceParams()
    record: bool | str = False
    """Keep the sticks the session flew as a stick file when it ends: true, beside the session's MCAP
    file (``logs/<experiment>/<run>/<rollout>.sticks.csv``, uploaded with the logs); a path, there
    instead (CSV, or NPZ by its suffix; relative to the job's working directory, which on Ray is a
    copy of the repository: give an absolute path)."""
    view: ViewParams | None = ViewParams()

    @field_validator("profile")
    @classmethod
    def _valid_profile(cls, value: str) -> str:
        try:
            load_profile(value)
        except BadInputError as exc:
            raise ValueError(f"bad pilot profile: {exc}") from None
        return value
