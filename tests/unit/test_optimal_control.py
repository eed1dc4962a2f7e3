"""Optimal control: the time-optimal planner, its cache, and the MPCs (on a small three-gate loop)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch

from controllers.oc.config import PlannerConfig
from controllers.oc.model import command_model
from controllers.oc.planner import InfeasiblePlanError, cache_key, plan_cached
from controllers.oc.reference import Reference
from sim.drone import load_drone
from sim.errors import SolverFailedError
from sim.quadrotor import hover_state, make_params, step
from sim.track import TrackSpec

SMALL_TRACK = {
    "name": "oc_test_loop",
    "gate": {"opening_m": 1.5, "frame_width_m": 0.25},
    "gates": [
        {"name": "g1", "center_m": [0.0, 0.0, 2.0], "heading_deg": 0.0},
        {"name": "g2", "center_m": [5.0, 4.0, 2.5], "heading_deg": 90.0},
        {"name": "g3", "center_m": [0.0, 8.0, 2.0], "heading_deg": 180.0},
    ],
    "start": {"position_m": [-4.0, 0.5, 1.5], "heading_deg": 0.0},
    "arena": {"min_m": [-10.0, -6.0, 0.0], "max_m": [10.0, 12.0, 6.0]},
}
FAST = PlannerConfig(nodes_per_m=1.0, min_nodes_per_segment=12)


@pytest.fixture(scope="module")
def small_track() -> TrackSpec:
    return TrackSpec.model_validate(SMALL_TRACK)


@pytest.fixture(scope="module")
def drone():
    return load_drone("race_4s")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("references")


@pytest.fixture(scope="module")
def reference(small_track, drone, cache, small_loop_reference_file) -> Reference:
    import shutil

    shutil.copy(small_loop_reference_file, cache / small_loop_reference_file.name)
    return plan_cached(small_track, drone, FAST, cache)  # a cache hit


def _gate_frame(gate, p):
    a = math.radians(gate.heading_deg)
    axes = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return axes.T @ (p - np.array(gate.center_m))


pytestmark_slow = pytest.mark.slow  # planning the small track takes ~10-60 s of CPU on a shared 2-core machine


@pytestmark_slow
def _straight(small_track, gate_index: int, offset_up_m: float, seconds: float = 1.0) -> Reference:
    """A path straight through gate ``gate_index``'s plane, ``offset_up_m`` above its centre."""
    gate = small_track.gates[gate_index]
    a = math.radians(gate.heading_deg)
    ahead = np.array([math.cos(a), math.sin(a), 0.0])
    centre = np.array(gate.center_m) + [0.0, 0.0, offset_up_m]
    p = np.stack([centre - 2 * ahead, centre + 2 * ahead])
    z4 = np.zeros((2, 4))
    return Reference(t_s=np.array([0.0, seconds]), p_world_m=p, v_world_mps=np.tile(4 * ahead / seconds, (2, 1)),
                     q_world_from_body_xyzw=np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)), omega_body_radps=np.zeros((2, 3)),
                     motor_thrust_n=z4, command=z4, gate_node=np.array([1]), lap_start_index=-1, meta={"num_gates": 1})


def test_a_path_through_a_gates_frame_is_reported_and_the_plan_has_none(reference, small_track, drone):
    from controllers.oc.planner import frame_hits

    assert frame_hits(reference, small_track, drone.collision_radius_m) == []
    assert reference.meta["frame_hits"] == []
    half = small_track.gate.opening_m / 2
    (hit,) = frame_hits(_straight(small_track, 1, half + 0.1), small_track, drone.collision_radius_m)
    assert hit["gate"] == small_track.gates[1].name and hit["margin_m"] == pytest.approx(-0.1, abs=1e-3)
    assert hit["t_s"] == pytest.approx(0.5, abs=1e-3)
    assert frame_hits(_straight(small_track, 1, 0.0), small_track, drone.collision_radius_m) == []  # through the opening
    beyond = half + small_track.gate.frame_width_m + drone.collision_radius_m + 0.05
    assert frame_hits(_straight(small_track, 1, beyond), small_track, drone.collision_radius_m) == []  # over the frame


