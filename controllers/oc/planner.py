"""Time-optimal planner through the gates, on the simulator's nominal model (CasADi + IPOPT).

Formulation (segment times, as in the "equivalent formulation" of Foehn et al. 2021's CPC):

* waypoints: race start (hover), g1 ... gG (the first lap), then g1 ... gG again (one periodic
  lap from gG to gG, whose end state equals its start state);
* one shooting segment per waypoint pair, N_j nodes each, with its own node duration dt_j;
  minimise sum_j N_j dt_j (first lap + lap);
* every segment ends on its gate's plane, inside the opening shrunk by the drone's collision
  radius and a margin, crossing it forwards (the periodic lap's last node has no gate rows of its
  own: it equals the lap's first node, whose rows hold already; repeating them made the Jacobian
  rank-deficient, their multipliers grew to 1e30 and IPOPT stalled on marv_like);
* full model (see controllers.oc.model): every rotor thrust command inside
  [0, thrust_fraction x max], body rates (commanded and flown) inside rate_fraction x limits,
  altitude and arena walls kept; the quaternion's components are unbounded (the dynamics keep its
  norm; bounds of [-1, 1] put a level start heading 0 exactly on qw's bound, where the barrier's
  multiplier of that fixed component reached 3e6);
* initial guess from a point-mass problem with the same structure (a few hundred milliseconds).

``plan_cached`` stores the result as ``<cache_dir>/<key>.npz`` where key hashes every input
(track, drone, model parameters, planner config, formulation version, CasADi version); the
indexer turns each such file into a row of the ``reference_laps`` table (datasets.reference_laps).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import logging
import math
import os
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from threadpoolctl import threadpool_limits

from controllers.oc.config import PlannerConfig
from controllers.oc.model import (
    NU,
    NX,
    CommandModel,
    attitudes_along,
    body_rates_between,
    command_model,
    quat_from_z_yaw,
)
from controllers.oc.reference import Reference
from sim.drone import DroneSpec
from sim.errors import SolverFailedError
from sim.quadrotor import GRAVITY_MPS2
from sim.track import TrackSpec

log = logging.getLogger(__name__)

# v2: attitude guess by parallel transport, real gate crossings; v3: no duplicated gate rows at the
# periodic lap's end, quaternion components unbounded (marv_like converges)
FORMULATION_VERSION = "segment-times-hermite-simpson-v3"


class InfeasiblePlanError(SolverFailedError):
    """The planning problem has no solution (or the solver could not find one); the message says
    which constraints are violated the most."""


# --- problem layout -----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Gate:
    center: np.ndarray  # [3]
    axes: np.ndarray  # [3, 3] columns: passing direction, left, up
    name: str


@dataclass(frozen=True)
class _Layout:
    """Segments of the node sequence: segment j spans nodes [first[j], first[j] + nodes[j]]."""

    waypoints: list[np.ndarray]  # segment j goes from waypoints[j] to waypoints[j + 1]
    gates: list[_Gate]  # the gate at the end of segment j
    nodes: list[int]
    lap_start_index: int  # -1 when not periodic
    first_lap_segments: int

    @property
    def first(self) -> list[int]:
        return [int(v) for v in np.concatenate(([0], np.cumsum(self.nodes)[:-1]))]

    @property
    def total_nodes(self) -> int:
        return int(sum(self.nodes))

    @property
    def gate_node(self) -> list[int]:
        return [f + n for f, n in zip(self.first, self.nodes, strict=True)]


def _gates(track: TrackSpec) -> list[_Gate]:
    out = []
    for gate in track.gates:
        a = math.radians(gate.heading_deg)
        axes = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        out.append(_Gate(np.array(gate.center_m, dtype=np.float64), axes, gate.name))
    return out


def _layout(track: TrackSpec, config: PlannerConfig) -> _Layout:
    gates = _gates(track)
    start = np.array(track.start.position_m, dtype=np.float64)
    waypoints = [start] + [g.center for g in gates]
    seg_gates = list(gates)
    lap_start = -1
    if config.periodic:
        waypoints += [g.center for g in gates]
        seg_gates += list(gates)
    nodes = []
    for j in range(len(seg_gates)):
        distance = float(np.linalg.norm(waypoints[j + 1] - waypoints[j]))
        nodes.append(max(config.min_nodes_per_segment, int(math.ceil(distance * config.nodes_per_m))))
    layout = _Layout(waypoints, seg_gates, nodes, -1, len(gates))
    if config.periodic:
        lap_start = layout.gate_node[len(gates) - 1]
    return _Layout(waypoints, seg_gates, nodes, lap_start, len(gates))


class _Constraints:
    """Constraint rows with names, to say which ones an infeasible solution violates."""

    def __init__(self) -> None:
        self.g: list = []
        self.lb: list[np.ndarray] = []
        self.ub: list[np.ndarray] = []
        self.names: list[str] = []

    def add(self, expr: ca.SX, lb: float | np.ndarray, ub: float | np.ndarray, name: str) -> None:
        n = expr.numel()
        self.g.append(ca.vec(expr))
        self.lb.append(np.broadcast_to(np.asarray(lb, dtype=np.float64), (n,)).copy())
        self.ub.append(np.broadcast_to(np.asarray(ub, dtype=np.float64), (n,)).copy())
        self.names += [name] * n

    def build(self) -> tuple[ca.SX, np.ndarray, np.ndarray]:
        return ca.vertcat(*self.g), np.concatenate(self.lb), np.concatenate(self.ub)

    def worst(self, values: np.ndarray, lb: np.ndarray, ub: np.ndarray, count: int = 4) -> str:
        violation = np.maximum(lb - values, 0.0) + np.maximum(values - ub, 0.0)
        by_name: dict[str, float] = {}
        for name, v in zip(self.names, violation, strict=True):
            by_name[name] = max(by_name.get(name, 0.0), float(v))
        ranked = sorted(((v, n) for n, v in by_name.items() if v > 1e-6), reverse=True)[:count]
        return ", ".join(f"{n} by {v:.3g}" for v, n in ranked) or "no constraint violated beyond 1e-6"


def _gate_constraints(cons: _Constraints, p: ca.SX, v: ca.SX, gate: _Gate, half_m: float, where: str) -> None:
    rel = ca.DM(gate.axes.T) @ (p - ca.DM(gate.center))
    cons.add(rel[0], 0.0, 0.0, f"{where}: on the plane of {gate.name}")
    cons.add(rel[1:3], -half_m, half_m, f"{where}: inside the opening of {gate.name}")
    cons.add(ca.dot(ca.DM(gate.axes[:, 0]), v), 0.5, np.inf, f"{where}: forwards through {gate.name}")


def _solve(nlp: dict, x0: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, lbg: np.ndarray, ubg: np.ndarray,
           cons: _Constraints, options: dict, what: str) -> tuple[np.ndarray, dict[str, Any]]:
    started, cpu = time.perf_counter(), time.process_time()
    solver = ca.nlpsol(re.sub(r"\W+", "_", what), "ipopt", nlp, options)
    built, built_cpu = time.perf_counter(), time.process_time()
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    stats = solver.stats()
    status = stats.get("return_status", "unknown")
    info = {"status": status, "iterations": int(stats.get("iter_count", -1)), "build_s": built - started,
            "build_cpu_s": built_cpu - cpu, "solve_s": time.perf_counter() - built, "solve_cpu_s": time.process_time() - built_cpu}
    if not stats.get("success", False):
        g = np.asarray(sol["g"]).ravel()
        raise InfeasiblePlanError(
            f"{what} failed after {info['iterations']} iterations; most violated: {cons.worst(g, lbg, ubg)}",
            status=status,
        )
    return np.asarray(sol["x"]).ravel(), info


MUMPS_PIVOT_ORDER = {"amd": 0, "amf": 2, "pord": 4, "qamd": 6, "auto": 7}


def _ipopt_options(config: PlannerConfig) -> dict:
    return {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": config.max_iter,
            "ipopt.tol": config.tol, "ipopt.mu_strategy": config.mu_strategy, "expand": config.expand,
            "ipopt.mumps_pivot_order": MUMPS_PIVOT_ORDER[config.mumps_ordering]}


# --- point mass ---------------------------------------------------------------------------------


def _point_mass(layout: _Layout, track: TrackSpec, model: CommandModel, config: PlannerConfig,
                half_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """Positions, velocities [K+1, 3], thrust accelerations [K, 3] and node dts per segment."""
    n_seg, total = len(layout.nodes), layout.total_nodes
    accel_max = config.point_mass_accel_fraction * config.thrust_fraction * model.collective_max_mps2
    p = ca.SX.sym("p", 3, total + 1)
    v = ca.SX.sym("v", 3, total + 1)
    a = ca.SX.sym("a", 3, total)
    dt = ca.SX.sym("dt", n_seg)
    cons = _Constraints()
    gravity = ca.DM([0.0, 0.0, GRAVITY_MPS2])
    for j, (first, nodes) in enumerate(zip(layout.first, layout.nodes, strict=True)):
        for k in range(first, first + nodes):
            acc = a[:, k] - gravity
            cons.add(p[:, k + 1] - (p[:, k] + dt[j] * v[:, k] + 0.5 * dt[j] ** 2 * acc), 0.0, 0.0, "point-mass dynamics")
            cons.add(v[:, k + 1] - (v[:, k] + dt[j] * acc), 0.0, 0.0, "point-mass dynamics")
            cons.add(ca.sumsqr(a[:, k]), 0.0, accel_max**2, "point-mass thrust")
        _gate_constraints(cons, p[:, first + nodes], v[:, first + nodes], layout.gates[j], half_m, f"segment {j}")
    cons.add(p[:, 0] - ca.DM(layout.waypoints[0]), 0.0, 0.0, "race start position")
    cons.add(v[:, 0], 0.0, 0.0, "race start at rest")
    if layout.lap_start_index >= 0:
        cons.add(v[:, total] - v[:, layout.lap_start_index], 0.0, 0.0, "periodic lap")
    g, lbg, ubg = cons.build()
    w = ca.vertcat(ca.vec(p), ca.vec(v), ca.vec(a), dt)
    lo, hi = _box(track, config)
    lbx = np.concatenate((np.tile(lo, total + 1), np.full(3 * (total + 1), -np.inf), np.full(3 * total, -np.inf),
                          np.full(n_seg, config.min_node_dt_s)))
    ubx = np.concatenate((np.tile(hi, total + 1), np.full(3 * (total + 1), np.inf), np.full(3 * total, np.inf),
                          np.full(n_seg, config.max_node_dt_s)))
    # guess: straight lines between the waypoints at a few m/s
    speed = 6.0
    p0, v0, dt0 = np.zeros((total + 1, 3)), np.zeros((total + 1, 3)), np.zeros(n_seg)
    for j, (first, nodes) in enumerate(zip(layout.first, layout.nodes, strict=True)):
        a_pt, b_pt = layout.waypoints[j], layout.waypoints[j + 1]
        d = np.linalg.norm(b_pt - a_pt)
        dt0[j] = np.clip(d / speed / nodes, config.min_node_dt_s, config.max_node_dt_s)
        for i in range(nodes + 1):
            p0[first + i] = a_pt + (b_pt - a_pt) * i / nodes
            v0[first + i] = (b_pt - a_pt) / max(d, 1e-9) * speed
    v0[0] = 0.0
    a0 = np.tile([0.0, 0.0, GRAVITY_MPS2], (total, 1))
    x0 = np.concatenate((p0.T.ravel(order="F"), v0.T.ravel(order="F"), a0.T.ravel(order="F"), dt0))
    x0 = np.clip(x0, lbx, ubx)
    sol, info = _solve({"x": w, "f": ca.dot(ca.DM(layout.nodes), dt), "g": g}, x0, lbx, ubx, lbg, ubg, cons, _ipopt_options(config), "point-mass plan")
    n3 = 3 * (total + 1)
    ps = sol[:n3].reshape(total + 1, 3)
    vs = sol[n3 : 2 * n3].reshape(total + 1, 3)
    acc = sol[2 * n3 : 2 * n3 + 3 * total].reshape(total, 3)
    return ps, vs, acc, {**info, "dt_s": sol[-n_seg:]}


def _box(track: TrackSpec, config: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array(track.arena.min_m, dtype=np.float64) + config.arena_margin_m
    hi = np.array(track.arena.max_m, dtype=np.float64) - config.arena_margin_m
    lo[2] = max(config.min_altitude_m, float(track.arena.min_m[2]))
    return lo, hi


# --- full model ---------------------------------------------------------------------------------


def plan(track: TrackSpec, drone: DroneSpec, config: PlannerConfig | None = None, *,
         model: CommandModel | None = None) -> Reference:
    """Solve the time-optimal problem (no cache); raises :class:`InfeasiblePlanError`.

    BLAS runs on one thread: the result is then the same on every run (with several threads the
    order of floating-point sums changes from run to run, and this non-convex problem can land in
    another local optimum), and it is faster on a shared machine."""
    with threadpool_limits(limits=1, user_api="blas"):
        return _plan(track, drone, config, model=model)


def _plan(track: TrackSpec, drone: DroneSpec, config: PlannerConfig | None = None, *,
          model: CommandModel | None = None) -> Reference:
    config = config or PlannerConfig()
    model = model or command_model(drone)
    started, started_cpu = time.perf_counter(), time.process_time()
    created = datetime.now(UTC).isoformat(timespec="seconds")
    layout = _layout(track, config)
    half_m = track.gate.opening_m / 2 - drone.collision_radius_m - config.gate_margin_m
    if half_m <= 0:
        raise InfeasiblePlanError(
            f"the gate opening ({track.gate.opening_m} m) leaves no room for the drone's radius "
            f"({drone.collision_radius_m} m) and the margin ({config.gate_margin_m} m)")
    pm_p, pm_v, pm_a, pm_info = _point_mass(layout, track, model, config, half_m)
    total = layout.total_nodes

    # Hermite-Simpson collocation with the command held over each interval (the sim's zero-order
    # hold), the midpoint states as variables: each node's derivatives involve three evaluations of
    # the model only (an RK4 step's Hessian costs 40x more to evaluate). One node's constraints are
    # a small SX function mapped over all nodes in MX, so derivatives are formed on it once.
    xk, uk, xmk, xn, dtk = (ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("x_mid", NX), ca.SX.sym("x_next", NX),
                            ca.SX.sym("dt"))
    f0, fm, f1 = model.xdot(xk, uk), model.xdot(xmk, uk), model.xdot(xn, uk)
    node = ca.Function("node", [xk, uk, xmk, xn, dtk], [
        ca.vertcat(xmk - 0.5 * (xk + xn) - dtk / 8 * (f0 - f1), xn - xk - dtk / 6 * (f0 + 4 * fm + f1)),
        ca.vertcat(model.motor_command(xk, uk), model.motor_command(xmk, uk)),
    ])
    xs = ca.MX.sym("x", NX, total + 1)
    xm = ca.MX.sym("x_mid", NX, total)
    us = ca.MX.sym("u", NU, total)
    # one duration per node, equal along a segment: a single variable per segment would couple
    # every node of the segment (dense KKT columns, slow factorisations)
    dt = ca.MX.sym("dt", 1, total)
    cons = _Constraints()
    thrust_hi = config.thrust_fraction * model.thrust_max_n
    defects, motors = node.map(total, "serial")(xs[:, :-1], us, xm, xs[:, 1:], dt)
    for first, nodes in zip(layout.first, layout.nodes, strict=True):
        cons.add(dt[first + 1 : first + nodes] - dt[first : first + nodes - 1], 0.0, 0.0, "equal node durations")
    cons.add(defects, 0.0, 0.0, "dynamics")
    cons.add(motors, 0.0, thrust_hi, "rotor thrust limits")
    for j, (first, nodes) in enumerate(zip(layout.first, layout.nodes, strict=True)):
        gate, node_at = layout.gates[j], first + nodes
        if not (layout.lap_start_index >= 0 and node_at == total):
            # the periodic lap's last node equals its first (a gate node constrained already): its
            # gate rows again would be linearly dependent on those and the periodic rows, which
            # leaves their multipliers undetermined (they grew to 1e30 on marv_like, IPOPT stalled)
            # - its crossing rows below (the node before behind the plane) are not implied: kept
            _gate_constraints(cons, xs[0:3, node_at], xs[3:6, node_at], gate, half_m, f"segment {j}")
        # a real crossing: the node before lies behind the gate's plane, the node after beyond it, by
        # ``gate_pass_depth_m`` (without
        # these a trajectory may touch the plane at the node between two nodes on the same side)
        ahead = ca.DM(gate.axes[:, 0])
        depth = config.gate_pass_depth_m
        cons.add(ca.dot(ahead, xs[0:3, node_at - 1] - ca.DM(gate.center)), -np.inf, -depth,
                 f"segment {j}: approach {gate.name} from behind")
        if node_at + 1 <= total:
            cons.add(ca.dot(ahead, xs[0:3, node_at + 1] - ca.DM(gate.center)), depth, np.inf,
                     f"segment {j}: leave {gate.name} ahead")
    smooth = [us[:, 1:] - us[:, :-1]]
    hover = model.mass_kg * GRAVITY_MPS2 / 4
    yaw0 = math.radians(track.start.heading_deg)
    x_start = np.concatenate((layout.waypoints[0], np.zeros(3), [0, 0, math.sin(yaw0 / 2), math.cos(yaw0 / 2)],
                              np.zeros(3), np.full(4, hover)))
    cons.add(xs[:, 0] - ca.DM(x_start), 0.0, 0.0, "race start hover")
    if layout.lap_start_index >= 0:
        cons.add(xs[:, total] - xs[:, layout.lap_start_index], 0.0, 0.0, "periodic lap")
    g, lbg, ubg = cons.build()
    time_total = ca.sum2(dt)
    # a small regulariser on command changes (scaled to the limits) makes bang-bang inputs trackable
    scale = ca.DM(np.concatenate(([model.collective_max_mps2], model.rate_limit_radps)))
    objective = time_total + 1e-4 * sum(ca.sumsqr(ca.diag(1.0 / scale) @ d) for d in smooth)
    w = ca.vertcat(ca.vec(xs), ca.vec(xm), ca.vec(us), ca.vec(dt))

    lo, hi = _box(track, config)
    rates = config.rate_fraction * model.rate_limit_radps
    # no bounds on the quaternion: a unit quaternion needs none, and [-1, 1] made a level start at
    # heading 0 (qw = 1, fixed by the start rows) sit on a bound (IPOPT's multipliers 3e6, stall)
    x_lo = np.concatenate((lo, np.full(3, -np.inf), np.full(4, -np.inf), -rates, np.zeros(4)))
    x_hi = np.concatenate((hi, np.full(3, np.inf), np.full(4, np.inf), rates, np.full(4, thrust_hi)))
    u_lo = np.concatenate(([0.0], -rates))
    u_hi = np.concatenate(([config.thrust_fraction * model.collective_max_mps2], rates))
    lbx = np.concatenate((np.tile(x_lo, 2 * total + 1), np.tile(u_lo, total), np.full(total, config.min_node_dt_s)))
    ubx = np.concatenate((np.tile(x_hi, 2 * total + 1), np.tile(u_hi, total), np.full(total, config.max_node_dt_s)))
    x0 = _initial_guess(layout, model, pm_p, pm_v, pm_a, pm_info["dt_s"], yaw0, x_start, config.attitude_guess)
    x0 = np.clip(x0, lbx, ubx)
    build_s = time.perf_counter() - started
    sol, info = _solve({"x": w, "f": objective, "g": g}, x0, lbx, ubx, lbg, ubg, cons, _ipopt_options(config),
                       "time-optimal plan")
    x_sol = sol[: NX * (total + 1)].reshape(total + 1, NX)
    n_x = NX * (2 * total + 1)
    u_sol = sol[n_x : n_x + NU * total].reshape(total, NU)
    node_dt = sol[-total:]
    dt_sol = node_dt[layout.first]
    t = np.concatenate(([0.0], np.cumsum(node_dt)))
    command = np.vstack((u_sol, u_sol[-1:]))
    x_sol[:, 6:10] /= np.linalg.norm(x_sol[:, 6:10], axis=1, keepdims=True)
    meta = {
        "track": track.name, "drone": drone.name, "num_gates": len(track.gates), "config": config.model_dump(),
        "formulation": FORMULATION_VERSION, "segment_nodes": layout.nodes, "segment_dt_s": dt_sol.tolist(),
        "point_mass": {k: v for k, v in pm_info.items() if k != "dt_s"}, "solver": info,
        "wall_s": time.perf_counter() - started, "build_s": build_s, "cpu_s": time.process_time() - started_cpu,
        "model": "nominal", "created_utc": created,
    }
    ref = Reference(t_s=t, p_world_m=x_sol[:, 0:3], v_world_mps=x_sol[:, 3:6], q_world_from_body_xyzw=x_sol[:, 6:10],
                    omega_body_radps=x_sol[:, 10:13], motor_thrust_n=x_sol[:, 13:17], command=command,
                    gate_node=np.array(layout.gate_node, dtype=np.int64), lap_start_index=layout.lap_start_index,
                    meta=meta)
    hits = frame_hits(ref, track, drone.collision_radius_m)
    meta["frame_hits"] = hits
    if hits:
        log.warning("the plan of %s flies through a gate's frame (the planner keeps only the gate it flies to; "
                    "a race along it crashes there): %s", track.name,
                    "; ".join(f"{h['gate']} at t = {h['t_s']:.2f} s, {-h['margin_m']:.2f} m outside its opening" for h in hits))
    log.info("planned %s with %s: first lap %.3f s, lap %.3f s, %d iterations, %.1f s", track.name, drone.name,
             ref.first_lap_time_s, ref.lap_time_s, info["iterations"], meta["wall_s"])
    return ref


def frame_hits(ref: Reference, track: TrackSpec, radius_m: float, samples_per_s: float = 2000.0) -> list[dict[str, Any]]:
    """Where the planned path crosses a gate's plane on its frame (the simulator's crash rule,
    sim.task.gate_crossings, with the drone's collision radius), sampled every 0.5 ms: the problem
    constrains only the gate each segment flies to, so the path may cut through another one's frame.
    One entry per crossing: gate, t_s, margin_m (negative: that far outside the opening)."""
    t = np.linspace(0.0, ref.duration_s, max(2, int(ref.duration_s * samples_per_s)))
    p, _ = ref.sample(t)
    p = p[:, :3]
    half = track.gate.opening_m / 2
    outer = half + track.gate.frame_width_m
    out = []
    for gate in _gates(track):
        rel = (p - gate.center) @ gate.axes  # gate frame: x through, y left, z up
        x0, x1 = rel[:-1, 0], rel[1:, 0]
        crossed = np.nonzero((x0 < 0) != (x1 < 0))[0]
        for i in crossed:
            f = x0[i] / (x0[i] - x1[i])
            point = rel[i] + f * (rel[i + 1] - rel[i])
            extent = max(abs(point[1]), abs(point[2]))
            if half - extent < radius_m and extent < outer + radius_m:
                out.append({"gate": gate.name, "t_s": round(float(t[i] + f * (t[i + 1] - t[i])), 3),
                            "margin_m": round(float(half - extent), 3)})
    return sorted(out, key=lambda h: h["t_s"])


def _initial_guess(layout: _Layout, model: CommandModel, p: np.ndarray, v: np.ndarray, a: np.ndarray,
                   dt: np.ndarray, yaw: float, x_start: np.ndarray, attitude_guess: str) -> np.ndarray:
    total = layout.total_nodes
    node_dt = np.concatenate([np.full(n, d) for n, d in zip(layout.nodes, dt, strict=True)])
    acc = np.vstack((a, a[-1:]))
    if attitude_guess == "transport":
        q = attitudes_along(acc, quat_from_z_yaw(acc[0], yaw))
    else:
        q = np.array([quat_from_z_yaw(acc_k, yaw) for acc_k in acc])
        for k in range(1, total + 1):  # keep one quaternion hemisphere
            if np.dot(q[k], q[k - 1]) < 0:
                q[k] = -q[k]
    w = np.zeros((total + 1, 3))
    for k in range(total):
        w[k + 1] = body_rates_between(q[k], q[k + 1], node_dt[k])
    w = np.clip(w, -model.rate_limit_radps, model.rate_limit_radps)
    thrust = np.linalg.norm(acc, axis=1) * model.mass_kg / 4
    x = np.column_stack((p, v, q, w, np.repeat(thrust[:, None], 4, 1)))
    x[0] = x_start
    u = np.column_stack((np.linalg.norm(a, axis=1), w[1:]))
    mid = 0.5 * (x[:-1] + x[1:])
    return np.concatenate((x.ravel(), mid.ravel(), u.ravel(), node_dt))


# --- cache --------------------------------------------------------------------------------------


def cache_key(track: TrackSpec, drone: DroneSpec, config: PlannerConfig, model: CommandModel | None = None) -> str:
    """Hash of every input of :func:`plan`: track, drone, the model's parameters, planner config,
    the formulation version and the CasADi version."""
    model = model or command_model(drone)
    probe_x = np.linspace(0.1, 1.7, NX)
    probe_u = np.array([9.0, 0.3, -0.2, 0.1])
    fingerprint = np.asarray(model.xdot(probe_x, probe_u)).ravel().round(12).tolist()
    blob = json.dumps({
        "track": track.model_dump(mode="json"), "drone": drone.model_dump(mode="json"),
        "config": config.model_dump(mode="json"), "model": fingerprint, "formulation": FORMULATION_VERSION,
        "casadi": ca.__version__,
    }, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


@contextlib.contextmanager
def _planning_lock(path: Path) -> Iterator[None]:
    """Hold ``.<key>.lock`` beside the reference (fcntl.flock) while it is planned, so processes
    that need the same reference at once (parallel evaluation tasks on one machine or on a shared
    filesystem with working flock) plan it once: the others wait, then read the file. The kernel
    drops the lock when its holder dies."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path.with_name(f".{path.stem}.lock"), os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("waiting for another process planning %s", path)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock (the file stays: removing it would race with a new holder)


