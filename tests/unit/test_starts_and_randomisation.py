"""Initial states (race start, segment hovers, gate-pass buffer) and domain randomisation."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from sim.config import RacingConfig
from sim.env import RacingEnv
from sim.quadrotor import GRAVITY_MPS2, history_length
from sim.task import command_to_action
from sim.track import load_track


def test_race_start_with_noise():
    env = RacingEnv(RacingConfig(initial_state={"race_start_noise_m": 0.2}), num_envs=2000, seed=0)
    env.reset()
    offset = env.state.p_world_m - env.track.start_position_m
    assert offset.std(0).numpy() == pytest.approx([0.2, 0.2, 0.2], abs=0.02)
    assert (env.next_gate == 0).all() and env.lap_timed.all()


def test_segment_hovers_lie_near_segment_midpoints_and_face_their_gate():
    config = RacingConfig(initial_state={"race_start_weight": 0.0, "segment_weight": 1.0, "segment_noise_m": 0.5})
    env = RacingEnv(config, num_envs=1000, seed=0)
    env.reset()
    track = env.track
    g = track.num_gates
    target = env.next_gate
    begin = torch.where((target == 0)[:, None], track.start_position_m, track.center_world_m[(target - 1) % g])
    # a segment ending at gate 0 starts at the race start or at the last gate (loop)
    begin_loop = torch.where((target == 0)[:, None], track.center_world_m[g - 1], begin)
    mid = 0.5 * (begin + track.center_world_m[target])
    mid_loop = 0.5 * (begin_loop + track.center_world_m[target])
    dist = torch.minimum((env.state.p_world_m - mid).abs().amax(-1), (env.state.p_world_m - mid_loop).abs().amax(-1))
    assert dist.max() <= 0.5 + 1e-5
    assert set(target.tolist()) == set(range(g))
    assert (env.state.v_world_mps == 0).all() and not env.lap_timed.any()


def test_gate_pass_buffer_fills_and_feeds_resets():
    config = RacingConfig(
        physics={"delay_s": 0.0},
        initial_state={"race_start_weight": 1.0, "buffer_weight": 1.0, "buffer_min_size": 4},
    )
    env = RacingEnv(config, num_envs=8, seed=0, dtype=torch.float64)
    env.reset()
    g1 = env.track.center_world_m[0]
    env.state = env.state._replace(
        p_world_m=(g1 - torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64)).expand(8, 3).clone(),
        v_world_mps=torch.tensor([[10.0, 0.0, 0.0]], dtype=torch.float64).expand(8, 3).clone(),
    )
    for _ in range(10):
        env.step(command_to_action(env.params, env.state.command_history[:, 0]))
    assert env.buffer.size == 8
    assert (env.buffer.next_gate[:8] == 1).all()
    env.reset()
    from_buffer = env.next_gate == 1
    assert from_buffer.any() and (~from_buffer).any()
    assert (env.state.v_world_mps[from_buffer, 0] > 5).all()


def test_randomisation_is_per_env_within_ranges_and_leaves_nominal_alone():
    ranges = {"thrust_scale": [0.8, 1.2], "drag_scale": [0.5, 1.5], "mass_scale": [0.9, 1.1], "delay_s": [0.0, 0.06],
              "translational_lift_s2pm2": [0.0, 1.5e-3]}
    env = RacingEnv(RacingConfig(randomize=ranges), num_envs=512, seed=0)
    env.reset()
    p, nominal = env.params, env.nominal_params
    assert p.thrust_scale.min() >= 0.8 and p.thrust_scale.max() <= 1.2 and p.thrust_scale.std() > 0.05
    ratio = p.drag_coef_nspm / nominal.drag_coef_nspm
    assert torch.allclose(ratio[:, 0], ratio[:, 2]) and ratio.min() >= 0.5 and ratio.max() <= 1.5
    assert p.mass_kg.min() >= 0.752 * 0.9 - 1e-6 and p.mass_kg.max() <= 0.752 * 1.1 + 1e-6
    assert torch.equal(p.model_mass_kg, nominal.model_mass_kg)  # the controller keeps the nominal mass
    assert p.delay_s.min() >= 0 and p.delay_s.max() <= 0.06
    assert p.lift_coef_s2pm2.min() >= 0 and p.lift_coef_s2pm2.max() <= 1.5e-3 and p.lift_coef_s2pm2.std() > 2e-4
    assert (nominal.thrust_scale == 1).all() and (nominal.delay_s == 0.04).all() and (nominal.lift_coef_s2pm2 == 0).all()
    assert env.history == history_length(0.06, 0.01) == 7
    # hover states account for each env's thrust scale and mass
    expected = p.mass_kg * GRAVITY_MPS2 / (p.thrust_scale * p.model_mass_kg)
    assert torch.allclose(env.state.command_history[:, 0, 0], expected)
    # a partial reset redraws only the reset envs
    before = p.thrust_scale.clone()
    mask = torch.zeros(512, dtype=torch.bool)
    mask[:10] = True
    env.reset(mask)
    assert torch.equal(env.params.thrust_scale[10:], before[10:])
    assert not torch.equal(env.params.thrust_scale[:10], before[:10])


def test_randomised_hover_holds_with_the_true_parameters():
    env = RacingEnv(RacingConfig(randomize={"thrust_scale": [0.8, 1.2], "mass_scale": [0.8, 1.2]}), num_envs=64, seed=1)
    env.reset()
    start = env.state.p_world_m.clone()
    action = command_to_action(env.params, env.state.command_history[:, 0])
    for _ in range(100):
        env.step(action)
    assert (env.state.p_world_m - start).norm(dim=-1).max() < 0.01


def test_registered_tracks():
    split_s = load_track("split_s")
    assert len(split_s.gates) == 7 and split_s.gate.opening_m == 1.5
    g4, g5 = split_s.gates[3], split_s.gates[4]
    assert g4.center_m[2] > g5.center_m[2] + 2 and abs(g4.center_m[0] - g5.center_m[0]) < 0.1
    assert abs(abs(g4.heading_deg - g5.heading_deg) - 180) < 1e-9  # flown in opposite directions
    marv = load_track("marv_like")
    assert len(marv.gates) == 7 and "reconstruction" in marv.description
    size = [hi - lo for lo, hi in zip(marv.arena.min_m, marv.arena.max_m, strict=True)]
    assert size == [30.0, 30.0, 8.0]


def test_every_registered_track_is_approached_from_the_front(tmp_path):
    """The straight line from each gate to the next (and from the start to g1) must not reach the
    gate from behind: on such a leg the study's gate-progress reward leads to the gate's back (a
    policy hovered before marv_like's g7 while its closing leg reached g1 at 121 degrees)."""
    from sim.track import TRACKS

    for name in TRACKS.names():
        track = load_track(name)
        angles = track.approach_angles_deg()
        assert len(angles) == len(track.gates) and max(angles) <= 90.0 + 1e-6, (name, angles)
        assert track.start_approach_angle_deg() < 90.0, name  # the start lies before g1
    # the helper itself: a gate reached from behind reads above 90 degrees, a straight one 0
    text = (Path(__file__).parents[2] / "sim" / "tracks" / "split_s.yaml").read_text()
    behind = tmp_path / "behind.yaml"
    behind.write_text(text.replace("{name: g1, center_m: [-0.90, -1.27, 3.48], heading_deg: 0}",
                                   "{name: g1, center_m: [-0.90, -1.27, 3.48], heading_deg: 180}"))
    turned = load_track(behind)
    angles = turned.approach_angles_deg()
    assert angles[0] > 90 and angles[1:] == pytest.approx(load_track("split_s").approach_angles_deg()[1:])
    assert turned.start_approach_angle_deg() > 90  # the start now lies behind g1 too