def test_plan_passes_every_gate_inside_its_opening(reference, small_track, drone):
    assert reference.periodic and len(reference.gate_node) == 2 * len(small_track.gates)
    half = small_track.gate.opening_m / 2 - drone.collision_radius_m
    for i, node in enumerate(reference.gate_node):
        gate = small_track.gates[i % len(small_track.gates)]
        rel = _gate_frame(gate, reference.p_world_m[node])
        assert abs(rel[0]) < 1e-4, f"gate {gate.name} not on its plane"
        assert np.abs(rel[1:]).max() <= half, f"gate {gate.name} passed outside its opening"
        v_gate = _gate_frame(gate, reference.v_world_mps[node] + np.array(gate.center_m))
        assert v_gate[0] > 0, "gate passed backwards"
    assert 1.0 < reference.lap_time_s < 5.0
    assert np.all(np.diff(reference.t_s) > 0)


@pytestmark_slow
def test_plan_respects_every_limit(reference, small_track, drone):
    model = command_model(drone)
    frac = FAST.thrust_fraction
    motors = np.array([np.asarray(model.motor_command(x, u)).ravel() for x, u in
                       zip(reference.x[:-1], reference.command[:-1], strict=True)])
    assert motors.min() >= -1e-6 and motors.max() <= frac * drone.thrust_max_per_motor_n + 1e-6
    assert reference.motor_thrust_n.max() <= frac * drone.thrust_max_per_motor_n + 1e-6
    limit = FAST.rate_fraction * np.array(drone.body_rate_limit_radps) + 1e-6
    assert np.all(np.abs(reference.omega_body_radps) <= limit)
    assert np.all(np.abs(reference.command[:, 1:]) <= limit)
    assert reference.p_world_m[:, 2].min() >= FAST.min_altitude_m - 1e-6
    # the periodic lap ends where it began, in every state
    np.testing.assert_allclose(reference.x[-1], reference.x[reference.lap_start_index], atol=1e-5)
    # race start: hover at the track's start
    np.testing.assert_allclose(reference.p_world_m[0], small_track.start.position_m, atol=1e-8)
    np.testing.assert_allclose(reference.v_world_mps[0], 0.0, atol=1e-8)


@pytestmark_slow
def test_plan_inputs_replayed_open_loop_follow_it(reference, drone):
    """The commands, replayed in the batched sim (nominal, no delay), fly the planned states."""
    params = make_params(drone, 1, delay_s=0.0, dtype=torch.float64)
    x0 = torch.as_tensor(reference.x[0:1])
    state = hover_state(params, x0[:, 0:3], torch.zeros(1, dtype=torch.float64), history=2)
    state = state._replace(q_world_from_body_xyzw=x0[:, 6:10].clone())
    errors = []
    for k in range(len(reference.t_s) - 1):
        if reference.t_s[k] >= 1.0:
            break
        dt = float(reference.t_s[k + 1] - reference.t_s[k])
        command = torch.as_tensor(reference.command[k : k + 1])
        state = step(params, state, command, control_dt_s=dt, substeps=8, integrator="rk4")
        errors.append(float(np.linalg.norm(state.p_world_m[0].numpy() - reference.p_world_m[k + 1])))
    assert len(errors) > 5
    assert max(errors) < 0.15, f"open-loop replay drifts {max(errors):.3f} m within the first second"


@pytestmark_slow
def test_reference_file_is_the_tracking_rewards_format(reference):
    from controllers.rl.rewards import load_reference

    path = reference.meta["cache_path"]
    ref = load_reference(path)
    assert ref.shape == (len(reference.t_s), 7)
    np.testing.assert_allclose(ref[:, 1:4], reference.p_world_m)
    again = Reference.load(path)
    np.testing.assert_allclose(again.x, reference.x)
    x, u = again.sample(np.array([0.0, again.duration_s + 0.5 * again.lap_time_s]))
    assert x.shape == (2, 17) and u.shape == (2, 4)


