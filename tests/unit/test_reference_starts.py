"""Reference starts: episodes that begin on a planned reference (sim.initial_states.ReferenceStarts)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from controllers.oc.reference import Reference
from sim.config import RacingConfig
from sim.env import RacingEnv
from sim.errors import BadInputError
from sim.track import TrackGeometry, load_track

NODES_PER_SEGMENT = 4


def straight_reference(track: str = "split_s") -> Reference:
    """Two laps of straight lines at 8 m/s through the gates' centres, in the planner's file layout
    (not a flyable plan): the race start, then NODES_PER_SEGMENT nodes a segment, the last on the gate;
    each node's rotor thrusts tell it (2 N + 0.01 N x its index)."""
    geometry = TrackGeometry.from_spec(load_track(track), dtype=torch.float64)
    centers = geometry.center_world_m.numpy()
    g = len(centers)
    waypoints = np.concatenate(([geometry.start_position_m.numpy()], centers, centers))
    points, gate_node = [waypoints[0]], []
    for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
        for k in range(1, NODES_PER_SEGMENT + 1):
            points.append(a + (b - a) * k / NODES_PER_SEGMENT)
        gate_node.append(len(points) - 1)
    p = np.array(points)
    v = np.gradient(p, axis=0)
    v = 8.0 * v / np.linalg.norm(v, axis=1, keepdims=True)
    m = len(p)
    command = np.tile([12.0, 0.5, -0.25, 0.1], (m, 1))
    return Reference(t_s=np.arange(m) * 0.1, p_world_m=p, v_world_mps=v,
                     q_world_from_body_xyzw=np.tile([0.0, 0.0, 0.0, 1.0], (m, 1)), omega_body_radps=np.tile([0.5, -0.25, 0.1], (m, 1)),
                     motor_thrust_n=2.0 + 0.01 * np.arange(m)[:, None] + np.array([0.0, 0.1, 0.2, 0.3]), command=command,
                     gate_node=np.array(gate_node, dtype=np.int64), lap_start_index=gate_node[g - 1],
                     meta={"track": track, "num_gates": g})


def reference_env(path, num_envs: int = 2000, **init) -> RacingEnv:
    config = RacingConfig(track="split_s", initial_state={"race_start_weight": 0.0, "reference_weight": 1.0,
                                                          "reference": str(path), **init})
    return RacingEnv(config, num_envs=num_envs, seed=0, dtype=torch.float64)


def node_of(env: RacingEnv, ref: Reference) -> np.ndarray:
    """The node each env started on, told by its rotor thrusts (see straight_reference)."""
    return np.rint((env.state.motor_thrust_n[:, 0].numpy() - 2.0) / 0.01).astype(int)


@pytest.fixture
def reference_file(tmp_path):
    return straight_reference().save(tmp_path / "plan.npz")


def test_reference_starts_put_each_env_on_a_node_flying_to_the_gate_after_it(reference_file):
    ref = Reference.load(reference_file)
    env = reference_env(reference_file, reference_noise_m=0.0, reference_velocity_noise_mps=0.0)
    env.reset()
    node = node_of(env, ref)
    np.testing.assert_allclose(env.state.p_world_m.numpy(), ref.p_world_m[node], atol=1e-9)
    np.testing.assert_allclose(env.state.v_world_mps.numpy(), ref.v_world_mps[node], atol=1e-9)
    np.testing.assert_allclose(env.state.motor_thrust_n.numpy(), ref.motor_thrust_n[node])
    # every node before the plan's last gate passage is drawn, none after it
    assert set(node.tolist()) == set(range(int(ref.gate_node[-1])))
    # the next gate is the first passage after the node: a node on gate k flies to gate k + 1
    after = np.searchsorted(ref.gate_node, node, side="right") % env.track.num_gates
    assert (env.next_gate.numpy() == after).all()
    on_gate_3 = node == ref.gate_node[2]
    assert on_gate_3.any() and (env.next_gate.numpy()[on_gate_3] == 3).all()
    assert not env.lap_timed.any()  # laps are timed from a race start or a lap's end only
    # the delay line holds the plan's command at the node
    np.testing.assert_allclose(env.state.command_history[:, 0].numpy(), ref.command[node])


