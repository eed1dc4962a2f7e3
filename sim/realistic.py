"""Realistic quadrotor model: blade-element momentum rotors, voltage-limited motors, a Thevenin battery.

The same batched, pure interface as the nominal model (:mod:`sim.quadrotor`)::

    step(params, state, command) -> state

with the same command (collective m/s^2, body rates), delay line, body-rate controller and mixer.
What differs is everything below the mixer, at every substep:

* **Thrust map** (the flight controller): a motor's thrust command becomes a throttle in [0, 1]
  through the rotors' nominal static thrust curve T = c w^2 and the *measured* pack voltage
  (full-throttle speed = speed per volt * V), so the commanded thrust is delivered while the
  throttle has headroom; the mixer saturates at what full throttle can give at that voltage.
* **Motors**: first-order speed dynamics towards throttle * speed per volt * pack voltage: as the
  battery sags, full-throttle speed and thrust fall.
* **Rotors** (per rotor, blade-element momentum theory, linear twist): the induced velocity solves
  Glauert's momentum equation ``T = 2 rho A v_i sqrt(V_xy^2 + (V_z + v_i)^2)`` jointly with the
  blade-element thrust ``C_T = (sigma a / 2) [theta0 (1/3 + mu^2/2) + theta_tw (1 + mu^2)/4 - lambda/2]``
  by a fixed number of Newton iterations warm-started from the previous substep. Thrust so drops
  with axial climb speed and grows with the advance ratio (translational lift). Profile drag gives
  the rotor torque ``C_Q = sigma c_d/8 (1 + 4.6 mu^2) + lambda C_T`` and the H-force
  ``C_H = sigma c_d mu / 4 + (sigma a / 2) mu lambda theta0 / 2`` against the in-plane airspeed.
* **Body drag**: linear plus quadratic, per body axis.
* **Battery**: one RC branch (Thevenin): ``V = V_oc(d) - R0 I - V1``, ``tau dV1/dt = R1 I - V1``,
  ``I = P_elec / V`` (solved exactly: a quadratic in V), consumed charge integrates I.

The rigid body is integrated by semi-implicit Euler (the nominal model's ``euler``); motor speeds
and the RC branch by their exact exponential step. Simplifications: the hub's airspeed is the
body's (no omega x r), no blade flapping, no rotor inertia torque, no vortex-ring fit (the Newton
step is kept bounded there), no regeneration (negative shaft power draws nothing).

Parameters (:class:`RealisticParams`) begin with :class:`~sim.quadrotor.QuadParams`' fields (all but
the last, the nominal model's translational-lift term: these rotors have their own), so
the command clipping, the action mapping and the common randomisations apply unchanged; the state
(:class:`RealisticState`) begins with :class:`~sim.quadrotor.QuadState`'s fields, so the race step,
the observation and the gate-pass buffer keep working. :func:`extend_state` turns any QuadState
(hover starts, buffer samples) into a realistic one.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import torch
from torch import Tensor

from sim.drone import DroneSpec
from sim.quadrotor import (
    GRAVITY_MPS2,
    QuadParams,
    QuadState,
    _consts,
    _cross,
    _motor_commands,
    _normalised,
    _quat_derivative,
    _rotation,
    clip_command,
    delay_indices,
)
from sim.quadrotor import make_params as nominal_params

NEWTON_ITERATIONS = 3
"""Newton steps of the induced-velocity solve per substep (warm-started from the last substep)."""
MAX_INDUCED_MPS = 60.0
MAX_ANGLE_OF_ATTACK_RAD = 0.5  # the drag polar is not extrapolated beyond stall
_EPS_MPS2 = 1e-4  # keeps sqrt(V_xy^2 + (V_z + v_i)^2) away from zero


class RealisticParams(NamedTuple):
    """Per-env parameters: QuadParams' fields (same meaning) but its last (lift_coef_s2pm2: the BEM
    rotors have their own translational lift), then the realistic model's."""

    mass_kg: Tensor
    model_mass_kg: Tensor
    inertia_kgm2: Tensor
    allocation: Tensor
    mixer: Tensor
    thrust_max_n: Tensor  # [N] per motor: the command range (static full throttle at the reference voltage)
    motor_time_constant_s: Tensor  # [N] of the motor speed
    drag_coef_nspm: Tensor  # [N, 3] linear body drag
    thrust_scale: Tensor  # [N] true rotor thrust / BEM thrust
    rate_gain_per_s: Tensor
    rate_limit_radps: Tensor
    delay_s: Tensor
    # --- realistic ---
    rotor_yaw_sign: Tensor  # [N, 4] sign of the body-z torque of each rotor's drag torque
    air_density_kgpm3: Tensor  # [N]
    rotor_radius_m: Tensor  # [N]
    rotor_solidity: Tensor  # [N]
    rotor_root_pitch_rad: Tensor  # [N] theta0
    rotor_twist_rad: Tensor  # [N] theta_tw, root to tip
    rotor_lift_slope_per_rad: Tensor  # [N]
    rotor_drag_coef_min: Tensor  # [N]
    rotor_drag_coef_per_rad2: Tensor  # [N]
    quadratic_drag_coef_nspm2: Tensor  # [N, 3] body frame
    motor_speed_per_volt_radps: Tensor  # [N] full-throttle rotor speed per pack volt
    motor_efficiency: Tensor  # [N] shaft power / electrical power
    avionics_power_w: Tensor  # [N]
    map_thrust_coef_nps2: Tensor  # [N] the flight controller's static thrust curve T = c w^2 (nominal)
    map_speed_per_volt_radps: Tensor  # [N] the flight controller's speed per volt (nominal)
    battery_cells: Tensor  # [N] in series (float)
    battery_capacity_ah: Tensor  # [N]
    battery_ocv_coefs_v: Tensor  # [N, 4] per cell, cubic in the depth of discharge
    battery_series_resistance_ohm: Tensor  # [N] pack
    battery_rc_resistance_ohm: Tensor  # [N] pack
    battery_rc_time_constant_s: Tensor  # [N]
    battery_initial_soc: Tensor  # [N] state of charge at reset, in [0, 1]

    @property
    def num_envs(self) -> int:
        return self.mass_kg.shape[0]

    @property
    def collective_max_mps2(self) -> Tensor:
        return 4 * self.thrust_max_n / self.model_mass_kg

    def where(self, mask: Tensor, other: RealisticParams) -> RealisticParams:
        return RealisticParams(
            *(torch.where(mask.view(-1, *([1] * (a.dim() - 1))), b, a) for a, b in zip(self, other, strict=True))
        )


