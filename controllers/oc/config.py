"""Typed configuration of the optimal-control stack: planner, tracking MPC, contouring MPC.

Units are in the field names; unknown keys are rejected; every model is frozen (hashable
inputs: the planner's cache key is computed from its config's JSON).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
Fraction = Annotated[float, Field(gt=0, le=1)]

NlpSolver = Literal["fatrop", "ipopt"]
QpSolver = Literal["daqp", "qpoases", "osqp", "qrqp", "hpipm", "proxqp"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class PlannerConfig(_Strict):
    """Time-optimal planner: multiple shooting with one optimised duration per gate-to-gate segment.

    The model is the simulator's nominal model (17 states: rigid body, low-level rate controller
    without saturation, first-order motors); its inputs are the race command (collective thrust,
    body rates). Every rotor thrust command the rate controller asks for must lie in
    [0, ``thrust_fraction`` x thrust_max] and every body rate within ``rate_fraction`` x limit, so
    the sim's mixer never saturates along the plan and a tracking controller has some authority left.
    """

    nodes_per_m: Positive = 1.6
    """Shooting nodes per metre of straight-line distance between consecutive gates."""
    min_nodes_per_segment: Annotated[int, Field(ge=2, le=200)] = 8
    thrust_fraction: Fraction = 0.9
    """Fraction of each rotor's maximum thrust the plan may use."""
    rate_fraction: Fraction = 0.9
    """Fraction of the body-rate limits the plan may use (commands and states)."""
    gate_margin_m: NonNegative = 0.15
    """Distance kept, beyond the drone's collision radius, between the gate crossing and the opening's edge."""
    gate_pass_depth_m: NonNegative = 0.1
    """The shooting nodes before and after a gate's node lie at least this far behind and beyond its plane:
    the plan flies through the gate, not up to its plane and back (a tracking controller's error
    would then miss the crossing)."""
    min_altitude_m: NonNegative = 0.3
    arena_margin_m: NonNegative = 0.5
    """Distance kept from the arena's walls and ceiling."""
    min_node_dt_s: Positive = 0.004
    max_node_dt_s: Positive = 0.08
    periodic: bool = True
    """Also plan one periodic lap (last gate -> ... -> last gate, end state = start state) after the first lap."""
    max_iter: Annotated[int, Field(ge=1)] = 3000
    tol: Positive = 1e-6
    point_mass_accel_fraction: Fraction = 0.6
    """The point-mass initial guess may use this fraction of the full thrust-to-weight acceleration."""
    attitude_guess: Literal["transport", "heading"] = "transport"
    """Initial attitudes along the point-mass path: transport turns each node's attitude from the one
    before by the smallest rotation that aligns the thrust; heading keeps the start's heading."""
    mu_strategy: Literal["adaptive", "monotone"] = "adaptive"
    """IPOPT's barrier parameter update."""
    expand: bool = True
    """Expand the problem's MX graph to SX before solving: its Jacobians and Hessians evaluate ~10x
    faster (split_s: 4 s of function evaluations instead of 48 s), for ~4 s more to build."""
    mumps_ordering: Literal["auto", "amd", "amf", "pord", "qamd"] = "qamd"
    """The fill-reducing ordering of MUMPS, IPOPT's linear solver (``mumps_pivot_order``). On split_s
    qamd and amd factorise the KKT system 1.5-2x faster per iteration than auto's choice, and took
    191 iterations instead of 335 to the same optimum with formulation v2 (BENCHMARKS.md, optimal control)."""

    @model_validator(mode="after")
    def _dt_range(self) -> PlannerConfig:
        if self.min_node_dt_s >= self.max_node_dt_s:
            raise ValueError("min_node_dt_s must be below max_node_dt_s")
        return self