def test_reference_starts_carry_their_noise_and_the_thrust_scale(reference_file):
    ref = Reference.load(reference_file)
    config = RacingConfig(track="split_s", randomize={"thrust_scale": [0.8, 1.1]},
                          initial_state={"race_start_weight": 0.0, "reference_weight": 1.0, "reference": str(reference_file),
                                         "reference_noise_m": 0.3, "reference_velocity_noise_mps": 1.0})
    env = RacingEnv(config, num_envs=2000, seed=0, dtype=torch.float64)
    env.reset()
    # the position and velocity within the noise's box around the node's
    node = node_of(env, ref)
    dp = env.state.p_world_m.numpy() - ref.p_world_m[node]
    dv = env.state.v_world_mps.numpy() - ref.v_world_mps[node]
    assert np.abs(dp).max() <= 0.3 + 1e-9 and dp.std(0) == pytest.approx([0.3 / 3**0.5] * 3, rel=0.1)  # uniform
    assert np.abs(dv).max() <= 1.0 + 1e-9 and dv.std(0) == pytest.approx([1.0 / 3**0.5] * 3, rel=0.1)
    # the delay line's collective: what makes the env's own rotors give the plan's thrust
    scale = env.params.thrust_scale.numpy()
    assert scale.std() > 0.05
    np.testing.assert_allclose(env.state.command_history[:, 0, 0].numpy(), ref.command[0, 0] / scale)


def test_a_mix_of_starts_keeps_its_weights(reference_file):
    config = RacingConfig(track="split_s", initial_state={"race_start_weight": 1.0, "segment_weight": 1.0,
                                                          "reference_weight": 2.0, "reference": str(reference_file)})
    env = RacingEnv(config, num_envs=4000, seed=0, dtype=torch.float64)
    env.reset()
    from_race_start = env.lap_timed.double().mean().item()
    moving = (env.state.v_world_mps.norm(dim=-1) > 1.0).double().mean().item()  # the plan's nodes fly at 8 m/s
    assert from_race_start == pytest.approx(0.25, abs=0.03) and moving == pytest.approx(0.5, abs=0.03)


def test_bad_reference_starts_are_refused_naming_the_field(tmp_path, reference_file):
    with pytest.raises(ValueError, match="need a reference"):
        RacingConfig(initial_state={"reference_weight": 1.0})
    with pytest.raises(BadInputError, match="initial_state.reference.*not found"):
        reference_env(tmp_path / "missing.npz", num_envs=2)
    with pytest.raises(BadInputError, match="initial_state.reference.*resolved.*by the trainer"):
        reference_env("planned", num_envs=2)
    np.savez(tmp_path / "bare.npz", p_world_m=np.zeros((3, 3)))
    with pytest.raises(BadInputError, match="lacks arrays"):
        reference_env(tmp_path / "bare.npz", num_envs=2)
    other = straight_reference("marv_like").save(tmp_path / "marv.npz")  # another track's plan
    with pytest.raises(BadInputError, match="does not fly this track"):
        reference_env(other, num_envs=2)


def test_the_trainer_resolves_planned_to_the_cached_plan_and_evaluations_fly_race_starts(tmp_path):
    from controllers.oc.planner import PlannerConfig, reference_path
    from controllers.rl.config import TrainConfig
    from controllers.rl.plans import resolve_plans
    from sim.drone import load_drone

    path = reference_path(load_track("split_s"), load_drone("race_4s"), PlannerConfig(), tmp_path)
    straight_reference().save(path)  # as if planned before: the cache is read, nothing is planned
    config = TrainConfig(env={"track": "split_s", "initial_state": {"reference_weight": 1.0, "reference": "planned"}})
    resolved = resolve_plans(config, tmp_path)
    assert resolved.env.initial_state.reference == str(path.resolve())
    assert resolve_plans(resolved, tmp_path) == resolved  # a file stays as it is
    unused = TrainConfig(env={"track": "split_s", "initial_state": {"reference": "planned"}})  # weight 0: no plan
    assert resolve_plans(unused, tmp_path / "empty") == unused and not (tmp_path / "empty").exists()
    RacingEnv(resolved.env, num_envs=4, seed=0).reset()
    evaluation = resolved.evaluation_env().initial_state
    assert evaluation.reference_weight == 0.0 and evaluation.race_start_weight == 1.0
