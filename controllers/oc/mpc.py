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

``controller.diagnostics`` (after each ``act``): ``solve_ms`` (wall), ``solve_cpu_ms`` (process CPU), ``iterations``
(rti: the SQP steps taken; nlp: the NLP solver's iterations), ``success``,
``fallback`` (a failed solve flew the previous plan's next input, or a hover command), and
``tracking_error_m`` (distance to the reference's position at the current time), each [N].
"""

from __future__ import annotations

import functools
import logging
import math
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import torch
from threadpoolctl import ThreadpoolController
from torch import Tensor

from controllers.base import ControllerInput
from controllers.oc.config import MPCCConfig, MPCConfig, _MPCBase
from controllers.oc.inplace import InPlace
from controllers.oc.model import (
    NU,
    NX,
    NX_MPC,
    CommandModel,
    command_model,
    reduce_state,
    reduced_model,
)
from controllers.oc.reference import Reference
from controllers.oc.rti import CondensedRTI, compiled, iterate, shift
from sim.drone import DroneSpec
from sim.errors import SolverFailedError
from sim.quadrotor import GRAVITY_MPS2, QuadState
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


@functools.cache
def _blas_controller() -> ThreadpoolController:
    return ThreadpoolController()


def _jit_dir(config: _MPCBase) -> Path | None:
    if not config.jit:
        return None
    return Path(config.jit_dir) if config.jit_dir else Path.home() / ".cache" / "racing" / "casadi"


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
        x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
        step_fn = ca.Function("delay_step", [x, u], [self.model.rk4(1)(x, u, control_dt_s)])
        self._predict_step = compiled(step_fn, _jit_dir(config))
        self._predict_maps: dict[tuple[int, int], InPlace] = {}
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
        # OpenBLAS's threads spin on the MPCs' small matrices: one thread is 10x faster on a busy machine
        with _blas_controller().limit(limits=1, user_api="blas"):
            return self._act(inputs)

    def _act(self, inputs: ControllerInput) -> Tensor:
        state = inputs.state
        n = state.p_world_m.shape[0]
        self._p_now_m = state.p_world_m.detach().to(torch.float64).cpu().numpy()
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
        """[N, 17] states when the command chosen now starts to act: the commands in flight (the delay
        line, ``state.command_history``, newest first) applied oldest first through the MPC's model
        (RK4 over each control period; one CasADi call per command in flight for all envs)."""
        x = torch.cat([t.detach().to(torch.float64).cpu() for t in state[:5]], -1).numpy()
        if self.delay_steps == 0:
            return x
        history = state.command_history.detach().to(torch.float64).cpu().numpy()
        n, steps = x.shape[0], min(self.delay_steps, history.shape[1])
        if (n, steps) not in self._predict_maps:
            # the whole delay line in one call: the step accumulated over the commands, for each env
            line = self._predict_step.mapaccum(steps)
            last = ca.Function("delay_line", [line.mx_in(0), line.mx_in(1)],
                               [line(line.mx_in(0), line.mx_in(1))[:, -1]])
            self._predict_maps[(n, steps)] = InPlace(last.map(n, "serial"))
        oldest_first = history[:, :steps][:, ::-1]  # [n, steps, 4]
        # in place (controllers.oc.inplace): the states [17, n] as [n, 17], the commands [4, n x steps]
        # (env-major blocks) as [n x steps, 4], the result [17, n] as [n, 17]
        (predicted,) = self._predict_maps[(n, steps)](x, oldest_first.reshape(n * steps, NU))
        return predicted.copy()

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
        if c.method == "rti":
            self._build_rti()
            return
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

    def _weights(self) -> tuple[np.ndarray, np.ndarray]:
        c: MPCConfig = self.config  # type: ignore[assignment]
        q = np.concatenate((np.full(3, c.q_position_per_m2), np.full(3, c.q_velocity_per_m2ps2), np.full(4, c.q_attitude),
                            np.full(3, c.q_rates_per_rad2ps2), np.zeros(self._nx - 13)))
        r = np.concatenate(([c.r_collective_per_m2ps4], np.full(3, c.r_rates_per_rad2ps2)))
        return q, r

    def _build_rti(self) -> None:
        c: MPCConfig = self.config  # type: ignore[assignment]
        full = c.model == "full"
        self._nx = 17 if full else 14
        f = self.model.rk4(c.rk4_steps_per_node) if full else reduced_model(self.drone).rk4(c.rk4_steps_per_node)
        x, u = ca.SX.sym("x", self._nx), ca.SX.sym("u", NU)
        node = ca.Function("tracking_node", [x, u], [f(x, u, c.node_dt_s)])
        self.rti = CondensedRTI(node, self._nx, NU, c.horizon_nodes, qp_solver=c.qp_solver, jit_dir=_jit_dir(c))
        q, r = self._weights()
        n = c.horizon_nodes
        scale = np.ones(n + 1)
        scale[-1] = c.terminal_scale
        self._q_nodes = q[None, :] * scale[:, None]  # [N+1, nx]
        self._state_hessian = 2 * self._q_nodes  # diagonal: each node's Hessian diagonal [N+1, nx]
        self._r = r
        self._input_hessian = np.diag(np.tile(2 * r, n))
        self._node_t = np.arange(n + 1) * c.node_dt_s
        self._shift_fraction = self.control_dt_s / c.node_dt_s

    def _solve_one(self, env: int, x0: np.ndarray, t_s: float, inputs: ControllerInput) -> tuple[np.ndarray, dict]:
        if self.config.method == "rti":
            return self._solve_rti(env, x0, t_s, inputs)
        return self._solve_nlp(env, x0, t_s, inputs)

    def _reference_window(self, x0: np.ndarray, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x0, the reference's states [N+1] and commands [N] over the horizon from ``t_s``, its position
        now: at ``t_s`` less the reference's lag, for the tracking error); one sample of the reference."""
        xr, ur = self.reference.sample(np.concatenate(([t_s - self.reference_lag_s], t_s + self._node_t)))
        p_ref_now, xr, ur = xr[0, 0:3], xr[1:], ur[1:]
        if self._nx == 14:  # the reduced model
            x0, xr = reduce_state(x0, self.model.mass_kg), reduce_state(xr, self.model.mass_kg)
        # quaternion signs: the reference's hemisphere follows the predicted state
        sign = np.where(np.sum(xr[:, 6:10] * x0[6:10], 1) < 0, -1.0, 1.0)
        xr[:, 6:10] *= sign[:, None]
        return x0, xr, ur[:-1], p_ref_now

    def _tracking_error(self, env: int, p_ref_now: np.ndarray) -> float:
        """Distance from the env's position now to the reference's position now."""
        return float(np.linalg.norm(self._p_now_m[env] - p_ref_now))

    def _solve_rti(self, env: int, x0: np.ndarray, t_s: float, inputs: ControllerInput) -> tuple[np.ndarray, dict]:
        c: MPCConfig = self.config  # type: ignore[assignment]
        x0, xr, ur, p_ref_now = self._reference_window(x0, t_s)
        warm = self._warm.get(env)
        if warm is None:
            u_bar, iterations = ur.copy(), c.first_sqp_iterations
        else:
            u_bar, iterations = shift(warm["u"], self._shift_fraction), c.sqp_iterations
        q_nodes, r, state_hessian, input_hessian = self._q_nodes, self._r, self._state_hessian, self._input_hessian

        def state_cost(x_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return state_hessian, 2 * q_nodes * (x_bar - xr)

        def input_cost(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return input_hessian, (2 * r * (u - ur)).ravel()

        started, cpu = time.perf_counter(), time.process_time()
        ok, u_bar, _, sqp_steps, status = iterate(self.rti, x0, u_bar, state_cost, input_cost, self.u_lo, self.u_hi,
                                                      iterations)
        solve_ms = (time.perf_counter() - started) * 1e3
        solve_cpu_ms = (time.process_time() - cpu) * 1e3
        info = {"solve_ms": solve_ms, "solve_cpu_ms": solve_cpu_ms, "iterations": sqp_steps, "success": ok,
                "fallback": not ok, "tracking_error_m": self._tracking_error(env, p_ref_now)}
        if ok:
            self._warm[env] = {"u": u_bar, "age": 0}
            return np.clip(u_bar[0], self.u_lo, self.u_hi), info
        log.warning("%s: QP failed for env %d (%s)", self.name, env, status)
        return self._failure(env, status or "qp failed", "tracking QP"), info

    def _solve_nlp(self, env: int, x0: np.ndarray, t_s: float, inputs: ControllerInput) -> tuple[np.ndarray, dict]:
        x0, xr, ur, p_ref_now = self._reference_window(x0, t_s)
        NX_MPC = self._nx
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
        info = {"solve_ms": solve_ms, "solve_cpu_ms": solve_cpu_ms, "iterations": int(stats.get("iter_count", -1)), "success": ok,
                "fallback": not ok, "tracking_error_m": self._tracking_error(env, p_ref_now)}
        if ok:
            xs, us = self._unpack(w)
            self._warm[env] = {"w": w, "u": us, "age": 0}
            return np.clip(us[0], self.u_lo, self.u_hi), info
        log.warning("%s: solve failed for env %d (%s)", self.name, env, stats.get("return_status"))
        return self._failure(env, str(stats.get("return_status")), "tracking solve"), info


def _arc_length_times(reference: Reference, laps: int, grid_m: np.ndarray) -> np.ndarray:
    """The reference's time at each arc length of ``grid_m`` along its ``laps``-lap path."""
    end = reference.first_lap_time_s + (laps - 1) * reference.lap_time_s if reference.periodic else reference.duration_s
    dense_t = np.linspace(0.0, end, max(int(end / 0.002), 10))
    xs, _ = reference.sample(dense_t)
    s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(xs[:, 0:3], axis=0), axis=1))))
    return np.interp(grid_m, s, dense_t)


def _gate_arc_lengths(reference: Reference, grid_m: np.ndarray, grid_t_s: np.ndarray) -> np.ndarray:
    """Arc lengths along the path (``grid_m`` with its times ``grid_t_s``) of every gate passage."""
    times = list(reference.t_s[reference.gate_node])
    if reference.periodic:
        num_gates = int(reference.meta.get("num_gates", len(reference.gate_node)))
        lap_gates = times[num_gates:]
        k = 1
        while lap_gates and lap_gates[0] + k * reference.lap_time_s <= grid_t_s[-1]:
            times += [t + k * reference.lap_time_s for t in lap_gates]
            k += 1
    times = np.asarray([t for t in times if t <= grid_t_s[-1]])
    return np.interp(times, grid_t_s, grid_m)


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
        self.path_time_s = _arc_length_times(reference, config.laps, self.path_s)
        self.gate_s = _gate_arc_lengths(reference, self.path_s, self.path_time_s)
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
        if c.method == "rti":
            self._build_rti()
            return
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

    # -- real-time iteration (the default) ----------------------------------------------------------

    def _build_rti(self) -> None:
        """The full 17-state model plus progress theta (state 17) and its speed v_theta (input 4)."""
        c: MPCCConfig = self.config  # type: ignore[assignment]
        n, dt = c.horizon_nodes, c.node_dt_s
        f = self.model.rk4(c.rk4_steps_per_node)
        x, u = ca.SX.sym("x", NX + 1), ca.SX.sym("u", NU + 1)
        node = ca.Function("contouring_node", [x, u], [ca.vertcat(f(x[:NX], u[:NU], dt), x[NX] + dt * u[NU])])
        self._nx, self._nu = NX + 1, NU + 1
        self.rti = CondensedRTI(node, NX + 1, NU + 1, n, qp_solver=c.qp_solver, jit_dir=_jit_dir(c))
        self.v_lo = np.concatenate((self.u_lo, [0.0]))
        self.v_hi = np.concatenate((self.u_hi, [c.max_progress_speed_mps]))
        # input cost, constant but for the first node's change from the input flown before:
        # sum_k dt [r_rates |w_cmd|^2 + r_coll (c - g)^2 - rho v_theta]
        #     + sum_k dt [r_prog (dv_theta / dt)^2 + r_du |du_cmd|^2]      (du_k = u_k - u_{k-1})
        nu = NU + 1
        diag = np.concatenate(([c.r_collective_per_m2ps4], np.full(3, c.r_rates_per_rad2ps2), [0.0])) * dt
        change = np.concatenate((np.full(4, 1e-3), [c.r_progress_accel_per_m2ps4 / dt**2])) * dt
        diff = np.eye(n * nu) - np.eye(n * nu, k=-nu)  # (D U)_k = u_k - u_{k-1}, u_{-1} from outside
        self._diag_u, self._change_u, self._diff = np.tile(diag, n), np.tile(change, n), diff
        self._input_hessian = 2 * (np.diag(self._diag_u) + diff.T @ (self._change_u[:, None] * diff))
        self._u_target = np.tile(np.concatenate(([GRAVITY_MPS2], np.zeros(3), [0.0])), n)
        self._progress_gain = np.tile(np.concatenate((np.zeros(4), [c.rho_progress_per_mps * dt])), n)
        self._node_weight = np.full(n + 1, dt)
        self._node_weight[-1] = 1.0  # terminal node, as in the nlp formulation
        self._shift_fraction = self.control_dt_s / dt

    def contouring_weight(self, theta_m: np.ndarray) -> np.ndarray:
        """q_contour at path progress ``theta_m``, raised near every gate passage."""
        c: MPCCConfig = self.config  # type: ignore[assignment]
        d = np.asarray(theta_m)[:, None] - self.gate_s[None, :]
        bump = np.exp(-0.5 * (d / c.gate_sigma_m) ** 2).sum(1)
        return c.q_contour_per_m2 * (1.0 + c.q_contour_gate_gain * bump)

    def _reference_commands(self, thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The planner's commands and speeds at the path progress ``thetas`` (initial guesses)."""
        t = np.interp(np.clip(thetas, self.path_s[0], self.path_s[-1]), self.path_s, self.path_time_s)
        xs, us = self.reference.sample(t)
        return us, np.linalg.norm(xs[:, 3:6], axis=1)

    def _cold_inputs(self, x0: np.ndarray, theta0: float) -> np.ndarray:
        """Initial inputs [N, 5]: the planner's commands along the path ahead, at its speeds."""
        c: MPCCConfig = self.config  # type: ignore[assignment]
        speed = max(float(np.linalg.norm(x0[3:6])), 1.0)
        thetas = theta0 + np.arange(c.horizon_nodes) * c.node_dt_s * speed
        commands, speeds = self._reference_commands(thetas)
        return np.column_stack((commands, np.maximum(speeds, speed)))

    def _costs(self, u_prev: np.ndarray):  # noqa: ANN202 - the (state_cost, input_cost) pair of rti.solve
        c: MPCCConfig = self.config  # type: ignore[assignment]
        n, nu, nx = c.horizon_nodes, self._nu, self._nx
        q_l, q_w, weight = c.q_lag_per_m2, c.q_omega_per_rad2ps2, self._node_weight

        def state_cost(x_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            # the path linearised at each node's progress: p_d(theta) ~ p_k + t_k (theta - theta_k)
            p_k, t_k = self._path_at(x_bar[:, NX])
            select = np.zeros((n + 1, 3, nx))
            select[:, :, 0:3] = np.eye(3)
            select[:, :, NX] = -t_k
            e = x_bar[:, 0:3] - p_k  # error at the linearisation point (theta_k on the path point p_k)
            tt = t_k[:, :, None] * t_k[:, None, :]
            q_c = self.contouring_weight(x_bar[:, NX])[:, None, None]
            m = weight[:, None, None] * (q_c * (np.eye(3) - tt) + q_l * tt)
            hess = 2 * np.einsum("kai,kab,kbj->kij", select, m, select)
            grad = 2 * np.einsum("kai,kab,kb->ki", select, m, e)
            hess[:, 10:13, 10:13] += 2 * q_w * weight[:, None, None] * np.eye(3)
            grad[:, 10:13] += 2 * q_w * weight[:, None] * x_bar[:, 10:13]
            return hess, grad

        def input_cost(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            flat = u.ravel()
            change = self._diff @ flat
            change[:nu] -= u_prev
            grad = (2 * self._diag_u * (flat - self._u_target) + 2 * self._diff.T @ (self._change_u * change)
                    - self._progress_gain)
            return self._input_hessian, grad

        return state_cost, input_cost

    def _iterate(self, xa: np.ndarray, u_bar: np.ndarray, u_prev: np.ndarray, iterations: int):  # noqa: ANN202
        """SQP steps from the augmented state ``xa`` [18]: (ok, u_bar, x_bar, SQP steps, status)."""
        state_cost, input_cost = self._costs(u_prev)
        return iterate(self.rti, xa, u_bar, state_cost, input_cost, self.v_lo, self.v_hi, iterations)

    def horizon_cost(self, x0: np.ndarray, theta_hint_m: float | None = None, max_iterations: int = 60) -> float:
        """The optimised horizon's cost from the state ``x0`` [17] (cold start, no delay): contouring, lag,
        body rates, inputs minus rho x progress, evaluated on the nonlinear rollout. Its negative is the
        MPCC's counterpart of a critic's value. NaN when the first QP fails.

        Solved offline (the report's figure), not in real time: Gauss-Newton SQP steps with a
        backtracking line search on this cost until it stops decreasing. Full steps from a cold start
        (the real-time scheme, which a warm start keeps near the solution) overshoot, and the cost
        they leave after a fixed number of steps varies by orders of magnitude between neighbouring
        states."""
        theta0 = self._project(x0[0:3], theta_hint_m)
        xa = np.concatenate((x0, [theta0]))
        u_bar = np.clip(self._cold_inputs(x0, theta0), self.v_lo, self.v_hi)
        u_prev = u_bar[0].copy()
        state_cost, input_cost = self._costs(u_prev)
        best = self._rollout_cost(xa, u_bar, u_prev)
        for k in range(max_iterations):
            result = self.rti.solve(xa, u_bar, state_cost, input_cost, self.v_lo, self.v_hi)
            if not result.ok:
                return float("nan") if k == 0 else best
            step = 1.0
            while step >= 1 / 64:
                trial = np.clip(u_bar + step * result.du, self.v_lo, self.v_hi)
                cost = self._rollout_cost(xa, trial, u_prev)
                if np.isfinite(cost) and cost < best:
                    break
                step /= 2
            else:
                break  # no descent along the QP's step: a (local) minimum
            decrease, u_bar, best = best - cost, trial, cost
            if decrease <= 1e-6 * max(1.0, abs(best)):
                break
        return best

    def _rollout_cost(self, xa: np.ndarray, u_bar: np.ndarray, u_prev: np.ndarray) -> float:
        """The horizon's cost of the inputs ``u_bar`` on the nonlinear rollout from ``xa``."""
        c: MPCCConfig = self.config  # type: ignore[assignment]
        x_bar, _, _ = self.rti.linearised(xa, u_bar)
        p_k, t_k = self._path_at(x_bar[:, NX])
        e = x_bar[:, 0:3] - p_k
        lag = np.einsum("ki,ki->k", e, t_k)
        contour = e - lag[:, None] * t_k
        w = self._node_weight
        states = np.sum(w * (self.contouring_weight(x_bar[:, NX]) * np.sum(contour**2, 1) + c.q_lag_per_m2 * lag**2
                             + c.q_omega_per_rad2ps2 * np.sum(x_bar[:, 10:13] ** 2, 1)))
        flat = u_bar.ravel()
        change = self._diff @ flat
        change[: self._nu] -= u_prev
        inputs = np.sum(self._diag_u * (flat - self._u_target) ** 2) + np.sum(self._change_u * change**2)
        return float(states + inputs - self._progress_gain @ flat)

    def _solve_rti(self, env: int, x0: np.ndarray, t_s: float, inputs: ControllerInput) -> tuple[np.ndarray, dict]:
        c: MPCCConfig = self.config  # type: ignore[assignment]
        theta0 = self._project(x0[0:3], self._theta.get(env))
        xa = np.concatenate((x0, [theta0]))
        warm = self._warm.get(env)
        if warm is None:
            u_bar = self._cold_inputs(x0, theta0)
            u_prev, iterations = u_bar[0].copy(), c.first_sqp_iterations
        else:
            u_bar, u_prev, iterations = shift(warm["u"], self._shift_fraction), warm["u_flown"], c.sqp_iterations
        started, cpu = time.perf_counter(), time.process_time()
        ok, u_bar, x_bar, sqp_steps, status = self._iterate(xa, u_bar, u_prev, iterations)
        solve_ms = (time.perf_counter() - started) * 1e3
        solve_cpu_ms = (time.process_time() - cpu) * 1e3
        info = {"solve_ms": solve_ms, "solve_cpu_ms": solve_cpu_ms, "iterations": sqp_steps, "success": ok,
                "fallback": not ok, **self._errors_now(env, inputs)}
        if ok:
            u_flown = np.clip(u_bar[0], self.v_lo, self.v_hi)
            self._warm[env] = {"u": u_bar, "u_flown": u_flown, "age": 0, "x": x_bar}
            info["progress_speed_mps"] = float(u_flown[NU])
            return u_flown[:NU], info
        info["progress_speed_mps"] = float("nan")
        log.warning("%s: QP failed for env %d (%s)", self.name, env, status)
        warm = self._warm.get(env)
        if warm is not None and c.on_failure == "fallback":
            self._warm[env] = {**warm, "u": warm["u"][:, :NU]}
        return self._failure(env, status or "qp failed", "contouring QP"), info

    def _errors_now(self, env: int, inputs: ControllerInput) -> dict[str, float]:
        """Contouring and lag errors of the current position, progress along the path (diagnostics)."""
        p_now = inputs.state.p_world_m[env].detach().double().cpu().numpy()
        theta_now = self._project(p_now, self._theta.get(env))
        pd, td = self._path_at(np.array([theta_now]))
        e = p_now - pd[0]
        lag = float(e @ td[0])
        self._theta[env] = theta_now
        return {"contouring_error_m": float(np.linalg.norm(e - lag * td[0])), "lag_error_m": abs(lag),
                "progress_m": theta_now}

    def _solve_one(self, env: int, x0: np.ndarray, t_s: float, inputs: ControllerInput) -> tuple[np.ndarray, dict]:
        if self.config.method == "rti":
            return self._solve_rti(env, x0, t_s, inputs)
        return self._solve_nlp(env, x0, t_s, inputs)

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

    def _solve_nlp(self, env: int, x0: np.ndarray, t_s: float, inputs: ControllerInput) -> tuple[np.ndarray, dict]:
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