@pytestmark_slow
def test_cached_trajectory_is_reused_and_a_changed_input_replans(reference, small_track, drone, cache, monkeypatch):
    from controllers.oc import planner

    assert reference.meta["cache_hit"] is True  # the session's plan, copied into this cache
    started = time.perf_counter()
    again = plan_cached(small_track, drone, FAST, cache)
    assert again.meta["cache_hit"] is True and time.perf_counter() - started < 2.0
    np.testing.assert_array_equal(again.x, reference.x)
    changed = FAST.model_copy(update={"gate_margin_m": 0.2})
    assert cache_key(small_track, drone, changed) != cache_key(small_track, drone, FAST)
    heavier = drone.model_copy(update={"mass_kg": drone.mass_kg * 1.1})
    assert cache_key(small_track, heavier, FAST) != cache_key(small_track, drone, FAST)
    moved = small_track.model_copy(update={"start": small_track.start.model_copy(update={"position_m": (-4.0, 0.0, 1.5)})})
    assert cache_key(moved, drone, FAST) != cache_key(small_track, drone, FAST)
    calls = []
    monkeypatch.setattr(planner, "plan", lambda track, drone, config, model=None: calls.append(config) or reference)
    replanned = plan_cached(small_track, drone, changed, cache)
    assert calls == [changed] and replanned.meta["cache_hit"] is False
    assert len(list(cache.glob("*.npz"))) == 2
    plan_cached(small_track, drone, FAST, cache)
    assert len(calls) == 1  # the first inputs still come from the cache


@pytestmark_slow
def test_infeasible_problem_says_why(small_track, drone):
    # 12 nodes of at most 5 ms cannot cover 4 m from a hover
    config = FAST.model_copy(update={"max_node_dt_s": 0.005, "min_node_dt_s": 0.001, "max_iter": 200})
    with pytest.raises(InfeasiblePlanError) as caught:
        from controllers.oc.planner import plan

        plan(small_track, drone, config)
    assert isinstance(caught.value, SolverFailedError)
    assert "point-mass" in str(caught.value) and "violated" in str(caught.value)


def test_full_problem_has_no_dependent_rows_at_the_lap_end_and_no_quaternion_bounds(small_track, drone,
                                                                                    monkeypatch):
    """The NLP as handed to IPOPT (captured, not solved): the periodic lap's last node carries no gate
    rows of its own (they repeat the lap's first node's through the periodic rows: rank-deficient,
    IPOPT stalled on marv_like), and the quaternion is unbounded (the small loop starts at heading 0,
    qw = 1, which [-1, 1] bounds put exactly on a bound)."""
    from controllers.oc import planner

    captured = {}

    class _Stop(Exception):
        pass

    real_solve = planner._solve

    def solve(nlp, x0, lbx, ubx, lbg, ubg, cons, options, what):
        if what != "time-optimal plan":
            return real_solve(nlp, x0, lbx, ubx, lbg, ubg, cons, options, what)
        captured.update(names=list(cons.names), lbx=lbx, ubx=ubx, x0=x0)
        raise _Stop

    monkeypatch.setattr(planner, "_solve", solve)
    with pytest.raises(_Stop):
        planner.plan(small_track, drone, FAST)
    layout = planner._layout(small_track, FAST)
    names, gates = captured["names"], len(small_track.gates)
    last, lap_start_segment = len(layout.nodes) - 1, gates - 1
    for row in ("on the plane of", "inside the opening of", "forwards through"):
        assert f"segment {lap_start_segment}: {row} g3" in names
        assert f"segment {last}: {row} g3" not in names
    assert f"segment {last}: approach g3 from behind" in names  # not implied by the periodic rows
    assert "periodic lap" in names
    total = layout.total_nodes
    states = (2 * total + 1) * 17
    q = np.concatenate([np.arange(k * 17 + 6, k * 17 + 10) for k in range(2 * total + 1)])
    assert np.isinf(captured["lbx"][q]).all() and np.isinf(captured["ubx"][q]).all()
    assert np.isfinite(captured["ubx"][states:]).all()  # commands and node durations keep their bounds
    assert captured["x0"][9] == pytest.approx(1.0)  # the start's qw (heading 0): on [-1, 1]'s bound