class _MPCBase(_Strict):
    horizon_nodes: Annotated[int, Field(ge=2, le=200)] = 20
    node_dt_s: Positive = 0.05
    """Horizon = horizon_nodes x node_dt_s (1 s by default)."""
    method: Literal["rti", "nlp"] = "rti"
    """rti: one Gauss-Newton SQP step per control step on the condensed problem (controllers.oc.rti),
    the real-time scheme; nlp: solve the whole nonlinear program to ``tol`` every step with ``solver``."""
    qp_solver: QpSolver = "daqp"
    """The QP solver of the rti method (CasADi's conic plugins; dense QP in the horizon's inputs)."""
    sqp_iterations: Annotated[int, Field(ge=1, le=20)] = 1
    """rti: SQP steps per control step."""
    first_sqp_iterations: Annotated[int, Field(ge=1, le=50)] = 5
    """rti: SQP steps of the first solve after a reset (linearised along the reference)."""
    solver: NlpSolver = "fatrop"
    """The NLP solver of the nlp method."""
    max_iter: Annotated[int, Field(ge=1, le=1000)] = 50
    tol: Positive = 1e-4
    rate_fraction: Fraction = 1.0
    """Fraction of the body-rate limits the MPC may command."""
    thrust_fraction: Fraction = 1.0
    """Fraction of the maximum collective thrust the MPC may command."""
    rk4_steps_per_node: Annotated[int, Field(ge=1, le=8)] = 1
    jit: bool = False
    """Compile the problem's functions to C with the system compiler (gcc) when the controller is built
    (rti: the horizon's linearisation, cached under ``jit_dir``; nlp: the whole NLP, slow to compile)."""
    jit_dir: str | None = None
    """rti with jit: where compiled libraries are kept (default ``~/.cache/racing/casadi``)."""
    compensate_delay: bool = True
    """Predict the state through the commands already in flight (the actuation delay) before solving."""
    on_failure: Literal["raise", "fallback"] = "fallback"
    """raise: a :class:`sim.errors.SolverFailedError`; fallback: fly the previous plan's next input if one
    is left, otherwise a level-hover command, and count it in ``diagnostics['failed']``."""

    @property
    def horizon_s(self) -> float:
        return self.horizon_nodes * self.node_dt_s


class MPCConfig(_MPCBase):
    """Trajectory-tracking MPC: quadratic cost on the deviation from the time-indexed reference."""

    model: Literal["reduced", "full"] = "full"
    """full: the planner's 17-state model (motors, exact rate controller): tracks split_s's first lap
    to 2 cm; reduced: 14 states (rate loop and collective lag, controllers.oc.model.reduced_model),
    cheaper per iteration but its neglected motor lag makes it lose the reference after two gates."""

    q_position_per_m2: NonNegative = 200.0
    q_velocity_per_m2ps2: NonNegative = 2.0
    q_attitude: NonNegative = 20.0
    """Weight of |q - q_ref|^2 (sign-aligned unit quaternions)."""
    q_rates_per_rad2ps2: NonNegative = 0.05
    """Weight of the body-rate state's deviation."""
    r_collective_per_m2ps4: NonNegative = 0.05
    r_rates_per_rad2ps2: NonNegative = 0.05
    """Weights of the command deviations from the reference's commands."""
    terminal_scale: NonNegative = 5.0


class MPCCConfig(_MPCBase):
    """Contouring MPC: progress along the planned path against contouring and lag errors.

    Cost per node: q_contour(theta) |e_c|^2 + q_lag e_l^2 + r_rates |omega_cmd|^2 + r_collective (c - g)^2
    + r_progress_accel (dv_theta)^2 - rho v_theta.
    """

    rho_progress_per_mps: NonNegative = 1.0
    q_contour_per_m2: NonNegative = 1000.0
    q_contour_gate_gain: NonNegative = 10.0
    """Near a gate the contouring weight is q_contour x (1 + gain x exp(-d^2 / (2 sigma^2))), d the path
    distance to the gate's passage (as in Romero et al. 2022): tight through the gates, free between."""
    gate_sigma_m: Positive = 1.0
    q_lag_per_m2: NonNegative = 300.0
    r_rates_per_rad2ps2: NonNegative = 0.02
    q_omega_per_rad2ps2: NonNegative = 0.01
    r_collective_per_m2ps4: NonNegative = 0.002
    r_progress_accel_per_m2ps4: NonNegative = 0.001
    max_progress_speed_mps: Positive = 40.0
    max_progress_accel_mps2: Positive = 80.0
    laps: Annotated[int, Field(ge=1, le=20)] = 4
    """Laps of path the spline covers (the first lap, then periodic laps)."""
