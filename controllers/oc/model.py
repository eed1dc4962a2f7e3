"""The simulator's nominal model driven by the race command, as CasADi functions.

The planner and both MPCs share one model: sim.symbolic's 17-state quadrotor (rigid body, linear
body drag, first-order motors) behind the sim's low-level body-rate controller and mixer without
saturation (the constraints keep every rotor command inside its limits instead):

    x = [p (3), v (3), q xyzw (4), omega (3), rotor thrust (4)]
    u = [collective thrust (m/s^2), body-rate commands (rad/s, FLU)]   (the race command)
    motor_cmd = mixer @ [model_mass * c, J K (omega_cmd - omega) + omega x J omega]
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import torch

from sim.drone import DroneSpec
from sim.quadrotor import QuadParams, make_params
from sim.symbolic import quad_xdot_function

NX, NU = 17, 4


@dataclass(frozen=True)
class CommandModel:
    """CasADi functions of a drone's nominal model under race commands, and its limits."""

    xdot: ca.Function  # (x[17], u[4]) -> xdot[17]
    motor_command: ca.Function  # (x[17], u[4]) -> rotor thrust commands[4] (N), unsaturated
    mass_kg: float
    thrust_max_n: float  # per rotor, as commanded
    collective_max_mps2: float
    rate_limit_radps: np.ndarray  # [3]

    def rk4(self, steps: int = 1) -> ca.Function:
        """x_next = RK4(x, u, dt_s) in ``steps`` equal steps: (x, u, dt_s) -> x_next."""
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        dt = ca.SX.sym("dt_s")
        h = dt / steps
        y = x
        for _ in range(steps):
            k1 = self.xdot(y, u)
            k2 = self.xdot(y + 0.5 * h * k1, u)
            k3 = self.xdot(y + 0.5 * h * k2, u)
            k4 = self.xdot(y + h * k3, u)
            y = y + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function("quad_cmd_rk4", [x, u, dt], [y], ["x", "u", "dt_s"], ["x_next"])


def nominal_params(drone: DroneSpec) -> QuadParams:
    return make_params(drone, 1, delay_s=0.0, dtype=torch.float64)


def command_model(drone: DroneSpec, params: QuadParams | None = None) -> CommandModel:
    """The model of ``drone`` (its nominal parameters unless ``params`` for one env is given)."""
    params = params if params is not None else nominal_params(drone)
    quad = quad_xdot_function(params, 0)
    inertia = params.inertia_kgm2[0].numpy()
    gain = params.rate_gain_per_s[0].numpy()
    mixer = ca.DM(params.mixer[0].numpy())
    model_mass = float(params.model_mass_kg[0])
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    w = x[10:13]
    jw = ca.DM(inertia) * w
    torque = ca.DM(inertia * gain) * (u[1:4] - w) + ca.cross(w, jw)
    motor = mixer @ ca.vertcat(model_mass * u[0], torque)
    motor_fn = ca.Function("motor_command", [x, u], [motor], ["x", "u"], ["motor_cmd_n"])
    xdot = ca.Function("quad_cmd_xdot", [x, u], [quad(x, motor)], ["x", "u"], ["xdot"])
    return CommandModel(
        xdot=xdot,
        motor_command=motor_fn,
        mass_kg=float(params.mass_kg[0]),
        thrust_max_n=float(params.thrust_max_n[0]),
        collective_max_mps2=float(params.collective_max_mps2[0]),
        rate_limit_radps=params.rate_limit_radps[0].numpy().copy(),
    )


def quat_from_z_yaw(z_world: np.ndarray, yaw_rad: float) -> np.ndarray:
    """xyzw quaternion of the attitude whose body z is ``z_world`` and whose heading is ``yaw_rad``."""
    z = z_world / np.linalg.norm(z_world)
    x_c = np.array([np.cos(yaw_rad), np.sin(yaw_rad), 0.0])
    y = np.cross(z, x_c)
    y /= max(np.linalg.norm(y), 1e-9)
    x = np.cross(y, z)
    return quat_from_matrix(np.column_stack((x, y, z)))


def quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """xyzw unit quaternion (w >= 0) of a rotation matrix."""
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s])
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = np.array([0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s])
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = np.array([(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = np.array([(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def attitudes_along(z_world: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """xyzw quaternions [K, 4] whose body z follows ``z_world`` [K, 3] from ``q0``, each turned from the
    one before by the smallest rotation (parallel transport: no yaw about the body's z, no flip where
    the thrust direction passes the horizontal, as a fixed heading has)."""
    z = z_world / np.linalg.norm(z_world, axis=1, keepdims=True)
    out = np.empty((len(z), 4))
    q = q0 / np.linalg.norm(q0)
    for k in range(len(z)):
        if k > 0:
            a, b = z[k - 1], z[k]
            axis = np.cross(a, b)
            s, c = np.linalg.norm(axis), float(np.clip(a @ b, -1.0, 1.0))
            if s > 1e-12:
                half = 0.5 * np.arctan2(s, c)
                q = _qmul(np.concatenate((axis / s * np.sin(half), [np.cos(half)])), q)
                q /= np.linalg.norm(q)
        out[k] = q
    return out


def body_rates_between(q0: np.ndarray, q1: np.ndarray, dt_s: float) -> np.ndarray:
    """Constant body rate (rad/s) that turns xyzw ``q0`` into ``q1`` in ``dt_s``."""
    x0, y0, z0, w0 = q0
    conj = np.array([-x0, -y0, -z0, w0])
    d = _qmul(conj, q1)
    if d[3] < 0:
        d = -d
    angle = 2.0 * np.arctan2(np.linalg.norm(d[:3]), d[3])
    axis = d[:3] / max(np.linalg.norm(d[:3]), 1e-12)
    return axis * angle / dt_s


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


NX_MPC = 14


@dataclass(frozen=True)
class ReducedModel:
    """The MPCs' cheaper model: 14 states [p, v, q xyzw, omega, collective c (m/s^2)], the race command
    as input; the rate loop is omega_dot = K (omega_cmd - omega) (exact for the sim's controller
    without saturation), the collective follows its command through the motors' first-order lag
    (the lag of the rate loop's torques is neglected). An RK4 step's Hessian costs ~6x less than
    the full model's, which is what makes a 100 Hz MPC affordable on one core."""

    xdot: ca.Function  # (x[14], u[4]) -> xdot[14]

    def rk4(self, steps: int = 1) -> ca.Function:
        x = ca.SX.sym("x", NX_MPC)
        u = ca.SX.sym("u", NU)
        dt = ca.SX.sym("dt_s")
        h = dt / steps
        y = x
        for _ in range(steps):
            k1 = self.xdot(y, u)
            k2 = self.xdot(y + 0.5 * h * k1, u)
            k3 = self.xdot(y + 0.5 * h * k2, u)
            k4 = self.xdot(y + h * k3, u)
            y = y + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function("reduced_rk4", [x, u, dt], [y], ["x", "u", "dt_s"], ["x_next"])


def reduced_model(drone: DroneSpec) -> ReducedModel:
    params = nominal_params(drone)
    mass = float(params.mass_kg[0])
    drag = params.drag_coef_nspm[0].numpy()
    gain = params.rate_gain_per_s[0].numpy()
    tau = float(params.motor_time_constant_s[0])
    x = ca.SX.sym("x", NX_MPC)
    u = ca.SX.sym("u", NU)
    v, q, w, c = x[3:6], x[6:10], x[10:13], x[13]
    qx, qy, qz, qw = q[0], q[1], q[2], q[3]
    rot = ca.vertcat(
        ca.horzcat(1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)),
        ca.horzcat(2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)),
        ca.horzcat(2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)),
    )
    v_body = rot.T @ v
    force_body = ca.vertcat(-drag[0] * v_body[0], -drag[1] * v_body[1], -drag[2] * v_body[2]) / mass
    accel = rot @ (force_body + ca.vertcat(0, 0, c)) - ca.DM([0.0, 0.0, 9.81])
    q_dot = 0.5 * ca.vertcat(qw * w + ca.cross(ca.vertcat(qx, qy, qz), w), -ca.dot(ca.vertcat(qx, qy, qz), w))
    xdot = ca.vertcat(v, accel, q_dot, ca.DM(gain) * (u[1:4] - w), (u[0] - c) / tau)
    return ReducedModel(ca.Function("reduced_xdot", [x, u], [xdot], ["x", "u"], ["xdot"]))


def reduce_state(x17: np.ndarray, mass_kg: float) -> np.ndarray:
    """[..., 17] full states -> [..., 14] reduced states (collective = total rotor thrust / mass)."""
    return np.concatenate((x17[..., :13], x17[..., 13:17].sum(-1, keepdims=True) / mass_kg), -1)
