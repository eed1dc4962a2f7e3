"""The racing task: gate passage at speed, collisions, laps, rewards, observations."""

from __future__ import annotations

import math

import pytest
import torch

from sim.config import RacingConfig
from sim.env import RacingEnv
from sim.quadrotor import quat_from_yaw
from sim.task import CrashReason, command_to_action, observation_dim


def _env(n=1, **config):
    config.setdefault("physics", {"delay_s": 0.0})
    env = RacingEnv(RacingConfig(**config), num_envs=n, dtype=torch.float64)
    env.reset()
    return env


def _place(env, position, velocity, *, yaw=0.0, next_gate=0):
    n = env.num_envs
    state = env.state._replace(
        p_world_m=torch.as_tensor(position, dtype=env.dtype).expand(n, 3).clone(),
        v_world_mps=torch.as_tensor(velocity, dtype=env.dtype).expand(n, 3).clone(),
        q_world_from_body_xyzw=quat_from_yaw(torch.full((n,), yaw, dtype=env.dtype)),
    )
    env.state = state
    env.race = env.race._replace(next_gate=torch.full((n,), next_gate, dtype=torch.long))


def _hover_action(env):
    return command_to_action(env.params, env.state.command_history[:, 0])


def _fly(env, steps):
    results = []
    for _ in range(steps):
        results.append(env.step(_hover_action(env)))
    return results


def test_gate_passed_once_at_30_mps_with_interpolated_time():
    env = _env()
    g1 = env.track.center_world_m[0]
    _place(env, g1 - torch.tensor([2.0, 0, 0], dtype=torch.float64), [30.0, 0.0, 0.0])
    results = _fly(env, 12)
    passed = [r.info.gate_passed.item() for r in results]
    assert sum(passed) == 1
    hit = results[passed.index(True)].info
    assert int(hit.passed_gate) == 0
    assert float(hit.pass_time_s) == pytest.approx(2.0 / 30.0, abs=2e-3)
    assert float(hit.pass_speed_mps) == pytest.approx(30.0, rel=0.05)  # drag slows it a little
    assert float(hit.pass_margin_m) == pytest.approx(0.75, abs=0.05)
    assert int(env.next_gate) == 1
    assert not any(r.terminated.item() for r in results)


def test_backwards_through_the_opening_is_no_pass():
    env = _env()
    g1 = env.track.center_world_m[0]
    _place(env, g1 + torch.tensor([1.0, 0, 0], dtype=torch.float64), [-20.0, 0.0, 0.0], yaw=math.pi)
    results = _fly(env, 10)
    assert not any(r.info.gate_passed.item() for r in results)
    assert not any(r.terminated.item() for r in results)
    assert int(env.next_gate) == 0


@pytest.mark.parametrize(
    ("offset", "crash"),
    [((0.0, 0.85, 0.0), CrashReason.GATE_FRAME), ((0.0, 0.0, -0.9), CrashReason.GATE_FRAME), ((0.0, 0.0, 1.8), None)],
    ids=["frame-side", "frame-bottom", "above-the-frame"],
)
def test_frame_collision(offset, crash):
    env = _env()
    g1 = env.track.center_world_m[0]
    _place(env, g1 + torch.tensor([-1.0, *offset[1:]], dtype=torch.float64), [10.0, 0.0, 0.0])
    results = _fly(env, 20)
    reasons = [int(r.info.crash_reason) for r in results]
    if crash is None:
        assert not any(reasons)
        assert not any(r.info.gate_passed.item() for r in results)
    else:
        assert int(crash) in reasons
        step = reasons.index(int(crash))
        assert results[step].terminated.item()
        assert results[step].reward.item() < -9


def test_ground_and_arena_walls_are_crashes():
    env = _env(2)
    _place(env, [0.0, 0.0, 0.3], [0.0, 0.0, 0.0])
    env.state = env.state._replace(p_world_m=torch.tensor([[0.0, 0.0, 0.3], [13.5, 0.0, 2.0]], dtype=torch.float64),
                                   v_world_mps=torch.tensor([[0.0, 0.0, -3.0], [5.0, 0.0, 0.0]], dtype=torch.float64))
    reasons = [r.info.crash_reason.tolist() for r in _fly(env, 20)]
    assert [CrashReason.GROUND] in [[x[0]] for x in reasons]
    assert [CrashReason.ARENA_BOUNDS] in [[x[1]] for x in reasons]


def test_a_lap_ends_at_the_last_gate_and_success_after_the_configured_laps():
    env = _env(laps=1)
    track = env.track
    lap_times, success_steps = [], []
    for gate in range(track.num_gates):
        centre = track.center_world_m[gate]
        direction = track.world_from_gate[gate][:, 0]
        _place(env, centre - 0.5 * direction, 10.0 * direction, next_gate=gate)
        for r in _fly(env, 10):
            if r.info.lap_completed.item():
                lap_times.append(float(r.info.lap_time_s))
                assert r.info.lap_timed.item()
            if r.info.success.item():
                success_steps.append(float(r.info.t_s))
                assert r.terminated.item() and r.reward.item() > 9
                break
    assert len(lap_times) == 1 and lap_times[0] > 0
    assert len(success_steps) == 1
    assert int(env.gates_passed) == track.num_gates


