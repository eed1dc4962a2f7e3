"""A robot at the sticks: the baseline pilot flies by stick positions (tests, demos, CI: no person).

    sticks: {source: autopilot, lookahead_m: 2.5}

Each control step the scripted baseline pilot (controllers.baseline) computes its command from the
state the flight loop measured; the command is turned into the stick positions that give it under
the pilot's profile (the inverse Betaflight rate curve per axis, the inverse throttle curve), and
the ``human`` controller maps those sticks back through the profile as it does a person's. Closed
loop, unlike a recorded stick file replayed open loop, so it completes laps over a real-time link
whose timing differs from the simulator a recording was made on; the whole stick path (profile,
curves, sticks in telemetry, recording) is the one a person's sticks take.
"""

from __future__ import annotations

import math

import numpy as np

from controllers.base import ControllerInput
from controllers.baseline import BaselineConfig, BaselinePilot
from controllers.human.profile import PilotProfile
from controllers.human.rates import (
    betaflight_rate_dps,
    inverse_betaflight_rate,
    inverse_throttle_curve,
    throttle_curve,
)
from controllers.human.sticks import Sticks
from sim.task import action_to_command


def sticks_of_command(t_s: float, command: np.ndarray, profile: PilotProfile, collective_max_mps2: float) -> Sticks:
    """The stick positions that command [collective_mps2, omega_body_radps (FLU)] under ``profile``."""
    rates, limit = profile.rates, profile.rates.rate_limit_dps
    roll = inverse_betaflight_rate(math.degrees(command[1]), **rates.roll.model_dump(), rate_limit_dps=limit)
    pitch = inverse_betaflight_rate(math.degrees(command[2]), **rates.pitch.model_dump(), rate_limit_dps=limit)
    yaw = inverse_betaflight_rate(-math.degrees(command[3]), **rates.yaw.model_dump(), rate_limit_dps=limit)
    throttle = inverse_throttle_curve(command[0] / collective_max_mps2, profile.throttle.mid, profile.throttle.expo)
    return Sticks(float(t_s), float(roll), float(pitch), float(yaw), float(throttle))


class AutopilotSticks:
    """A stick source that sees the state: ``observe(inputs)`` before each ``read(t_s)``."""

    TABLE_POINTS = 40_001
    """Samples of each curve for its inverse by interpolation (bisection, 60 halvings per axis, took
    5 ms a step: half a 100 Hz period); the curves are smooth, the error is below 1e-8 of full stick."""

    def __init__(self, env: object, profile: PilotProfile, *, lookahead_m: float = 2.5) -> None:
        self.pilot = BaselinePilot(env.track, env.drone, BaselineConfig(lookahead_m=lookahead_m))
        self.params, self.profile = env.params, profile
        self.collective_max_mps2 = float(env.params.collective_max_mps2[0])
        self._command: np.ndarray | None = None
        stick = np.linspace(-1.0, 1.0, self.TABLE_POINTS)
        rates = profile.rates
        self._rate_tables = [(betaflight_rate_dps(stick, **axis.model_dump(), rate_limit_dps=rates.rate_limit_dps), stick)
                             for axis in (rates.roll, rates.pitch, rates.yaw)]
        throttle = np.linspace(0.0, 1.0, self.TABLE_POINTS)
        self._throttle_table = (throttle_curve(throttle, profile.throttle.mid, profile.throttle.expo), throttle)

    def observe(self, inputs: ControllerInput) -> None:
        action = self.pilot.act(inputs).clamp(-1, 1)
        self._command = action_to_command(self.params, action)[0].double().numpy()

    def read(self, t_s: float) -> Sticks:
        if self._command is None:  # before the first state: hands off the sticks, throttle at hover
            hover = 9.81 / self.collective_max_mps2
            return Sticks(float(t_s), 0.0, 0.0, 0.0, float(inverse_throttle_curve(hover, self.profile.throttle.mid,
                                                                                     self.profile.throttle.expo)))
        c = self._command
        roll, pitch, yaw = (float(np.interp(dps, *table)) for dps, table in
                            zip((math.degrees(c[1]), math.degrees(c[2]), -math.degrees(c[3])), self._rate_tables, strict=True))
        throttle = float(np.interp(c[0] / self.collective_max_mps2, *self._throttle_table))
        return Sticks(float(t_s), roll, pitch, yaw, throttle)

    def close(self) -> None:
        return None