class RealisticState(NamedTuple):
    """QuadState's fields first (same meaning), then the motors' and the battery's."""

    p_world_m: Tensor  # [N, 3]
    v_world_mps: Tensor  # [N, 3]
    q_world_from_body_xyzw: Tensor  # [N, 4]
    omega_body_radps: Tensor  # [N, 3]
    motor_thrust_n: Tensor  # [N, 4] thrust each rotor produces now
    command_history: Tensor  # [N, K, 4]
    motor_speed_radps: Tensor  # [N, 4]
    motor_throttle: Tensor  # [N, 4] in [0, 1]
    induced_velocity_mps: Tensor  # [N, 4]
    battery_charge_used_ah: Tensor  # [N]
    battery_rc_voltage_v: Tensor  # [N] V1, the RC branch
    battery_voltage_v: Tensor  # [N] terminal voltage under load
    battery_current_a: Tensor  # [N]

    def where(self, mask: Tensor, other: RealisticState) -> RealisticState:
        return RealisticState(
            *(torch.where(mask.view(-1, *([1] * (a.dim() - 1))), b, a) for a, b in zip(self, other, strict=True))
        )


# --- parameters --------------------------------------------------------------------------------


def static_thrust_coef(params: RealisticParams) -> Tensor:
    """[N] c of the BEM rotor's static thrust T = c w^2 (no airspeed; thrust_scale included).

    Hover momentum C_T = 2 lambda^2 meets the blade element C_T = b (theta0/3 + theta_tw/4 - lambda/2),
    b = sigma a / 2: 2 lambda^2 + (b/2) lambda - b theta = 0.
    """
    b = 0.5 * params.rotor_solidity * params.rotor_lift_slope_per_rad
    theta = params.rotor_root_pitch_rad / 3 + params.rotor_twist_rad / 4
    lam = (-0.5 * b + torch.sqrt(0.25 * b * b + 8 * b * theta)) / 4
    r = params.rotor_radius_m
    return params.thrust_scale * 2 * lam * lam * params.air_density_kgpm3 * math.pi * r**4


