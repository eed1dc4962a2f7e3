"""Dynamics models as plugins: each owns its state and parameter types, its step, the telemetry
signals it produces and, where it has one, its CasADi twin.

    model = MODELS.get("nominal")
    params = model.make_params(drone, num_envs, delay_s=0.04)
    state = model.step(params, state, command, control_dt_s=0.01, substeps=4, integrator="rk4")
    values = model.telemetry(params, state)      # {signal name: [N] or [N, k] tensor}

Code outside a model reads its state through :meth:`DynamicsModel.telemetry` (named signals,
:mod:`sim.signals`), never by position. The realistic model (BEM rotors, voltage-limited
motors, battery; sim.realistic) produces the battery signals too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from torch import Tensor

from sim import quadrotor, realistic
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
    extend_state: Callable[[Any, Any], Any] | None = None
    """``extend_state(quad_state, params) -> state``: the model's state from a
    :class:`~sim.quadrotor.QuadState` (hover starts, buffer samples); None: the state is a QuadState."""
    integrators: tuple[str, ...] = ("euler", "rk4")
    vectorised_compile: bool = False
    """The env's compiled race step is vectorised over the envs (sim.compiled.INDUCTOR_OPTIONS): the
    realistic model runs 2x faster so; the nominal env gains ~10 % for 1.8x the compile time, which
    a training run's cold start pays (60-75 s -> ~130 s), so it keeps the default compile."""
    """The ``physics.integrator`` values its step supports."""

    def initial_state(self, quad_state: Any, params: Any) -> Any:
        """This model's state for a QuadState (its first fields)."""
        return quad_state if self.extend_state is None else self.extend_state(quad_state, params)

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
MODELS.register("realistic", DynamicsModel(
    name="realistic",
    description="BEM rotors (Glauert inflow, H-force, torque), voltage-limited motors, Thevenin battery, "
                "linear + quadratic body drag (sim.realistic)",
    params_type=realistic.RealisticParams, state_type=realistic.RealisticState,
    make_params=realistic.make_params, step=realistic.step,
    signals=("position_m", "velocity_mps", "orientation_xyzw", "body_rates_radps", "motor_thrust_n", "motor_throttle",
             "battery_voltage_v", "battery_current_a"),
    telemetry=realistic.telemetry, extend_state=realistic.extend_state, integrators=("euler",),
    vectorised_compile=True,
))
