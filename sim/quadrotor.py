"""Nominal quadrotor model: batched parameters, state, and the pure step function.

Everything is batched over N envs (leading dimension), in torch, device- and dtype-agnostic.

    step(params, state, command) -> state

``command`` is the study's interface: mass-normalised collective thrust (m/s^2) and body rates
(rad/s, FLU). Inside one control step the model runs ``substeps`` integration steps; at each one
the delayed command goes through the low-level body-rate controller (P on the rate error plus
gyroscopic feed-forward), a mixer that saturates with roll/pitch first, then yaw, then collective,
first-order motors, and the 6-DoF rigid body with linear body drag.

Physical parameters are batched data (:class:`QuadParams`), so domain randomisation is
``params -> params``. Quaternions are ``xyzw`` (the platform's convention) everywhere.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch
from torch import Tensor

from sim.drone import DroneSpec

GRAVITY_MPS2 = 9.81
Integrator = Literal["euler", "rk4"]


class QuadParams(NamedTuple):
    """Per-env physical parameters; every field has a leading env dimension N."""

    mass_kg: Tensor  # [N] true mass
    model_mass_kg: Tensor  # [N] mass the low-level controller assumes (the drone file's)
    inertia_kgm2: Tensor  # [N, 3] diagonal, body axes
    allocation: Tensor  # [N, 4, 4] motor thrusts -> [collective N, torque x, y, z N m]
    mixer: Tensor  # [N, 4, 4] inverse of the nominal allocation
    thrust_max_n: Tensor  # [N] per motor, as commanded (before thrust_scale)
    motor_time_constant_s: Tensor  # [N]
    drag_coef_nspm: Tensor  # [N, 3] body-frame linear drag
    thrust_scale: Tensor  # [N] true thrust / commanded thrust (thrust-map error)
    rate_gain_per_s: Tensor  # [N, 3]
    rate_limit_radps: Tensor  # [N, 3]
    delay_s: Tensor  # [N] actuation delay
    lift_coef_s2pm2: Tensor  # [N] translational lift: collective thrust x (1 + c |v_body_xy|^2); 0 nominally

    @property
    def num_envs(self) -> int:
        return self.mass_kg.shape[0]

    @property
    def collective_max_mps2(self) -> Tensor:
        """[N] the largest mass-normalised collective thrust command."""
        return 4 * self.thrust_max_n / self.model_mass_kg

    def where(self, mask: Tensor, other: QuadParams) -> QuadParams:
        """Fields of ``other`` for the envs in ``mask`` ([N] bool), of ``self`` elsewhere."""
        return QuadParams(
            *(torch.where(mask.view(-1, *([1] * (a.dim() - 1))), b, a) for a, b in zip(self, other, strict=True))
        )


class QuadState(NamedTuple):
    """Batched quadrotor state (world ENU, body FLU)."""

    p_world_m: Tensor  # [N, 3]
    v_world_mps: Tensor  # [N, 3]
    q_world_from_body_xyzw: Tensor  # [N, 4]
    omega_body_radps: Tensor  # [N, 3]
    motor_thrust_n: Tensor  # [N, 4] thrust each rotor produces now
    command_history: Tensor  # [N, K, 4] the last K commands, newest first (the delay line)

    def where(self, mask: Tensor, other: QuadState) -> QuadState:
        return QuadState(
            *(torch.where(mask.view(-1, *([1] * (a.dim() - 1))), b, a) for a, b in zip(self, other, strict=True))
        )


def allocation_matrix(spec: DroneSpec) -> list[list[float]]:
    """Rows: collective thrust, roll torque (sum y f), pitch torque (-sum x f), yaw torque."""
    return [
        [1.0] * 4,
        [rotor.position_m[1] for rotor in spec.rotors],
        [-rotor.position_m[0] for rotor in spec.rotors],
        [rotor.yaw_sign * spec.yaw_torque_per_thrust_m for rotor in spec.rotors],
    ]


def make_params(
    spec: DroneSpec,
    num_envs: int,
    *,
    delay_s: float = 0.04,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> QuadParams:
    """Nominal parameters of ``spec``, repeated for ``num_envs`` envs."""

    def rep(values: object) -> Tensor:
        t = torch.as_tensor(values, device=device, dtype=torch.float64)
        return t.expand(num_envs, *t.shape).to(dtype).clone()

    allocation = torch.tensor(allocation_matrix(spec), dtype=torch.float64)
    return QuadParams(
        mass_kg=rep(spec.mass_kg),
        model_mass_kg=rep(spec.mass_kg),
        inertia_kgm2=rep(spec.inertia_kgm2),
        allocation=rep(allocation),
        mixer=rep(torch.linalg.inv(allocation)),
        thrust_max_n=rep(spec.thrust_max_per_motor_n),
        motor_time_constant_s=rep(spec.motor_time_constant_s),
        drag_coef_nspm=rep(spec.linear_drag_coef_nspm),
        thrust_scale=rep(1.0),
        rate_gain_per_s=rep(spec.rate_controller_gain_per_s),
        rate_limit_radps=rep(spec.body_rate_limit_radps),
        delay_s=rep(delay_s),
        lift_coef_s2pm2=rep(0.0),
    )


def history_length(max_delay_s: float, control_dt_s: float) -> int:
    """Commands the delay line must keep for delays up to ``max_delay_s``."""
    return int(math.ceil(max_delay_s / control_dt_s - 1e-9)) + 1


# --- kernels -----------------------------------------------------------------------------------
# The physics is written on per-component [N] tensors (structure of arrays): every output element
# depends only on its own env, so torch.compile fuses a whole control step into one loop over the
# envs without recomputation, and eager torch runs the same code unchanged.

V3 = tuple[Tensor, Tensor, Tensor]


def _rotation(qx: Tensor, qy: Tensor, qz: Tensor, qw: Tensor) -> tuple[Tensor, ...]:
    """Row-major world_from_body matrix entries of an xyzw unit quaternion."""
    xx, yy, zz = qx * qx, qy * qy, qz * qz
    xy, xz, yz, wx, wy, wz = qx * qy, qx * qz, qy * qz, qw * qx, qw * qy, qw * qz
    return (
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    )  # fmt: skip


def _cross(a: V3, b: V3) -> V3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _max4(a: Tensor, b: Tensor, c: Tensor, d: Tensor) -> Tensor:
    return torch.maximum(torch.maximum(a, b), torch.maximum(c, d))


def _min4(a: Tensor, b: Tensor, c: Tensor, d: Tensor) -> Tensor:
    return torch.minimum(torch.minimum(a, b), torch.minimum(c, d))


def rotation_matrix(q_xyzw: Tensor) -> Tensor:
    """[..., 4] unit quaternions (xyzw) -> [..., 3, 3] world_from_body rotation matrices."""
    entries = _rotation(*q_xyzw.unbind(-1))
    return torch.stack(entries, -1).reshape(*q_xyzw.shape[:-1], 3, 3)


def quat_from_yaw(yaw_rad: Tensor) -> Tensor:
    """[...] yaw angles -> [..., 4] xyzw quaternions of a level attitude."""
    half = yaw_rad / 2
    zero = torch.zeros_like(half)
    return torch.stack((zero, zero, torch.sin(half), torch.cos(half)), -1)


def _quat_derivative(q: tuple[Tensor, ...], w: V3) -> tuple[Tensor, ...]:
    """dq/dt = q (x) [omega, 0] / 2 for a body-frame angular velocity (xyzw components)."""
    qx, qy, qz, qw = q
    c = _cross((qx, qy, qz), w)
    return (
        0.5 * (qw * w[0] + c[0]),
        0.5 * (qw * w[1] + c[1]),
        0.5 * (qw * w[2] + c[2]),
        -0.5 * (qx * w[0] + qy * w[1] + qz * w[2]),
    )


class _Consts(NamedTuple):
    """Per-env parameters unpacked into [N] components once per control step."""

    mass: Tensor
    model_mass: Tensor
    j: V3
    alloc: tuple[tuple[Tensor, ...], ...]  # 4 rows x 4 motors
    mixer: tuple[tuple[Tensor, ...], ...]  # 4 motors x 4 wrench components
    f_max: Tensor
    tau_m: Tensor
    drag: V3
    scale: Tensor
    gain: V3
    lift: Tensor


def _consts(params: QuadParams) -> _Consts:
    return _Consts(
        mass=params.mass_kg,
        model_mass=params.model_mass_kg,
        j=params.inertia_kgm2.unbind(-1),
        alloc=tuple(row.unbind(-1) for row in params.allocation.unbind(1)),
        mixer=tuple(row.unbind(-1) for row in params.mixer.unbind(1)),
        f_max=params.thrust_max_n,
        tau_m=params.motor_time_constant_s,
        drag=params.drag_coef_nspm.unbind(-1),
        scale=params.thrust_scale,
        gain=params.rate_gain_per_s.unbind(-1),
        lift=params.lift_coef_s2pm2,
    )


def _motor_commands(k: _Consts, w: V3, command: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
    """Body-rate controller and mixer: command (collective, rates) -> motor thrust commands.

    Torque = J K (w_cmd - w) + w x J w. Saturation keeps attitude authority: roll/pitch
    differential thrust first (scaled down only if even it does not fit), then as much yaw as
    fits, then the collective is shifted to fit.
    """
    jw = (k.j[0] * w[0], k.j[1] * w[1], k.j[2] * w[2])
    gyro = _cross(w, jw)
    tx, ty, tz = (k.j[i] * k.gain[i] * (command[i + 1] - w[i]) + gyro[i] for i in range(3))
    f_rp = [k.mixer[m][1] * tx + k.mixer[m][2] * ty for m in range(4)]
    f_yaw = [k.mixer[m][3] * tz for m in range(4)]
    spread_rp = _max4(*f_rp) - _min4(*f_rp)
    rp_scale = (k.f_max / spread_rp.clamp_min(1e-9)).clamp(max=1.0)
    f_rp = [f * rp_scale for f in f_rp]
    spread_rp = spread_rp * rp_scale
    f_att = [a + b for a, b in zip(f_rp, f_yaw, strict=True)]
    spread_att = _max4(*f_att) - _min4(*f_att)
    # spread(f_rp + s f_yaw) is convex in s: the chord bound gives a yaw scale that fits
    yaw_scale = ((k.f_max - spread_rp) / (spread_att - spread_rp).clamp_min(1e-9)).clamp(0.0, 1.0)
    f_att = [a + yaw_scale * b for a, b in zip(f_rp, f_yaw, strict=True)]
    low = -_min4(*f_att)
    high = k.f_max - _max4(*f_att)
    offset = torch.minimum(torch.maximum(command[0] * k.model_mass / 4, low), high)
    zero = torch.zeros_like(offset)
    return tuple(torch.minimum(torch.maximum(f + offset, zero), k.f_max) for f in f_att)


def _accelerations(k: _Consts, v: V3, q: tuple[Tensor, ...], w: V3, f: tuple[Tensor, ...]) -> tuple[V3, V3]:
    """World linear acceleration and body angular acceleration under motor thrusts f."""
    r = _rotation(*q)
    wrench = [k.alloc[row][0] * f[0] + k.alloc[row][1] * f[1] + k.alloc[row][2] * f[2] + k.alloc[row][3] * f[3] for row in range(4)]
    v_body = (r[0] * v[0] + r[3] * v[1] + r[6] * v[2], r[1] * v[0] + r[4] * v[1] + r[7] * v[2], r[2] * v[0] + r[5] * v[1] + r[8] * v[2])
    collective = wrench[0] * (1 + k.lift * (v_body[0] * v_body[0] + v_body[1] * v_body[1]))  # translational lift
    fb = (-k.drag[0] * v_body[0], -k.drag[1] * v_body[1], -k.drag[2] * v_body[2] + collective)
    accel = (
        (r[0] * fb[0] + r[1] * fb[1] + r[2] * fb[2]) / k.mass,
        (r[3] * fb[0] + r[4] * fb[1] + r[5] * fb[2]) / k.mass,
        (r[6] * fb[0] + r[7] * fb[1] + r[8] * fb[2]) / k.mass - GRAVITY_MPS2,
    )
    jw = (k.j[0] * w[0], k.j[1] * w[1], k.j[2] * w[2])
    gyro = _cross(w, jw)
    alpha = ((wrench[1] - gyro[0]) / k.j[0], (wrench[2] - gyro[1]) / k.j[1], (wrench[3] - gyro[2]) / k.j[2])
    return accel, alpha


def _derivative(k: _Consts, x: tuple[Tensor, ...], u: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
    v, q, w, f = x[3:6], x[6:10], x[10:13], x[13:17]
    accel, alpha = _accelerations(k, v, q, w, f)
    f_dot = tuple((k.scale * u[m] - f[m]) / k.tau_m for m in range(4))
    return (*v, *accel, *_quat_derivative(q, w), *alpha, *f_dot)


def _normalised(q: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
    inv = torch.rsqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return tuple(c * inv for c in q)


def _euler_substep(k: _Consts, x: tuple[Tensor, ...], u: tuple[Tensor, ...], h: float) -> tuple[Tensor, ...]:
    p, v, q, w, f = x[0:3], x[3:6], x[6:10], x[10:13], x[13:17]
    decay = torch.exp(-h / k.tau_m)
    f = tuple(k.scale * u[m] + (f[m] - k.scale * u[m]) * decay for m in range(4))
    accel, alpha = _accelerations(k, v, q, w, f)
    v = tuple(v[i] + accel[i] * h for i in range(3))
    p = tuple(p[i] + v[i] * h for i in range(3))
    w = tuple(w[i] + alpha[i] * h for i in range(3))
    dq = _quat_derivative(q, w)
    q = _normalised(tuple(q[i] + dq[i] * h for i in range(4)))
    return (*p, *v, *q, *w, *f)


def _rk4_substep(k: _Consts, x: tuple[Tensor, ...], u: tuple[Tensor, ...], h: float) -> tuple[Tensor, ...]:
    def add(a: tuple[Tensor, ...], b: tuple[Tensor, ...], c: float) -> tuple[Tensor, ...]:
        return tuple(ai + c * bi for ai, bi in zip(a, b, strict=True))

    k1 = _derivative(k, x, u)
    k2 = _derivative(k, add(x, k1, 0.5 * h), u)
    k3 = _derivative(k, add(x, k2, 0.5 * h), u)
    k4 = _derivative(k, add(x, k3, h), u)
    x = tuple(x[i] + (h / 6.0) * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]) for i in range(17))
    return (*x[0:6], *_normalised(x[6:10]), *x[10:17])


# --- public functions on batched tensors -----------------------------------------------------------


def motor_commands(params: QuadParams, omega_body: Tensor, command: Tensor) -> Tensor:
    """Low-level controller: a (clipped) command [N, 4] -> motor thrust commands [N, 4]."""
    return torch.stack(_motor_commands(_consts(params), omega_body.unbind(-1), command.unbind(-1)), -1)


def state_derivative(params: QuadParams, x: Tensor, motor_cmd_n: Tensor) -> Tensor:
    """Continuous-time dynamics xdot = f(x, u) of the 17-state model.

    x = [p (3), v (3), q xyzw (4), omega (3), motor thrust (4)]; u = motor thrust commands [N, 4].
    The CasADi twin (sim.symbolic) implements the same function.
    """
    return torch.stack(_derivative(_consts(params), x.unbind(-1), motor_cmd_n.unbind(-1)), -1)


def clip_command(params: QuadParams, command: Tensor) -> Tensor:
    """Clip collective to [0, max] and rates to the drone's limits."""
    collective = torch.minimum(command[:, :1].clamp_min(0.0), params.collective_max_mps2[:, None])
    rates = torch.maximum(torch.minimum(command[:, 1:], params.rate_limit_radps), -params.rate_limit_radps)
    return torch.cat((collective, rates), -1)