def make_params(
    spec: DroneSpec,
    num_envs: int,
    *,
    delay_s: float = 0.04,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> RealisticParams:
    """Nominal realistic parameters of ``spec`` (which needs a ``realistic:`` section)."""
    if spec.realistic is None:
        raise ValueError(f"drone {spec.name!r} has no 'realistic:' section: the realistic model cannot fly it")
    real = spec.realistic
    base = nominal_params(spec, num_envs, delay_s=delay_s, device=device, dtype=dtype)

    def rep(values: object) -> Tensor:
        t = torch.as_tensor(values, device=device, dtype=torch.float64)
        return t.expand(num_envs, *t.shape).to(dtype).clone()

    rotor, battery, motor = real.rotor, real.battery, real.motor
    params = RealisticParams(
        *base._replace(drag_coef_nspm=rep(real.body_drag.linear_coef_nspm))[:-1],  # all but lift_coef_s2pm2
        rotor_yaw_sign=rep([r.yaw_sign for r in spec.rotors]),
        air_density_kgpm3=rep(rotor.air_density_kgpm3),
        rotor_radius_m=rep(rotor.radius_m),
        rotor_solidity=rep(rotor.solidity),
        rotor_root_pitch_rad=rep(math.radians(rotor.root_pitch_deg)),
        rotor_twist_rad=rep(math.radians(rotor.twist_deg)),
        rotor_lift_slope_per_rad=rep(rotor.lift_slope_per_rad),
        rotor_drag_coef_min=rep(rotor.drag_coef_min),
        rotor_drag_coef_per_rad2=rep(rotor.drag_coef_per_rad2),
        quadratic_drag_coef_nspm2=rep(real.body_drag.quadratic_coef_nspm2),
        motor_speed_per_volt_radps=rep(0.0),  # calibrated below
        motor_efficiency=rep(motor.efficiency),
        avionics_power_w=rep(motor.avionics_power_w),
        map_thrust_coef_nps2=rep(0.0),
        map_speed_per_volt_radps=rep(0.0),
        battery_cells=rep(float(battery.cells)),
        battery_capacity_ah=rep(battery.capacity_ah),
        battery_ocv_coefs_v=rep(battery.ocv_coefs_v),
        battery_series_resistance_ohm=rep(battery.cells * battery.series_resistance_ohm_per_cell),
        battery_rc_resistance_ohm=rep(battery.cells * battery.rc_resistance_ohm_per_cell),
        battery_rc_time_constant_s=rep(battery.rc_time_constant_s),
        battery_initial_soc=rep(battery.initial_state_of_charge),
    )
    # calibration: full throttle on a static rotor, drawing from a fresh pack, gives thrust_max_n
    coef = static_thrust_coef(params)
    full_speed = torch.sqrt(params.thrust_max_n / coef)[:, None].expand(num_envs, 4)
    volt = _static_voltage(params.where(torch.ones_like(params.mass_kg, dtype=torch.bool),
                                        params._replace(battery_initial_soc=torch.ones_like(params.mass_kg))),
                           full_speed)
    speed_per_volt = full_speed[:, 0] / volt
    return params._replace(motor_speed_per_volt_radps=speed_per_volt, map_thrust_coef_nps2=coef,
                           map_speed_per_volt_radps=speed_per_volt.clone())


def _static_voltage(params: RealisticParams, speed: Tensor) -> Tensor:
    """[N] terminal voltage at the initial charge (RC relaxed) with the rotors at ``speed`` in still air."""
    c = _real_consts(params)
    thrust = static_thrust_coef(params)[:, None] * speed * speed
    vi = torch.sqrt(thrust / (c.thrust_scale * 2 * c.rho_a)[:, None])
    zero = torch.zeros_like(params.mass_kg)
    rot = _rotors(c, speed, vi, zero, zero, zero, NEWTON_ITERATIONS)
    charge = (1 - params.battery_initial_soc) * params.battery_capacity_ah
    volt, _ = _terminal(c, _open_circuit_v(c, charge), torch.zeros_like(charge), rot.power.sum(-1) / c.efficiency + c.avionics)
    return volt


# --- kernels -----------------------------------------------------------------------------------
# Everything per component, [N] tensors (one per rotor, per axis), as in sim.quadrotor: no output
# element depends on another column, so torch.compile fuses a control step into one loop over the
# envs (with [N, 4] rotor tensors and sums over rotors it recomputed chains: 13.6 k env-steps/s).


class _Consts(NamedTuple):
    rho_a: Tensor  # [N] air density * disc area
    radius: Tensor
    b: Tensor  # sigma a / 2
    sigma: Tensor
    theta0: Tensor
    theta_tw: Tensor
    theta_34: Tensor  # pitch at 3/4 radius
    cd_min: Tensor
    cd_2: Tensor
    thrust_scale: Tensor
    yaw_sign: tuple[Tensor, ...]  # per rotor
    alloc_roll: tuple[Tensor, ...]
    alloc_pitch: tuple[Tensor, ...]
    quad_drag: tuple[Tensor, Tensor, Tensor]
    kv: Tensor
    efficiency: Tensor
    avionics: Tensor
    map_coef: Tensor
    map_kv: Tensor
    cells: Tensor
    capacity: Tensor
    ocv: tuple[Tensor, Tensor, Tensor, Tensor]
    r0: Tensor
    r1: Tensor
    tau1: Tensor


def _real_consts(params: RealisticParams) -> _Consts:
    r = params.rotor_radius_m
    return _Consts(
        rho_a=params.air_density_kgpm3 * math.pi * r * r,
        radius=r,
        b=0.5 * params.rotor_solidity * params.rotor_lift_slope_per_rad,
        sigma=params.rotor_solidity,
        theta0=params.rotor_root_pitch_rad,
        theta_tw=params.rotor_twist_rad,
        theta_34=params.rotor_root_pitch_rad + 0.75 * params.rotor_twist_rad,
        cd_min=params.rotor_drag_coef_min,
        cd_2=params.rotor_drag_coef_per_rad2,
        thrust_scale=params.thrust_scale,
        yaw_sign=tuple(params.rotor_yaw_sign.unbind(-1)),
        alloc_roll=tuple(params.allocation[:, 1].unbind(-1)),
        alloc_pitch=tuple(params.allocation[:, 2].unbind(-1)),
        quad_drag=tuple(params.quadratic_drag_coef_nspm2.unbind(-1)),
        kv=params.motor_speed_per_volt_radps,
        efficiency=params.motor_efficiency,
        avionics=params.avionics_power_w,
        map_coef=params.map_thrust_coef_nps2,
        map_kv=params.map_speed_per_volt_radps,
        cells=params.battery_cells,
        capacity=params.battery_capacity_ah,
        ocv=tuple(params.battery_ocv_coefs_v.unbind(-1)),
        r0=params.battery_series_resistance_ohm,
        r1=params.battery_rc_resistance_ohm,
        tau1=params.battery_rc_time_constant_s,
    )


class _Rotor(NamedTuple):
    thrust: Tensor  # N
    power: Tensor  # shaft power, W (>= 0)
    torque: Tensor  # drag torque magnitude, N m
    h_coef: Tensor  # H-force per m/s of in-plane airspeed, N s/m
    induced: Tensor  # v_i, m/s


def _rotor(c: _Consts, speed: Tensor, induced: Tensor, vbx: Tensor, vby: Tensor, vbz: Tensor, iterations: int) -> _Rotor:
    """BEM of one rotor at ``speed`` [N] in the body airspeed (vbx, vby, vbz) [N] (per env, elementwise).

    Written in velocities (U = w R, lambda U = V_z + v_i, mu U = V_xy), so nothing divides by the
    rotor speed: T / (rho A) = b [theta0 (U^2/3 + V_xy^2/2) + theta_tw (U^2 + V_xy^2)/4 - (V_z + v_i) U / 2].
    """
    u = speed * c.radius
    u2 = u * u
    vxy2 = vbx * vbx + vby * vby
    vxy2_e = torch.minimum(vxy2, u2)  # the advance-ratio terms are not extrapolated past mu = 1
    blade = c.b * (c.theta0 * (u2 / 3 + vxy2_e / 2) + c.theta_tw * (u2 + vxy2_e) / 4)
    half_bu = 0.5 * c.b * u
    vi = induced
    for _ in range(iterations):  # Newton on 2 v_i s - (blade - b U (V_z + v_i) / 2) = 0
        lam = vbz + vi
        s = torch.sqrt(vxy2 + lam * lam + _EPS_MPS2)
        f = 2 * vi * s - blade + half_bu * lam
        df = torch.maximum(2 * s + 2 * vi * lam / s + half_bu, s + half_bu)  # bounded in descent
        vi = (vi - f / df).clamp(0.0, MAX_INDUCED_MPS)
    lam = vbz + vi
    t_aero = c.rho_a * (blade - half_bu * lam).clamp_min(0.0)
    # profile drag from the polar at the 3/4-radius angle of attack
    alpha = (c.theta_34 - lam / (0.75 * u + 1e-3)).clamp(-MAX_ANGLE_OF_ATTACK_RAD, MAX_ANGLE_OF_ATTACK_RAD)
    cd = c.cd_min + c.cd_2 * alpha * alpha
    power = (c.rho_a * c.sigma * cd / 8 * (u2 * u + 4.6 * u * vxy2_e) + t_aero * lam).clamp_min(0.0)
    torque = power / speed.clamp_min(1.0)
    h_coef = c.rho_a * (c.sigma * cd * u / 4 + c.b * c.theta0 * lam.clamp_min(0.0) / 2)
    return _Rotor(c.thrust_scale * t_aero, power, torque, h_coef, vi)


def _rotors(c: _Consts, speed: Tensor, induced: Tensor, vbx: Tensor, vby: Tensor, vbz: Tensor, iterations: int) -> _Rotor:
    """The four rotors of [N, 4] speeds and induced velocities: a _Rotor of [N, 4] tensors (outside the step)."""
    out = [_rotor(c, speed[:, m], induced[:, m], vbx, vby, vbz, iterations) for m in range(4)]
    return _Rotor(*(torch.stack(f, -1) for f in zip(*out, strict=True)))


def _open_circuit_v(c: _Consts, charge_ah: Tensor) -> Tensor:
    d = (charge_ah / c.capacity).clamp(0.0, 1.0)
    return c.cells * (c.ocv[0] + d * (c.ocv[1] + d * (c.ocv[2] + d * c.ocv[3])))


def _terminal(c: _Consts, v_oc: Tensor, v1: Tensor, power_w: Tensor) -> tuple[Tensor, Tensor]:
    """Terminal voltage and current drawing ``power_w``: V^2 - (V_oc - V1) V + P R0 = 0, upper root.

    Past the pack's largest power the root is clamped at the maximum-power point (V = E / 2).
    """
    e = v_oc - v1
    disc = (e * e - 4 * power_w * c.r0).clamp_min(0.0)
    volt = 0.5 * (e + torch.sqrt(disc))
    return volt, power_w / volt


def _substep(
    k, c: _Consts, x: tuple, applied: tuple[Tensor, ...], h: float, decay_motor: Tensor, decay_rc: Tensor,
) -> tuple:
    p, v, q, w, speed, vi, charge, v1, volt = x  # speed, vi: tuples of 4 [N] (one per rotor)
    # flight controller: mixer within what full throttle gives at the measured voltage, then throttle
    full_speed_map = c.map_kv * volt
    f_avail = c.map_coef * full_speed_map * full_speed_map
    f_cmd = _motor_commands(k._replace(f_max=torch.minimum(k.f_max, f_avail)), w, applied)
    throttle = tuple((torch.sqrt(f / c.map_coef) / full_speed_map).clamp(0.0, 1.0) for f in f_cmd)
    # motors: first order towards throttle * speed per volt * pack voltage (exact step)
    full_speed = c.kv * volt
    speed = tuple(u * full_speed + (om - u * full_speed) * decay_motor for u, om in zip(throttle, speed, strict=True))
    # rotors in the body-frame airspeed
    r = _rotation(*q)
    vb = (r[0] * v[0] + r[3] * v[1] + r[6] * v[2], r[1] * v[0] + r[4] * v[1] + r[7] * v[2],
          r[2] * v[0] + r[5] * v[1] + r[8] * v[2])
    rot = [_rotor(c, speed[m], vi[m], vb[0], vb[1], vb[2], NEWTON_ITERATIONS) for m in range(4)]
    thrust = tuple(rm.thrust for rm in rot)
    h_total = rot[0].h_coef + rot[1].h_coef + rot[2].h_coef + rot[3].h_coef
    qd = c.quad_drag
    fb = (
        -k.drag[0] * vb[0] - qd[0] * vb[0] * vb[0].abs() - h_total * vb[0],
        -k.drag[1] * vb[1] - qd[1] * vb[1] * vb[1].abs() - h_total * vb[1],
        -k.drag[2] * vb[2] - qd[2] * vb[2] * vb[2].abs() + thrust[0] + thrust[1] + thrust[2] + thrust[3],
    )
    accel = (
        (r[0] * fb[0] + r[1] * fb[1] + r[2] * fb[2]) / k.mass,
        (r[3] * fb[0] + r[4] * fb[1] + r[5] * fb[2]) / k.mass,
        (r[6] * fb[0] + r[7] * fb[1] + r[8] * fb[2]) / k.mass - GRAVITY_MPS2,
    )
    tau = (sum(c.alloc_roll[m] * thrust[m] for m in range(4)), sum(c.alloc_pitch[m] * thrust[m] for m in range(4)),
           sum(c.yaw_sign[m] * rot[m].torque for m in range(4)))
    jw = (k.j[0] * w[0], k.j[1] * w[1], k.j[2] * w[2])
    gyro = _cross(w, jw)
    alpha = tuple((tau[i] - gyro[i]) / k.j[i] for i in range(3))
    # battery: electrical power -> terminal voltage, current, charge, RC branch
    power = (rot[0].power + rot[1].power + rot[2].power + rot[3].power) / c.efficiency + c.avionics
    v_oc = _open_circuit_v(c, charge)
    volt, current = _terminal(c, v_oc, v1, power)
    charge = charge + current * (h / 3600.0)
    v1 = c.r1 * current + (v1 - c.r1 * current) * decay_rc
    v1 = torch.minimum(v1.clamp_min(0.0), 0.5 * v_oc)
    # rigid body, semi-implicit Euler
    v = tuple(v[i] + accel[i] * h for i in range(3))
    p = tuple(p[i] + v[i] * h for i in range(3))
    w = tuple(w[i] + alpha[i] * h for i in range(3))
    dq = _quat_derivative(q, w)
    q = _normalised(tuple(q[i] + dq[i] * h for i in range(4)))
    return (p, v, q, w, speed, tuple(rm.induced for rm in rot), charge, v1, volt), thrust, throttle, current


def step(
    params: RealisticParams,
    state: RealisticState,
    command: Tensor,
    *,
    control_dt_s: float = 0.01,
    substeps: int = 4,
    integrator: str = "euler",
) -> RealisticState:
    """Advance every env by one control step under ``command`` [N, 4] (collective m/s^2, rates rad/s)."""
    if integrator != "euler":
        raise ValueError(f"the realistic model integrates with semi-implicit 'euler' only, not {integrator!r}")
    command = clip_command(params, command)
    history = torch.cat((command[:, None, :], state.command_history[:, :-1]), 1)
    index = delay_indices(params, control_dt_s=control_dt_s, substeps=substeps, history=history.shape[1])
    h = control_dt_s / substeps
    k, c = _consts(as_quad_params(params)), _real_consts(params)
    decay_motor = torch.exp(-h / params.motor_time_constant_s)
    decay_rc = torch.exp(-h / params.battery_rc_time_constant_s)
    x = (state.p_world_m.unbind(-1), state.v_world_mps.unbind(-1), state.q_world_from_body_xyzw.unbind(-1),
         state.omega_body_radps.unbind(-1), state.motor_speed_radps.unbind(-1), state.induced_velocity_mps.unbind(-1),
         state.battery_charge_used_ah, state.battery_rc_voltage_v, state.battery_voltage_v)
    thrust, throttle, current = state.motor_thrust_n.unbind(-1), state.motor_throttle.unbind(-1), state.battery_current_a
    for j in range(substeps):
        applied = torch.gather(history, 1, index[:, j, None, None].expand(-1, 1, 4))[:, 0].unbind(-1)
        x, thrust, throttle, current = _substep(k, c, x, applied, h, decay_motor, decay_rc)
    p, v, q, w, speed, vi, charge, v1, volt = x
    stack = functools.partial(torch.stack, dim=-1)
    return RealisticState(stack(p), stack(v), stack(q), stack(w), stack(thrust), history, stack(speed), stack(throttle),
                          stack(vi), charge, v1, volt, current)


def extend_state(quad: QuadState, params: RealisticParams) -> RealisticState:
    """A realistic state from a QuadState: rotors spinning at its motor thrusts in still air, the
    battery at its initial state of charge (RC branch relaxed), the throttle the thrust map gives."""
    c = _real_consts(params)
    thrust = quad.motor_thrust_n.clamp_min(0.0)
    speed = torch.sqrt(thrust / static_thrust_coef(params)[:, None])
    vi = torch.sqrt(thrust / (c.thrust_scale * 2 * c.rho_a)[:, None])
    zero = torch.zeros_like(params.mass_kg)
    rot = _rotors(c, speed, vi, zero, zero, zero, NEWTON_ITERATIONS)
    charge = (1 - params.battery_initial_soc) * params.battery_capacity_ah
    v1 = torch.zeros_like(charge)
    volt, current = _terminal(c, _open_circuit_v(c, charge), v1, rot.power.sum(-1) / c.efficiency + c.avionics)
    throttle = (speed / (c.kv * volt)[:, None]).clamp(0.0, 1.0)
    return RealisticState(*quad, speed, throttle, rot.induced, charge, v1, volt, current)


def telemetry(params: RealisticParams, state: RealisticState) -> dict[str, Tensor]:
    return {
        "position_m": state.p_world_m,
        "velocity_mps": state.v_world_mps,
        "orientation_xyzw": state.q_world_from_body_xyzw,
        "body_rates_radps": state.omega_body_radps,
        "motor_thrust_n": state.motor_thrust_n,
        "motor_throttle": state.motor_throttle,
        "battery_voltage_v": state.battery_voltage_v,
        "battery_current_a": state.battery_current_a,
    }


def as_quad_params(params: RealisticParams) -> QuadParams:
    """The rigid-body and controller part (QuadParams' fields), e.g. for planners of the nominal model;
    no translational-lift term (lift_coef_s2pm2 0): these rotors' BEM has its own."""
    return QuadParams(*params[: len(QuadParams._fields) - 1], lift_coef_s2pm2=torch.zeros_like(params.mass_kg))
