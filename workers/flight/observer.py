"""Rotor thrusts a vehicle does not measure, estimated from what it does (an open-loop motor observer).

    motors = MotorObserver.for_drone(drone, delay_s=0.04, period_s=0.01)
    thrust_n = motors.update(thrust_n, omega_body_radps, command_history)   # [1, 4], once a cycle

A flight's state comes from the vehicle's estimator: position, velocity, attitude, body rates,
the battery. Its rotor thrusts are not in it (PX4 and ArduPilot publish motor outputs, not thrusts),
but a model-based controller's state has them (controllers.oc: the 17-state model, whose rotors lag
their commands by the motor time constant), and without them an MPC predicts through its delay line
from hover thrust whatever the vehicle is doing. The observer runs the simulator's own low-level
controller and first-order motors (sim.quadrotor, nominal parameters of the drone) on the measured
body rates and on the command that acted over the last cycle, the one sent ``delay_s`` earlier
(the delay line ``command_history``, newest first, one entry a cycle):

    f_cmd  = motor_commands(params, omega_measured, history[round(delay_s / period_s)])
    f_next = scale f_cmd + (f - scale f_cmd) exp(-period_s / tau)

the exact first-order step of ``sim.quadrotor``'s Euler integrator over one cycle (its substeps hold
the rates within a cycle; the observer holds the measured ones). It is open loop: a motor that
fails, or a thrust map that is off, is not seen (nothing measured says so).
"""

from __future__ import annotations

import math

import torch

from sim.drone import DroneSpec
from sim.quadrotor import QuadParams, make_params, motor_commands


class MotorObserver:
    """One vehicle's rotor thrust estimate, advanced once a loop cycle."""

    def __init__(self, params: QuadParams, *, period_s: float) -> None:
        if not period_s > 0:
            raise ValueError(f"the observer's period_s must be positive, got {period_s!r}")
        self.params = params
        self.period_s = float(period_s)
        self.delay_cycles = int(round(float(params.delay_s[0]) / self.period_s))
        self.decay = math.exp(-self.period_s / float(params.motor_time_constant_s[0]))
        self.scale = params.thrust_scale[:, None]

    @classmethod
    def for_drone(cls, drone: DroneSpec, *, delay_s: float, period_s: float,
                  dtype: torch.dtype = torch.float32) -> MotorObserver:
        return cls(make_params(drone, 1, delay_s=delay_s, dtype=dtype), period_s=period_s)

    def applied(self, command_history: torch.Tensor) -> torch.Tensor:
        """[1, 4] the command that acted over the last cycle (sent ``delay_s`` before it began)."""
        return command_history[:, min(self.delay_cycles, command_history.shape[1] - 1)]

    def update(self, thrust_n: torch.Tensor, omega_body_radps: torch.Tensor, command_history: torch.Tensor) -> torch.Tensor:
        """[1, 4] rotor thrusts now, from ``thrust_n`` one cycle ago, the measured body rates [1, 3]
        and the delay line [1, H, 4] whose newest entry is the command sent a cycle ago (all in the
        dtype the observer was made for)."""
        target = self.scale * motor_commands(self.params, omega_body_radps, self.applied(command_history))
        return target + (thrust_n - target) * self.decay