def delay_indices(params: QuadParams, *, control_dt_s: float, substeps: int, history: int) -> Tensor:
    """[N, substeps] index into the command history applied at each substep.

    At substep j of a control step (time j*h after the newest command), the applied command is
    the newest one issued at least ``delay_s`` earlier; delays are rounded to whole substeps.
    """
    h = control_dt_s / substeps
    delay_substeps = torch.round(params.delay_s / h).to(torch.int64)[:, None]
    j = torch.arange(substeps, device=delay_substeps.device)[None, :]
    return torch.div(delay_substeps - j + substeps - 1, substeps, rounding_mode="floor").clamp(0, history - 1)


def step(
    params: QuadParams,
    state: QuadState,
    command: Tensor,
    *,
    control_dt_s: float = 0.01,
    substeps: int = 4,
    integrator: Integrator = "euler",
) -> QuadState:
    """Advance every env by one control step under ``command`` [N, 4] (collective m/s^2, rates rad/s).

    ``euler`` is semi-implicit Euler with exact first-order motors; ``rk4`` is classic RK4 of
    :func:`state_derivative` with the motor command held over each substep.
    """
    command = clip_command(params, command)
    history = torch.cat((command[:, None, :], state.command_history[:, :-1]), 1)
    index = delay_indices(params, control_dt_s=control_dt_s, substeps=substeps, history=history.shape[1])
    h = control_dt_s / substeps
    k = _consts(params)
    substep = _rk4_substep if integrator == "rk4" else _euler_substep
    x = torch.cat(state[:5], -1).unbind(-1)
    for j in range(substeps):
        applied = torch.gather(history, 1, index[:, j, None, None].expand(-1, 1, 4))[:, 0].unbind(-1)
        u = _motor_commands(k, x[10:13], applied)
        x = substep(k, x, u, h)
    # one contiguous tensor per field, laid out as reset's states are: views of one stacked tensor
    # would differ in strides, and torch.compile would compile the step again for them
    return QuadState(torch.stack(x[0:3], -1), torch.stack(x[3:6], -1), torch.stack(x[6:10], -1),
                     torch.stack(x[10:13], -1), torch.stack(x[13:17], -1), history)


def hover_state(
    params: QuadParams, position_m: Tensor, yaw_rad: Tensor, *, history: int, velocity_mps: Tensor | None = None
) -> QuadState:
    """Level states at ``position_m`` [N, 3] with motors and delay line at hover."""
    n = params.num_envs
    hover_thrust = params.mass_kg * GRAVITY_MPS2 / 4
    collective = params.mass_kg * GRAVITY_MPS2 / (params.thrust_scale * params.model_mass_kg)
    command = torch.cat((collective[:, None], torch.zeros_like(position_m)), -1)
    return QuadState(
        p_world_m=position_m,
        v_world_mps=torch.zeros_like(position_m) if velocity_mps is None else velocity_mps,
        q_world_from_body_xyzw=quat_from_yaw(yaw_rad),
        omega_body_radps=torch.zeros_like(position_m),
        motor_thrust_n=hover_thrust[:, None].expand(n, 4).clone(),
        command_history=command[:, None, :].expand(n, history, 4).clone(),
    )