def plan_cached(track: TrackSpec, drone: DroneSpec, config: PlannerConfig | None, cache_dir: str | Path, *,
                meta: dict[str, Any] | None = None) -> Reference:
    """The reference from ``<cache_dir>/<key>.npz`` if it exists, else planned and stored there
    (under a file lock: concurrent callers of the same inputs plan once). ``meta``: more metadata
    stored with a new plan (e.g. the planning code's version, ``code_version``)."""
    config = config or PlannerConfig()
    model = command_model(drone)
    path = Path(cache_dir) / f"{cache_key(track, drone, config, model)}.npz"
    if not path.is_file():
        with _planning_lock(path):
            if not path.is_file():  # not planned by the holder we waited for
                ref = plan(track, drone, config, model=model)
                ref = dataclasses.replace(ref, meta={**(meta or {}), **ref.meta, "cache_key": path.stem})
                ref.save(path)
                return dataclasses.replace(ref, meta={**ref.meta, "cache_path": str(path), "cache_hit": False})
    log.info("reference from cache %s", path)
    ref = Reference.load(path)
    return dataclasses.replace(ref, meta={**ref.meta, "cache_path": str(path), "cache_hit": True})


def plan_for_env(env_or_config: Any, cache_dir: str | Path, config: PlannerConfig | None = None, *,
                 meta: dict[str, Any] | None = None) -> Reference:
    """The (cached) reference of a :class:`sim.env.RacingEnv` or a :class:`sim.config.RacingConfig`."""
    from sim.drone import load_drone
    from sim.track import load_track

    racing = getattr(env_or_config, "config", env_or_config)
    return plan_cached(load_track(racing.track), load_drone(racing.drone), config, cache_dir, meta=meta)


def reference_path(track: TrackSpec, drone: DroneSpec, config: PlannerConfig | None, cache_dir: str | Path) -> Path:
    """Where :func:`plan_cached` keeps the reference of these inputs (it may not exist yet)."""
    return Path(cache_dir) / f"{cache_key(track, drone, config or PlannerConfig())}.npz"