def test_gate_too_small_for_the_drone_is_rejected(small_track, drone):
    from controllers.oc.planner import plan

    tiny = small_track.model_copy(update={"gate": small_track.gate.model_copy(update={"opening_m": 0.5})})
    with pytest.raises(InfeasiblePlanError, match="no room"):
        plan(tiny, drone, FAST)


# --- MPC -------------------------------------------------------------------------------------------


def _hover_reference(position, seconds=3.0, nodes=31) -> Reference:
    """A synthetic reference: hover at ``position`` (no planner needed)."""
    from controllers.oc.model import command_model

    drone = load_drone("race_4s")
    model = command_model(drone)
    m = nodes
    hover = model.mass_kg * 9.81 / 4
    return Reference(
        t_s=np.linspace(0.0, seconds, m), p_world_m=np.tile(position, (m, 1)), v_world_mps=np.zeros((m, 3)),
        q_world_from_body_xyzw=np.tile([0.0, 0.0, 0.0, 1.0], (m, 1)), omega_body_radps=np.zeros((m, 3)),
        motor_thrust_n=np.full((m, 4), hover), command=np.tile([9.81, 0.0, 0.0, 0.0], (m, 1)),
        gate_node=np.array([m - 1]), lap_start_index=-1, meta={"num_gates": 1},
    )


@pytest.fixture(scope="module")
def hover_env():
    from sim.config import RacingConfig
    from sim.env import RacingEnv

    env = RacingEnv(RacingConfig(track="split_s"), num_envs=2, dtype=torch.float64)
    env.reset(seed=0)
    return env


def _inputs(env):
    from controllers.base import ControllerInput

    return ControllerInput(env.observe(), env.state, env.next_gate, env.t_s)


def test_the_delay_line_prediction_steps_the_model_through_each_command_in_flight(hover_env):
    """One CasADi call for the whole delay line and every env: the model's RK4 step under each
    command of ``command_history`` (newest first), oldest first, for each env."""
    from controllers.oc.config import MPCConfig
    from controllers.oc.mpc import TrackingMPC

    env = hover_env
    mpc = TrackingMPC(env.track, env.drone, _hover_reference(env.track.start_position_m.double().numpy()),
                      MPCConfig(horizon_nodes=5), control_dt_s=0.01, delay_s=0.04)
    assert mpc.delay_steps == 4
    rng = np.random.default_rng(0)
    history = rng.uniform([5.0, -3.0, -3.0, -1.0], [30.0, 3.0, 3.0, 1.0], size=(2, 6, 4))
    state = env.state._replace(command_history=torch.as_tensor(history),
                               v_world_mps=torch.as_tensor(rng.normal(size=(2, 3))))
    predicted = mpc.predict(state)
    rk4 = mpc.model.rk4(1)
    for i in range(2):
        x = np.concatenate([t[i].double().numpy() for t in state[:5]])
        for k in (3, 2, 1, 0):  # the oldest command in flight first
            x = np.asarray(rk4(x, history[i, k], 0.01)).ravel()
        np.testing.assert_allclose(predicted[i], x, rtol=1e-12, atol=1e-12)
    assert not np.allclose(predicted[0], predicted[1])  # each env its own line


