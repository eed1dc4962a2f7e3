"""The nominal dynamics as CasADi functions: the symbolic twin of sim.quadrotor for planners and MPCs.

    f = quad_xdot_function(params)      # casadi.Function("quad_xdot", [x(17), u(4)], [xdot(17)])
    g = rigid_body_xdot_function(params)  # 13 states, the four rotor thrusts as inputs (ideal motors)

x = [p (3), v (3), q xyzw (4), omega (3), rotor thrust (4)], u = rotor thrust commands; the same
equations as :func:`sim.quadrotor.state_derivative` (tests check they match on random states).
"""

from __future__ import annotations

import casadi as ca

from sim.quadrotor import GRAVITY_MPS2, QuadParams

STATE_NAMES = (
    "px", "py", "pz", "vx", "vy", "vz", "qx", "qy", "qz", "qw", "wx", "wy", "wz", "f0", "f1", "f2", "f3",
)  # fmt: skip


def _row(params: QuadParams, index: int) -> dict[str, object]:
    return {name: value[index].detach().cpu().double().numpy() for name, value in params._asdict().items()}


def _rigid_body(values: dict, x13: ca.SX, thrust: ca.SX) -> ca.SX:
    v, q, w = x13[3:6], x13[6:10], x13[10:13]
    qx, qy, qz, qw = q[0], q[1], q[2], q[3]
    rot = ca.vertcat(
        ca.horzcat(1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)),
        ca.horzcat(2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)),
        ca.horzcat(2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)),
    )
    wrench = ca.DM(values["allocation"]) @ thrust
    drag = ca.DM(values["drag_coef_nspm"])
    v_body = rot.T @ v
    collective = wrench[0] * (1 + float(values["lift_coef_s2pm2"]) * (v_body[0] ** 2 + v_body[1] ** 2))
    force_body = ca.vertcat(-drag[0] * v_body[0], -drag[1] * v_body[1], -drag[2] * v_body[2] + collective)
    accel = rot @ force_body / float(values["mass_kg"]) - ca.DM([0.0, 0.0, GRAVITY_MPS2])
    inertia = ca.DM(values["inertia_kgm2"])
    alpha = (wrench[1:4] - ca.cross(w, inertia * w)) / inertia
    q_dot = 0.5 * ca.vertcat(qw * w + ca.cross(ca.vertcat(qx, qy, qz), w), -ca.dot(ca.vertcat(qx, qy, qz), w))
    return ca.vertcat(v, accel, q_dot, alpha)


def rigid_body_xdot_function(params: QuadParams, index: int = 0) -> ca.Function:
    """13-state rigid body of env ``index``; inputs are the four rotor thrusts produced (N)."""
    values = _row(params, index)
    x = ca.SX.sym("x", 13)
    thrust = ca.SX.sym("thrust_n", 4)
    return ca.Function("rigid_body_xdot", [x, thrust], [_rigid_body(values, x, thrust)], ["x", "thrust_n"], ["xdot"])


def quad_xdot_function(params: QuadParams, index: int = 0) -> ca.Function:
    """17-state model of env ``index`` with first-order motors; inputs are rotor thrust commands (N)."""
    values = _row(params, index)
    x = ca.SX.sym("x", 17)
    u = ca.SX.sym("thrust_cmd_n", 4)
    thrust = x[13:17]
    thrust_dot = (float(values["thrust_scale"]) * u - thrust) / float(values["motor_time_constant_s"])
    xdot = ca.vertcat(_rigid_body(values, x[0:13], thrust), thrust_dot)
    return ca.Function("quad_xdot", [x, u], [xdot], ["x", "thrust_cmd_n"], ["xdot"])


def rk4_step_function(xdot: ca.Function, dt_s: float, *, steps: int = 1) -> ca.Function:
    """x_next = RK4(xdot, x, u) over ``dt_s`` in ``steps`` equal steps, u held constant."""
    x = ca.SX.sym("x", xdot.size1_in(0))
    u = ca.SX.sym("u", xdot.size1_in(1))
    h = dt_s / steps
    y = x
    for _ in range(steps):
        k1 = xdot(y, u)
        k2 = xdot(y + 0.5 * h * k1, u)
        k3 = xdot(y + 0.5 * h * k2, u)
        k4 = xdot(y + h * k3, u)
        y = y + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(f"{xdot.name()}_rk4", [x, u], [y], ["x", "u"], ["x_next"])
