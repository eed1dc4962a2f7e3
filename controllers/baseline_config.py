"""The scripted baseline pilot's parameters (no torch here: specs validate them cheaply)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class BaselineConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    max_speed_mps: float = Field(4.0, gt=0)
    lookahead_m: float = Field(1.5, gt=0)
    align_gain: float = Field(2.0, ge=0)
    max_backoff_m: float = Field(3.0, ge=0)
    position_gain_per_s: float = Field(1.5, gt=0)
    velocity_gain_per_s: float = Field(3.0, gt=0)
    attitude_gain_per_s: float = Field(6.0, gt=0)
    max_tilt_deg: float = Field(40.0, gt=0, lt=90)
    min_altitude_m: float = Field(0.6, ge=0)