def test_progress_reward_and_bodyrate_penalty():
    env = _env(reward={"bodyrate_coef": 0.0})
    g1 = env.track.center_world_m[0]
    _place(env, g1 - torch.tensor([5.0, 0, 0], dtype=torch.float64), [5.0, 0.0, 0.0])
    r = env.step(_hover_action(env))
    assert float(r.reward) == pytest.approx(0.05, abs=2e-3)  # 5 m/s * 10 ms towards the gate
    env2 = _env(reward={"bodyrate_coef": 0.5, "progress_coef": 0.0})
    env2.state = env2.state._replace(omega_body_radps=torch.tensor([[2.0, 0.0, 0.0]], dtype=torch.float64))
    r2 = env2.step(_hover_action(env2))
    assert float(r2.reward) == pytest.approx(-0.5 * float(env2.state.omega_body_radps.norm()), rel=1e-6)


@pytest.mark.parametrize("offset_m", [(0.0, 0.0), (0.4, 0.0), (-0.3, -0.45)])
def test_the_passage_refund_makes_progress_independent_of_where_the_gate_is_crossed(offset_m):
    """Through g1 at 10 m/s, centrally or off-centre: with the refund the progress sums to
    |p_start - c1| + |c2 - c1| - |p_end - c2| wherever the drone crosses; without it an off-centre
    crossing earns less, by what the refund gives back."""
    totals = {}
    for refund in (False, True):
        env = _env(reward={"bodyrate_coef": 0.0, "passage_refund": refund})
        c1, c2 = env.track.center_world_m[0], env.track.center_world_m[1]
        start = c1 + torch.tensor([-3.0, *offset_m], dtype=torch.float64)
        _place(env, start, [10.0, 0.0, 0.0])
        rewards = [r for r in _fly(env, 60)]
        assert not any(bool(r.info.crash_reason) for r in rewards) and int(env.gates_passed) == 1
        totals[refund] = sum(float(r.reward) for r in rewards)
        end = env.state.p_world_m[0]
        path_m = float((start - c1).norm() + (c2 - c1).norm() - (end - c2).norm())
    assert totals[True] == pytest.approx(path_m, abs=1e-9)
    # the refund: twice the distance to the centre at most, taken a step (10 cm here) past the plane
    off, refunded = math.hypot(*offset_m), totals[True] - totals[False]
    assert 0 <= refunded <= 2 * (off + 0.1)
    if off > 0:
        assert refunded > 0.3 * off


def test_observation_layout():
    env = _env(observation={"extras": ["body_rates", "last_action"]})
    obs = env.observe()
    assert obs.shape == (1, observation_dim(("body_rates", "last_action"))) == (1, 43)
    p = env.state.p_world_m[0]
    corners = env.track.corners_world_m
    assert torch.allclose(obs[0, 12:24].reshape(4, 3), corners[0] - p)
    assert torch.allclose(obs[0, 24:36].reshape(4, 3), corners[1] - corners[0])
    yaw = math.radians(-55.0)  # level at the race start, facing g1
    expected_rotation = [math.cos(yaw), -math.sin(yaw), 0, math.sin(yaw), math.cos(yaw), 0, 0, 0, 1]
    assert torch.allclose(obs[0, 3:12], torch.tensor(expected_rotation, dtype=torch.float64), atol=1e-6)
    # corners of a gate form a 1.5 m square around its centre
    side = (corners[:, 0] - corners[:, 1]).norm(dim=-1)
    assert torch.allclose(side, torch.full_like(side, 1.5))


def test_gate_frame_extra_is_the_drone_in_the_next_gates_frame():
    env = _env(observation={"extras": ["gate_frame"]})
    # g3 of split_s faces -144 deg: 1 m behind its plane, 0.5 m to its left, 0.2 m up, flying through at 4 m/s
    yaw = math.radians(-144.0)
    forward, left = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0]), torch.tensor([-math.sin(yaw), math.cos(yaw), 0.0])
    centre = env.track.center_world_m[2]
    position = centre - 1.0 * forward + 0.5 * left + torch.tensor([0.0, 0.0, 0.2])
    _place(env, position.tolist(), (4.0 * forward).tolist(), next_gate=2)
    obs = env.observe()[0]
    assert obs.shape == (42,)
    assert torch.allclose(obs[36:39], torch.tensor([-1.0, 0.5, 0.2], dtype=torch.float64), atol=1e-6)
    assert torch.allclose(obs[39:42], torch.tensor([4.0, 0.0, 0.0], dtype=torch.float64), atol=1e-6)


def test_time_limit_truncates():
    env = _env(max_time_s=0.5)
    results = _fly(env, 50)
    assert results[-1].truncated.item() and not results[-1].terminated.item()
    assert not any(r.truncated.item() for r in results[:-1])


def test_step_returns_the_applied_command():
    env = _env(2)
    action = torch.tensor([[0.0, 0.5, -0.5, 0.0], [3.0, -2.0, 0.1, 1.0]], dtype=torch.float64)
    command = env.step(action).command
    c_max = 4 * 8.5 / 0.752
    assert torch.allclose(command[0], torch.tensor([c_max / 2, 5.0, -5.0, 0.0], dtype=torch.float64))
    assert torch.allclose(command[1], torch.tensor([c_max, -10.0, 1.0, 4.0], dtype=torch.float64))  # clipped
