"""Trajectory-tracking MPC on the simulator's nominal model (CasADi; fatrop by default).

Every ``act`` does, for each of the N envs in turn:

1. predict the state through the commands already in flight (the actuation delay): the sim's own
   nominal step, without delay, under the delay line's commands (``state.command_history``), so
   the command chosen now is the one that acts when it arrives;
2. solve a multiple-shooting OCP over ``horizon_nodes`` x ``node_dt_s`` from that state
   (warm-started from the env's previous solution), tracking the reference sampled at the
   predicted time plus the node times;
3. return the first input as an action in [-1, 1]^4 (collective thrust, body rates; the RL
   interface, flown through the same delay and low-level controller).

``controller.diagnostics`` (after each ``act``): ``solve_ms`` (wall), ``solve_cpu_ms`` (process CPU), ``iterations``, ``success``,
``fallback`` (a failed solve flew the previous plan's next input, or a hover command), and
``tracking_error_m`` (distance to the reference's position at the current time), each [N].
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import casadi as ca
import numpy as np
import torch
from torch import Tensor

from controllers.base import ControllerInput
from controllers.oc.config import MPCCConfig, MPCConfig, _MPCBase
from controllers.oc.model import (
    NU,
    NX_MPC,
    CommandModel,
    command_model,
    nominal_params,
    reduce_state,
    reduced_model,
)
from controllers.oc.reference import Reference
from sim.drone import DroneSpec
from sim.errors import SolverFailedError
from sim.quadrotor import GRAVITY_MPS2, QuadState, step
from sim.track import TrackGeometry

log = logging.getLogger(__name__)


def _solver_options(config: _MPCBase) -> tuple[str, dict[str, Any]]:
    jit = {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O1"], "verbose": False}} if config.jit else {}
    if config.solver == "fatrop":
        return "fatrop", {**jit, "structure_detection": "auto", "expand": True, "print_time": False, "debug": False,
                          "fatrop": {"print_level": 0, "max_iter": config.max_iter, "tol": config.tol}}
    return "ipopt", {**jit, "expand": True, "print_time": False,
                     "ipopt": {"print_level": 0, "sb": "yes", "max_iter": config.max_iter, "tol": config.tol,
                               "warm_start_init_point": "yes"}}


class _OCPController:
    """Shared machinery of the MPCs: delay prediction, the per-env solve loop, fallbacks, diagnostics."""

    name = "oc"

    def __init__(self, track: TrackGeometry, drone: DroneSpec, reference: Reference, config: _MPCBase, *,
                 control_dt_s: float = 0.01, delay_s: float = 0.04, substeps: int = 4) -> None:
        self.track = track
        self.drone = drone
        self.reference = reference
        self.config = config
        self.control_dt_s = control_dt_s
        self.delay_s = delay_s
        self.substeps = substeps
        self.delay_steps = int(round(delay_s / control_dt_s)) if config.compensate_delay else 0
        self.reference_lag_s = self.delay_steps * control_dt_s
        self.model: CommandModel = command_model(drone)
        self._params1 = nominal_params(drone)
        self.u_lo = np.concatenate(([0.0], -config.rate_fraction * self.model.rate_limit_radps))
        self.u_hi = np.concatenate(([config.thrust_fraction * self.model.collective_max_mps2],
                                    config.rate_fraction * self.model.rate_limit_radps))
        self.hover_command = np.array([GRAVITY_MPS2, 0.0, 0.0, 0.0])
        self._warm: dict[int, dict[str, np.ndarray]] = {}
        self.diagnostics: dict[str, np.ndarray] = {}
        self._build()

    # -- subclass hooks ----------------------------------------------------------------------------

    def _build(self) -> None:
        raise NotImplementedError

    def _solve_one(self, env: int, x0: np.ndarray, t_s: float, inputs: ControllerInput) -> tuple[np.ndarray, dict]:
        raise NotImplementedError

    # -- protocol ----------------------------------------------------------------------------------

    def reset(self, mask: Tensor | None = None) -> None:
        if mask is None:
            self._warm.clear()
            return
        for i in torch.nonzero(mask).flatten().tolist():
            self._warm.pop(i, None)

    def act(self, inputs: ControllerInput) -> Tensor:
        state = inputs.state
        n = state.p_world_m.shape[0]
        predicted = self.predict(state)
        # the reference starts when the first command can act (after the delay): its clock runs
        # ``delay`` behind the race's, so the predicted state x(t + delay) meets the reference at t
        t_pred = inputs.t_s.detach().double().cpu().numpy() + self.delay_steps * self.control_dt_s - self.reference_lag_s
        commands = np.zeros((n, NU))
        diag: dict[str, list] = {}
        for i in range(n):
            u, info = self._solve_one(i, predicted[i], float(t_pred[i]), inputs)
            commands[i] = u
            for key, value in info.items():
                diag.setdefault(key, []).append(value)
        self.diagnostics = {key: np.asarray(values) for key, values in diag.items()}
        self._after_act(inputs)
        return self.to_action(commands, dtype=state.p_world_m.dtype)

    def _after_act(self, inputs: ControllerInput) -> None:
        pass

    # -- pieces ------------------------------------------------------------------------------------

    def predict(self, state: QuadState) -> np.ndarray:
        """[N, 17] states when the command chosen now starts to act (after the commands in flight)."""
        s = QuadState(*(t.detach().to(torch.float64).cpu() for t in state))
        n = s.p_world_m.shape[0]
        if self.delay_steps > 0:
            params = type(self._params1)(*(t.expand(n, *t.shape[1:]) for t in self._params1))
            history = s.command_history
            steps = min(self.delay_steps, history.shape[1])
            for k in range(steps - 1, -1, -1):  # oldest first
                s = step(params, s, history[:, k], control_dt_s=self.control_dt_s, substeps=self.substeps)
            s = s._replace(command_history=history)
        return torch.cat(s[:5], -1).numpy()

    def to_action(self, commands: np.ndarray, *, dtype: torch.dtype = torch.float32) -> Tensor:
        collective = commands[:, :1] / self.model.collective_max_mps2 * 2 - 1
        rates = commands[:, 1:] / self.model.rate_limit_radps
        return torch.as_tensor(np.clip(np.concatenate((collective, rates), 1), -1.0, 1.0), dtype=dtype)

    def _failure(self, env: int, status: str, what: str) -> np.ndarray:
        """The fallback command after a failed solve (or raise, per ``on_failure``)."""
        if self.config.on_failure == "raise":
            raise SolverFailedError(f"{self.name}: {what} failed for env {env}", status=status)
        warm = self._warm.get(env)
        if warm is not None and warm.get("age", 0) < warm["u"].shape[0] - 1 and np.isfinite(warm["u"]).all():
            # the previous plan's input at the next node
            age = warm["age"] + 1
            warm["age"] = age
            return np.clip(warm["u"][min(age, warm["u"].shape[0] - 1)], self.u_lo, self.u_hi)
        return self.hover_command.copy()


class TrackingMPC(_OCPController):
    """Quadratic tracking of a time-indexed reference (the planner's time-optimal trajectory)."""

    name = "mpc"

    def __init__(self, track: TrackGeometry, drone: DroneSpec, reference: Reference, config: MPCConfig | None = None,
                 *, control_dt_s: float = 0.01, delay_s: float = 0.04, substeps: int = 4) -> None:
        super().__init__(track, drone, reference, config or MPCConfig(), control_dt_s=control_dt_s, delay_s=delay_s,
                         substeps=substeps)

    def _build(self) -> None:
        c: MPCConfig = self.config  # type: ignore[assignment]
        n = c.horizon_nodes
        full = c.model == "full"
        NX_MPC = 17 if full else 14
        self._nx = NX_MPC
        f = self.model.rk4(c.rk4_steps_per_node) if full else reduced_model(self.drone).rk4(c.rk4_steps_per_node)
        q = np.concatenate((np.full(3, c.q_position_per_m2), np.full(3, c.q_velocity_per_m2ps2), np.full(4, c.q_attitude),
                            np.full(3, c.q_rates_per_rad2ps2), np.zeros(NX_MPC - 13)))
        r = np.concatenate(([c.r_collective_per_m2ps4], np.full(3, c.r_rates_per_rad2ps2)))
        x0 = ca.SX.sym("x0", NX_MPC)
        xr = ca.SX.sym("x_ref", NX_MPC, n + 1)
        ur = ca.SX.sym("u_ref", NU, n)
        w, lbw, ubw, g, lbg, ubg = [], [], [], [], [], []
        cost = 0
        xs = [ca.SX.sym("x_0", NX_MPC)]
        w.append(xs[0]), lbw.append(np.full(NX_MPC, -np.inf)), ubw.append(np.full(NX_MPC, np.inf))
        g.append(xs[0] - x0), lbg.append(np.zeros(NX_MPC)), ubg.append(np.zeros(NX_MPC))
        for k in range(n):
            u = ca.SX.sym(f"u_{k}", NU)
            w.append(u), lbw.append(self.u_lo), ubw.append(self.u_hi)
            dx, du = xs[k] - xr[:, k], u - ur[:, k]
            cost += ca.dot(ca.DM(q) * dx, dx) + ca.dot(ca.DM(r) * du, du)
            x_next = ca.SX.sym(f"x_{k + 1}", NX_MPC)
            g.append(x_next - f(xs[k], u, c.node_dt_s)), lbg.append(np.zeros(NX_MPC)), ubg.append(np.zeros(NX_MPC))
            w.append(x_next), lbw.append(np.full(NX_MPC, -np.inf)), ubw.append(np.full(NX_MPC, np.inf))
            xs.append(x_next)
        dx = xs[n] - xr[:, n]
        cost += c.terminal_scale * ca.dot(ca.DM(q) * dx, dx)
        p = ca.vertcat(x0, ca.vec(xr), ca.vec(ur))
        solver_name, options = _solver_options(c)
        if solver_name == "fatrop":
            options["equality"] = [True] * sum(v.numel() for v in g)  # x_0 = x0 and the dynamics
        self._nlp_size = (sum(v.numel() for v in w), sum(v.numel() for v in g))
        self.solver = ca.nlpsol("tracking_mpc", solver_name, {"x": ca.vertcat(*w), "p": p, "f": cost, "g": ca.vertcat(*g)},
                                options)
        self._lbw, self._ubw = np.concatenate(lbw), np.concatenate(ubw)
        self._lbg, self._ubg = np.concatenate(lbg), np.concatenate(ubg)
        self._node_t = np.arange(n + 1) * c.node_dt_s

    def _pack(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        n = us.shape[0]
        parts = [xs[0]]
        for k in range(n):
            parts += [us[k], xs[k + 1]]
        return np.concatenate(parts)

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.config.horizon_nodes
        NX_MPC = self._nx
        stride = NX_MPC + NU
        xs = np.stack([w[k * stride : k * stride + NX_MPC] for k in range(n + 1)])
        us = np.stack([w[k * stride + NX_MPC : k * stride + NX_MPC + NU] for k in range(n)])
        return xs, us

    def _solve_one(self, env: int, x0: np.ndarray, t_s: float, inputs: ControllerInput) -> tuple[np.ndarray, dict]:
        xr, ur = self.reference.sample(t_s + self._node_t)
        if self._nx == 14:  # the reduced model
            x0, xr = reduce_state(x0, self.model.mass_kg), reduce_state(xr, self.model.mass_kg)
        NX_MPC = self._nx
        ur = ur[:-1]
        # quaternion signs: the reference's hemisphere follows the predicted state
        sign = np.where(np.sum(xr[:, 6:10] * x0[6:10], 1) < 0, -1.0, 1.0)
        xr[:, 6:10] *= sign[:, None]
        warm = self._warm.get(env)
        guess = warm["w"] if warm is not None else self._pack(xr, ur)
        guess = guess.copy()
        guess[:NX_MPC] = x0
        p = np.concatenate((x0, xr.T.ravel(order="F"), ur.T.ravel(order="F")))
        self._last_ref = xr
        started, cpu = time.perf_counter(), time.process_time()
        sol = self.solver(x0=guess, p=p, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg)
        solve_ms = (time.perf_counter() - started) * 1e3
        solve_cpu_ms = (time.process_time() - cpu) * 1e3
        stats = self.solver.stats()
        w = np.asarray(sol["x"]).ravel()
        ok = bool(stats.get("success", False)) and np.isfinite(w).all()
        p_now = inputs.state.p_world_m[env].detach().double().cpu().numpy()
        x_now, _ = self.reference.sample(float(inputs.t_s[env]) - self.reference_lag_s)
        info = {"solve_ms": solve_ms, "solve_cpu_ms": solve_cpu_ms, "iterations": int(stats.get("iter_count", -1)), "success": ok,
                "fallback": not ok, "tracking_error_m": float(np.linalg.norm(p_now - x_now[0:3]))}
        if ok:
            xs, us = self._unpack(w)
            self._warm[env] = {"w": w, "u": us, "age": 0}
            return np.clip(us[0], self.u_lo, self.u_hi), info
        log.warning("%s: solve failed for env %d (%s)", self.name, env, stats.get("return_status"))
        return self._failure(env, str(stats.get("return_status")), "tracking solve"), info


def hover_guess(model: CommandModel) -> float:
    return model.mass_kg * GRAVITY_MPS2 / 4


def nodes_for(horizon_s: float, node_dt_s: float) -> int:
    return max(2, int(math.ceil(horizon_s / node_dt_s)))


class ContouringMPC(_OCPController):
    """MPCC: the state gains the path progress theta (arc length along the planned path), an input
    its speed v_theta; the cost trades contouring and lag errors, body rates and input changes
    against progress (``- rho v_theta``). The path p_d(theta) is the planner's path over
    ``config.laps`` laps, resampled uniformly in arc length; in the OCP it is linearised around the
    previous solution's progress at every node (position and unit tangent as parameters), which
    keeps every node's problem small and the OCP stage-structured for fatrop.

    Extra diagnostics: ``contouring_error_m``, ``lag_error_m``, ``progress_m``, ``progress_speed_mps``.
    """

    name = "mpcc"

    def __init__(self, track: TrackGeometry, drone: DroneSpec, reference: Reference, config: MPCCConfig | None = None,
                 *, control_dt_s: float = 0.01, delay_s: float = 0.04, substeps: int = 4) -> None:
        config = config or MPCCConfig()
        self.path_s, self.path_p = reference.laps_path(config.laps)
        tangent = np.gradient(self.path_p, self.path_s, axis=0)
        self.path_t = tangent / np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        # reference speed along the path, for initial guesses of the progress speed
        dense_t = np.linspace(0.0, reference.duration_s, 2000)
        xs, _ = reference.sample(dense_t)
        self._speed_guess = float(np.median(np.linalg.norm(xs[:, 3:6], axis=1)))
        self._theta: dict[int, float] = {}
        super().__init__(track, drone, reference, config, control_dt_s=control_dt_s, delay_s=delay_s, substeps=substeps)

    def reset(self, mask: Tensor | None = None) -> None:
        super().reset(mask)
        if mask is None:
            self._theta.clear()
        else:
            for i in torch.nonzero(mask).flatten().tolist():
                self._theta.pop(i, None)

    def _build(self) -> None:
        c: MPCCConfig = self.config  # type: ignore[assignment]
        n = c.horizon_nodes
        f = reduced_model(self.drone).rk4(c.rk4_steps_per_node)
        nx, nu = NX_MPC + 1, NU + 1  # + theta; + v_theta
        x0 = ca.SX.sym("x0", nx)
        pref = ca.SX.sym("p_ref", 3, n + 1)
        tref = ca.SX.sym("t_ref", 3, n + 1)
        sref = ca.SX.sym("theta_ref", n + 1)
        u_prev = ca.SX.sym("u_prev", nu)
        self.v_lo = np.concatenate((self.u_lo, [0.0]))
        self.v_hi = np.concatenate((self.u_hi, [c.max_progress_speed_mps]))
        w, lbw, ubw, g, lbg, ubg, eq = [], [], [], [], [], [], []
        cost = 0
        xs = [ca.SX.sym("x_0", nx)]
        w.append(xs[0]), lbw.append(np.full(nx, -np.inf)), ubw.append(np.full(nx, np.inf))
        g.append(xs[0] - x0), lbg.append(np.zeros(nx)), ubg.append(np.zeros(nx)), eq.append(nx)

        def errors(x: ca.SX, k: int) -> tuple[ca.SX, ca.SX]:
            tk = tref[:, k]
            pd = pref[:, k] + tk * (x[NX_MPC] - sref[k])
            e = x[0:3] - pd
            lag = ca.dot(tk, e)
            return e - lag * tk, lag

        last = u_prev
        for k in range(n):
            u = ca.SX.sym(f"u_{k}", nu)
            w.append(u), lbw.append(self.v_lo), ubw.append(self.v_hi)
            ec, el = errors(xs[k], k)
            du = u - last
            cost += (c.q_contour_per_m2 * ca.sumsqr(ec) + c.q_lag_per_m2 * el**2
                     + c.r_rates_per_rad2ps2 * ca.sumsqr(u[1:4]) + c.q_omega_per_rad2ps2 * ca.sumsqr(xs[k][10:13])
                     + c.r_collective_per_m2ps4 * (u[0] - GRAVITY_MPS2) ** 2
                     + c.r_progress_accel_per_m2ps4 * (du[4] / c.node_dt_s) ** 2
                     + 1e-3 * ca.sumsqr(du[0:4]) - c.rho_progress_per_mps * u[4]) * c.node_dt_s
            last = u
            x_next = ca.SX.sym(f"x_{k + 1}", nx)
            step_x = ca.vertcat(f(xs[k][0:NX_MPC], u[0:4], c.node_dt_s), xs[k][NX_MPC] + c.node_dt_s * u[4])
            g.append(x_next - step_x), lbg.append(np.zeros(nx)), ubg.append(np.zeros(nx)), eq.append(nx)
            w.append(x_next), lbw.append(np.full(nx, -np.inf)), ubw.append(np.full(nx, np.inf))
            xs.append(x_next)
        ec, el = errors(xs[n], n)
        cost += c.q_contour_per_m2 * ca.sumsqr(ec) + c.q_lag_per_m2 * el**2
        p = ca.vertcat(x0, ca.vec(pref), ca.vec(tref), sref, u_prev)
        solver_name, options = _solver_options(c)
        if solver_name == "fatrop":
            options["equality"] = [True] * sum(eq)
        self._nx, self._nu = nx, nu
        self.solver = ca.nlpsol("contouring_mpc", solver_name,
                                {"x": ca.vertcat(*w), "p": p, "f": cost, "g": ca.vertcat(*g)}, options)
        self._lbw, self._ubw = np.concatenate(lbw), np.concatenate(ubw)
        self._lbg, self._ubg = np.concatenate(lbg), np.concatenate(ubg)

    def _project(self, p: np.ndarray, theta_prev: float | None) -> float:
        if theta_prev is None:  # the first lap's first part: nearest point among the first 30 m
            window = self.path_s <= 30.0
        else:
            window = (self.path_s >= theta_prev - 2.0) & (self.path_s <= theta_prev + 8.0)
        idx = np.flatnonzero(window)
        best = idx[np.argmin(np.linalg.norm(self.path_p[idx] - p, axis=1))]
        return float(self.path_s[best])

    def _path_at(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        theta = np.clip(theta, self.path_s[0], self.path_s[-1])
        p = np.column_stack([np.interp(theta, self.path_s, self.path_p[:, i]) for i in range(3)])
        t = np.column_stack([np.interp(theta, self.path_s, self.path_t[:, i]) for i in range(3)])
        return p, t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)

    def _solve_one(self, env: int, x0: np.ndarray, t_s: float, inputs: ControllerInput) -> tuple[np.ndarray, dict]:
        c: MPCCConfig = self.config  # type: ignore[assignment]
        n, nx, nu = c.horizon_nodes, self._nx, self._nu
        theta0 = self._project(x0[0:3], self._theta.get(env))
        xr = np.concatenate((reduce_state(x0, self.model.mass_kg), [theta0]))
        warm = self._warm.get(env)
        if warm is not None:
            guess = warm["w"].copy()
            thetas = np.array([guess[k * (nx + nu) + nx - 1] for k in range(n + 1)])
            thetas = thetas - thetas[0] + theta0
            u_prev = warm["u"][0]
        else:
            v0 = max(float(np.linalg.norm(x0[3:6])), 1.0)
            thetas = theta0 + np.arange(n + 1) * c.node_dt_s * np.linspace(v0, self._speed_guess, n + 1)
            guess_u = np.array([GRAVITY_MPS2, 0.0, 0.0, 0.0, v0])
            parts = [xr]
            for k in range(n):
                xk = xr.copy()
                xk[NX_MPC] = thetas[k + 1]
                parts += [guess_u, xk]
            guess = np.concatenate(parts)
            u_prev = guess_u
        for k in range(n + 1):
            guess[k * (nx + nu) + nx - 1] = thetas[k]
        guess[:nx] = xr
        pref, tref = self._path_at(thetas)
        p = np.concatenate((xr, pref.T.ravel(order="F"), tref.T.ravel(order="F"), thetas, u_prev))
        started, cpu = time.perf_counter(), time.process_time()
        sol = self.solver(x0=guess, p=p, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg)
        solve_ms = (time.perf_counter() - started) * 1e3
        solve_cpu_ms = (time.process_time() - cpu) * 1e3
        stats = self.solver.stats()
        wsol = np.asarray(sol["x"]).ravel()
        ok = bool(stats.get("success", False)) and np.isfinite(wsol).all()
        p_now = inputs.state.p_world_m[env].detach().double().cpu().numpy()
        theta_now = self._project(p_now, self._theta.get(env))
        pd, td = self._path_at(np.array([theta_now]))
        e = p_now - pd[0]
        lag = float(e @ td[0])
        info = {"solve_ms": solve_ms, "solve_cpu_ms": solve_cpu_ms, "iterations": int(stats.get("iter_count", -1)), "success": ok, "fallback": not ok,
                "contouring_error_m": float(np.linalg.norm(e - lag * td[0])), "lag_error_m": abs(lag),
                "progress_m": theta_now}
        self._theta[env] = theta_now
        if ok:
            us = np.stack([wsol[k * (nx + nu) + nx : k * (nx + nu) + nx + nu] for k in range(n)])
            self._warm[env] = {"w": wsol, "u": us, "age": 0}
            info["progress_speed_mps"] = float(us[0, 4])
            return np.clip(us[0, :4], self.u_lo, self.u_hi), info
        info["progress_speed_mps"] = float("nan")
        log.warning("%s: solve failed for env %d (%s)", self.name, env, stats.get("return_status"))
        warm = self._warm.get(env)
        if warm is not None and self.config.on_failure == "fallback":
            warm = {**warm, "u": warm["u"][:, :4]}
            self._warm[env] = warm
        return self._failure(env, str(stats.get("return_status")), "contouring solve"), info