def test_in_place_evaluation_equals_casadis_call_and_refuses_sparse_results():
    """controllers.oc.inplace: the same numbers as a CasADi call (matrices as their transposes),
    buffers reused call after call, a sparse result refused with its name."""
    import casadi as ca

    from controllers.oc.inplace import InPlace

    x, m = ca.SX.sym("x", 3), ca.SX.sym("m", 3, 2)
    fn = ca.Function("f", [x, m], [ca.densify(ca.jacobian(ca.sin(x) * x[0], x)), ca.mtimes(m.T, x)], ["x", "m"], ["j", "y"])
    in_place = InPlace(fn)
    rng = np.random.default_rng(1)
    for _ in range(3):
        xv, mv = rng.normal(size=3), rng.normal(size=(3, 2))
        j, y = in_place(xv, mv.T)  # the (3, 2) argument as its (2, 3) transpose
        j_ref, y_ref = (np.asarray(v) for v in fn(xv, mv))
        np.testing.assert_allclose(j.T, j_ref, rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(y.T, y_ref, rtol=1e-15, atol=1e-15)
    with pytest.raises(ValueError, match="result 'j' is sparse"):
        InPlace(ca.Function("g", [x], [ca.jacobian(x * 2, x)], ["x"], ["j"]))


@pytest.mark.parametrize("solver", ["daqp", "qrqp", "osqp", "qpoases"])
def test_an_in_place_qp_solution_passes_the_optimality_check_and_a_wrong_one_does_not(solver):
    """The RTI's QP is evaluated in place (no solver status): its solution is accepted by the box-
    constrained QP's optimality conditions (rti.kkt_check), the same for every solver."""
    import casadi as ca

    from controllers.oc.inplace import InPlace
    from controllers.oc.rti import _qp_options, kkt_check

    rng = np.random.default_rng(3)
    n = 24
    m = rng.normal(size=(n, n))
    hess, grad = m @ m.T + np.eye(n), rng.normal(scale=20.0, size=n)
    lo, hi = -np.ones(n), np.ones(n)
    qp = ca.conic("qp", solver, {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity(0, n)}, _qp_options(solver))
    x, _, _, lam = (a.ravel().copy() for a in InPlace(qp)(h=hess, g=grad, lbx=lo, ubx=hi))
    reference = np.asarray(qp(h=hess, g=grad, lbx=lo, ubx=hi)["x"]).ravel()
    np.testing.assert_allclose(x, reference, atol=1e-6)
    active = np.isclose(np.abs(x), 1.0, atol=1e-6)
    assert 0 < active.sum() < n  # some bounds active, some not: the check sees both kinds
    assert kkt_check(hess, grad, x, lam, lo, hi) == "optimal"
    assert kkt_check(hess, grad, x + 0.01, lam, lo, hi).startswith("stationarity")
    assert kkt_check(hess, grad, x, -lam, lo, hi) != "optimal"
    assert kkt_check(hess, grad, np.full(n, np.nan), lam, lo, hi) == "not finite"


def test_the_rti_linearisation_is_the_models_rollout_and_jacobians():
    """CondensedRTI.linearised (in place) against the model evaluated node by node."""
    import casadi as ca

    from controllers.oc.model import NU, NX
    from controllers.oc.rti import CondensedRTI

    model = command_model(load_drone("race_4s"))
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    node = ca.Function("node", [x, u], [model.rk4(1)(x, u, 0.05)])
    rti = CondensedRTI(node, NX, NU, 6)
    x0 = np.concatenate(([0.0, 0.0, 1.0, 1.0, -0.5, 0.2], [0.0, 0.0, 0.0, 1.0], [0.3, -0.2, 0.1], np.full(4, 2.0)))
    u_bar = np.tile([9.81, 0.5, -0.3, 0.2], (6, 1)) + np.random.default_rng(2).normal(scale=0.2, size=(6, 4))
    x_bar, a, b = rti.linearised(x0, u_bar)
    jac = ca.Function("node_jacobians", [x, u], [ca.jacobian(node(x, u), x), ca.jacobian(node(x, u), u)])
    xk = x0
    for k in range(6):
        np.testing.assert_allclose(x_bar[k], xk, rtol=1e-12, atol=1e-12)
        a_ref, b_ref = (np.asarray(v) for v in jac(xk, u_bar[k]))
        np.testing.assert_allclose(a[k], a_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b[k], b_ref, rtol=1e-12, atol=1e-12)
        xk = np.asarray(node(xk, u_bar[k])).ravel()
    np.testing.assert_allclose(x_bar[6], xk, rtol=1e-12, atol=1e-12)


@pytest.mark.slow  # ~120 solves: 5-25 s on the shared 2-core machine
def test_tracking_mpc_holds_a_hover_reference_through_the_delay(hover_env):
    from controllers.base import Controller
    from controllers.oc.config import MPCConfig
    from controllers.oc.mpc import TrackingMPC

    env = hover_env
    start = env.track.start_position_m.double().numpy() + np.array([0.3, -0.2, 0.2])  # off by ~0.4 m
    ref = _hover_reference(start)
    mpc = TrackingMPC(env.track, env.drone, ref, MPCConfig(horizon_nodes=10), control_dt_s=0.01, delay_s=0.04)
    assert isinstance(mpc, Controller)
    env.reset(seed=0)
    for _ in range(60):
        action = mpc.act(_inputs(env))
        assert action.shape == (2, 4) and torch.isfinite(action).all() and action.abs().max() <= 1.0
        env.step(action)
    d = mpc.diagnostics
    assert set(d) >= {"solve_ms", "iterations", "success", "fallback", "tracking_error_m"}
    assert d["solve_ms"].shape == (2,) and d["success"].all()
    assert (np.linalg.norm(env.state.p_world_m.numpy() - start, axis=1) < 0.15).all()


@pytest.mark.slow  # builds two MPCs: 3-9 s
def test_solver_failure_raises_a_typed_error_or_falls_back(hover_env):
    from controllers.oc.config import MPCConfig
    from controllers.oc.mpc import TrackingMPC

    env = hover_env
    env.reset(seed=0)
    ref = _hover_reference(env.track.start_position_m.double().numpy() + np.array([3.0, 0.0, 1.0]))
    # the nlp method: one interior-point iteration cannot converge
    nlp = {"method": "nlp", "max_iter": 1}
    strict = TrackingMPC(env.track, env.drone, ref, MPCConfig(horizon_nodes=10, on_failure="raise", **nlp))
    with pytest.raises(SolverFailedError, match="env 0"):
        strict.act(_inputs(env))
    lenient = TrackingMPC(env.track, env.drone, ref, MPCConfig(horizon_nodes=10, **nlp))
    action = lenient.act(_inputs(env))
    assert torch.isfinite(action).all()
    assert lenient.diagnostics["fallback"].all() and not lenient.diagnostics["success"].any()


def test_rti_failure_raises_a_typed_error_or_falls_back_to_hover(hover_env):
    """The rti method's QP cannot solve a problem whose state estimate is not finite: it raises, or
    flies the documented hover command, never a NaN."""
    from controllers.base import ControllerInput
    from controllers.oc.config import MPCConfig
    from controllers.oc.mpc import TrackingMPC

    env = hover_env
    env.reset(seed=0)
    ref = _hover_reference(env.track.start_position_m.double().numpy())
    broken = env.state._replace(v_world_mps=torch.full_like(env.state.v_world_mps, float("nan")))
    inputs = ControllerInput(env.observe(), broken, env.next_gate, env.t_s)
    strict = TrackingMPC(env.track, env.drone, ref, MPCConfig(horizon_nodes=5, on_failure="raise"))
    with pytest.raises(SolverFailedError, match="env 0"):
        strict.act(inputs)
    lenient = TrackingMPC(env.track, env.drone, ref, MPCConfig(horizon_nodes=5))
    action = lenient.act(inputs)
    assert torch.isfinite(action).all()
    assert lenient.diagnostics["fallback"].all() and not lenient.diagnostics["success"].any()
    hover = lenient.to_action(lenient.hover_command[None, :].repeat(2, 0), dtype=action.dtype)
    torch.testing.assert_close(action, hover)


@pytest.mark.slow  # 2 laps of the small track with the tracking MPC: 10-40 s
def test_tracking_mpc_completes_laps_in_the_nominal_sim(reference, tmp_path):
    from controllers.oc.config import MPCConfig
    from controllers.oc.mpc import TrackingMPC

    summary, d = _fly_small_track(TrackingMPC, MPCConfig(), reference, tmp_path)
    assert summary.success, summary.outcome
    assert len(summary.lap_times_s) == 2
    # the first command acts after the 40 ms delay: the lap is the plan's plus the delay
    assert abs(summary.lap_times_s[0] - reference.first_lap_time_s - 0.04) < 0.05
    assert d["success"].all() and not d["fallback"].any()
    assert float(np.mean(d["tracking_error_m"])) < 0.05


def _fly_small_track(controller_class, config, reference, tmp_path):
    import yaml

    from sim.config import RacingConfig
    from sim.env import RacingEnv
    from workers.race import fly_races

    track_file = tmp_path / "oc_test_loop.yaml"
    track_file.write_text(yaml.safe_dump(SMALL_TRACK))
    env = RacingEnv(RacingConfig(track=str(track_file), laps=2, max_time_s=10.0), num_envs=1, dtype=torch.float64)
    mpc = controller_class(env.track, env.drone, reference, config, control_dt_s=env.control_dt_s, delay_s=0.04)
    values: dict[str, list] = {}

    class Recording:
        name = mpc.name

        def reset(self, mask=None):
            mpc.reset(mask)

        def act(self, inputs):
            action = mpc.act(inputs)
            for k, v in mpc.diagnostics.items():
                values.setdefault(k, []).append(v[0])
            return action

    [summary] = fly_races(env, Recording(), seed=0)
    return summary, {k: np.asarray(v) for k, v in values.items()}


@pytest.mark.slow  # 2 laps of the small track with the contouring MPC: 10-40 s
def test_contouring_mpc_completes_laps_in_the_nominal_sim(reference, tmp_path):
    from controllers.oc.config import MPCCConfig
    from controllers.oc.mpc import ContouringMPC

    summary, d = _fly_small_track(ContouringMPC, MPCCConfig(), reference, tmp_path)
    assert summary.success, summary.outcome
    assert len(summary.lap_times_s) == 2
    # progress is maximised, not a clock followed: the laps are near the plan's, not tied to it. The
    # launch from hover is the MPCC's weak part: on the plan of formulation v3 (first lap 1.632 s,
    # lap 1.937 s) it flew 2.381 / 1.872 s; on v2's slower launch (1.743 s) 1.665 / 1.871 s
    assert summary.lap_times_s[0] < reference.first_lap_time_s * 1.6
    assert summary.lap_times_s[1] < reference.lap_time_s * 1.3
    assert d["success"].all() and not d["fallback"].any()
    assert float(np.median(d["contouring_error_m"])) < 0.1
    assert np.all(np.diff(d["progress_m"]) > -0.5)  # progress along the path only grows (projection noise aside)
    assert {"solve_ms", "iterations", "lag_error_m", "progress_speed_mps"} <= set(d)


@pytest.mark.slow  # 3 x 5 cold MPCC solves
def test_the_mpcc_cost_of_the_value_figure_is_lowest_on_the_path(reference, small_track):
    """The report's 'negative MPC cost' panel: the optimised horizon's cost from hover states before
    the first gate (straight ahead of the race start) is finite, and lower on its centre line, where the
    path runs, than 3 m aside."""
    from platform.report import mpc_cost_grid
    from sim.track import TrackGeometry

    track = TrackGeometry.from_spec(small_track)
    world, cost = mpc_cost_grid(reference, track, load_drone("race_4s"), 0, np.array([-3.0, -2.0, -1.0]),
                                np.array([-3.0, -1.5, 0.0, 1.5, 3.0]))
    assert world.shape == (3, 5, 3) and np.isfinite(cost).all()
    # medians over the three distances: the offline SQP (not convex) lands in a worse local minimum at
    # some states (on the plan of formulation v3: 7.6e3 on the centre line 2 m before the gate, 51 at
    # 0.5 m beside it, 36 and 166 at 0.5 m before and behind it; 6.5e3 and 8.9e3 3 m aside)
    centre, left, right = np.median(cost[:, 2]), np.median(cost[:, 0]), np.median(cost[:, 4])
    assert centre < left and centre < right
