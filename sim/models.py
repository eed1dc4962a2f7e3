"""Dynamics models as plugins: each owns its state and parameter types, its step, the telemetry
signals it produces and, where it has one, its CasADi twin.

    model = MODELS.get("nominal")
    params = model.make_params(drone, num_envs, delay_s=0.04)
    state = model.step(params, state, command, control_dt_s=0.01, substeps=4, integrator="rk4")
    values = model.telemetry(params, state)      # {signal name: [N] or [N, k] tensor}

Code outside a model reads its state through :meth:`DynamicsModel.telemetry` (named signals,
:mod:`sim.signals`), never by position. The realistic model (BEM rotors, battery) registers here
when it exists, producing the battery signals too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from torch import Tensor

from sim import quadrotor
from sim.registry import NameRegistry
from sim.signals import TELEMETRY


@dataclass(frozen=True)
class DynamicsModel:
    name: str
    description: str
    params_type: type
    state_type: type
    make_params: Callable[..., Any]
    """``make_params(drone_spec, num_envs, *, delay_s, device, dtype)``: the drone's nominal parameters."""
    step: Callable[..., Any]
    """``step(params, state, command, *, control_dt_s, substeps, integrator) -> state`` (pure)."""
    signals: tuple[str, ...]
    """The standard signals (sim.signals.TELEMETRY names) :attr:`telemetry` produces."""
    telemetry: Callable[[Any, Any], dict[str, Tensor]]
    """``telemetry(params, state)``: the produced signals of a batched state."""
    symbolic: Callable[[Any], Any] | None = None
    """``symbolic(params)``: the CasADi twin ``Function(x, u -> xdot)`` (casadi imported when called)."""

    def __post_init__(self) -> None:
        unknown = [name for name in self.signals if name not in TELEMETRY]
        if unknown:
            raise ValueError(f"model {self.name}: signals {unknown} are not declared in sim.signals.TELEMETRY")


def _nominal_telemetry(params: quadrotor.QuadParams, state: quadrotor.QuadState) -> dict[str, Tensor]:
    motors = state.motor_thrust_n
    return {
        "position_m": state.p_world_m,
        "velocity_mps": state.v_world_mps,
        "orientation_xyzw": state.q_world_from_body_xyzw,
        "body_rates_radps": state.omega_body_radps,
        "motor_thrust_n": motors,
        "motor_throttle": motors / (params.thrust_max_n * params.thrust_scale)[:, None],
    }


def _nominal_symbolic(params: quadrotor.QuadParams) -> Any:
    from sim.symbolic import quad_xdot_function  # late: casadi is only needed by planners and MPCs

    return quad_xdot_function(params)


MODELS: NameRegistry = NameRegistry("model")
MODELS.register("nominal", DynamicsModel(
    name="nominal",
    description="rigid body, first-order motors, linear body drag, rate controller and delay (sim.quadrotor)",
    params_type=quadrotor.QuadParams, state_type=quadrotor.QuadState,
    make_params=quadrotor.make_params, step=quadrotor.step,
    signals=("position_m", "velocity_mps", "orientation_xyzw", "body_rates_radps", "motor_thrust_n", "motor_throttle"),
    telemetry=_nominal_telemetry, symbolic=_nominal_symbolic,
))
