"""The adapters honour gymnasium's and torchrl's env contracts."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

import sim
from sim.config import RacingConfig
from sim.envs.gym_vector import DroneRacingVectorEnv
from sim.envs.torchrl_env import DroneRacingTorchRLEnv


@pytest.mark.parametrize("track", ["split_s", "marv_like"])
@pytest.mark.parametrize("drone", ["race_4s", "race_6s"])
def test_gymnasium_make_passes_check_env(track, drone):
    env = gym.make(sim.ENV_ID, track=track, drone=drone)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # unbounded observations are intended
        check_env(env.unwrapped)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (36,) and obs.dtype == np.float32


def test_make_vec_returns_the_native_batched_env():
    envs = gym.make_vec(sim.ENV_ID, num_envs=64, vectorization_mode="vector_entry_point")
    assert isinstance(envs.unwrapped, DroneRacingVectorEnv)
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (64, 36)
    obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
    assert reward.shape == terminated.shape == truncated.shape == (64,)
    assert info["crash_reason"].shape == (64,)


def _crash_soon(mode):
    # zero thrust from 1.2 m: every env hits the ground after about half a second
    env = DroneRacingVectorEnv(4, autoreset_mode=mode, physics={"delay_s": 0.0})
    env.reset(seed=0)
    action = np.tile(np.array([-1.0, 0, 0, 0], dtype=np.float32), (4, 1))
    for i in range(200):
        obs, reward, terminated, truncated, info = env.step(action)
        if terminated.any():
            return env, i, obs, reward, terminated, info, action
    raise AssertionError("never crashed")


def test_autoreset_next_step():
    env, _, obs, _, terminated, info, action = _crash_soon("next_step")
    assert terminated.all() and (info["crash_reason"] == int(sim.CrashReason.GROUND)).all()
    obs2, reward2, terminated2, truncated2, info2 = env.step(action)
    assert not terminated2.any() and (reward2 == 0).all()
    assert np.allclose(env.env.state.p_world_m[:, 2].numpy(), 1.2)  # back at the start
    assert (info2["crash_reason"] == 0).all()


def test_autoreset_same_step():
    env, _, obs, _, terminated, info, _ = _crash_soon("same_step")
    assert info["_final_obs"].all()
    assert not np.allclose(info["final_obs"], obs)
    assert np.allclose(env.env.state.p_world_m[:, 2].numpy(), 1.2)


def test_autoreset_disabled_needs_a_reset_mask():
    env, _, _, _, terminated, _, action = _crash_soon("disabled")
    obs, _ = env.reset(options={"reset_mask": np.array([True, False, False, False])})
    z = env.env.state.p_world_m[:, 2].numpy()
    assert z[0] == pytest.approx(1.2) and (z[1:] <= 0.0).all()
    with pytest.raises(ValueError, match="unknown autoreset_mode"):
        DroneRacingVectorEnv(2, autoreset_mode="sometimes")


def test_torchrl_env_passes_check_env_specs():
    env = DroneRacingTorchRLEnv(num_envs=16, seed=0, initial_state={"segment_weight": 1.0, "race_start_weight": 1.0})
    check_env_specs(env)
    td = env.rollout(20, break_when_any_done=False)
    assert td.batch_size == torch.Size([16, 20])
    assert torch.isfinite(td["next", "reward"]).all()


def test_torchrl_partial_reset():
    env = DroneRacingTorchRLEnv(num_envs=4, seed=0, physics={"delay_s": 0.0})
    td = env.reset()
    td["action"] = torch.tensor([[-1.0, 0, 0, 0]]).repeat(4, 1)
    for _ in range(10):
        td = env.step(td)["next"].set("action", td["action"])
    z_before = env.racing_env.state.p_world_m[:, 2].clone()
    reset_td = env.reset(td.set("_reset", torch.tensor([[True], [False], [False], [False]])))
    z = env.racing_env.state.p_world_m[:, 2]
    assert z[0] == pytest.approx(1.2) and torch.equal(z[1:], z_before[1:])
    assert reset_td["observation"].shape == (4, 36)


def test_same_seed_same_episode_with_randomisation():
    config = {
        "initial_state": {"race_start_noise_m": 0.3, "segment_weight": 1.0},
        "randomize": {"thrust_scale": [0.9, 1.1], "mass_scale": [0.9, 1.1], "drag_scale": [0.5, 1.5], "delay_s": [0.0, 0.04]},
    }

    def run(seed):
        env = DroneRacingVectorEnv(8, config, seed=seed)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        out = [obs]
        for _ in range(100):
            obs, *_ = env.step(rng.uniform(-1, 1, (8, 4)).astype(np.float32))
            out.append(obs)
        return np.stack(out)

    a, b, c = run(1), run(1), run(2)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("make", [
    lambda **kw: gym.make(sim.ENV_ID, **kw),
    lambda **kw: gym.make(sim.ENV_ID, config=RacingConfig(), **kw),  # a config object and overrides
    lambda **kw: gym.make_vec(sim.ENV_ID, num_envs=2, vectorization_mode="vector_entry_point",
                              config=RacingConfig(), **kw),
    lambda **kw: DroneRacingTorchRLEnv(num_envs=2, config=RacingConfig(), **kw),
])
def test_env_overrides_are_validated_with_the_config_messages(make):
    from sim.errors import BadInputError

    with pytest.raises(BadInputError) as caught:
        make(track="no_such_track", laps=-5)
    message = str(caught.value)
    assert "track: unknown track 'no_such_track'; known tracks: marv_like, split_s" in message
    assert "laps: Input should be greater than or equal to 1" in message
    with pytest.raises(ValueError, match="physics.delay_sx: Extra inputs are not permitted"):
        make(physics={"delay_sx": 0.04})
    env = make(physics={"delay_s": 0.04})  # a nested override merges into the config's physics
    config = getattr(env, "unwrapped", env).config
    assert config.physics.delay_s == 0.04 and config.physics.control_hz == RacingConfig().physics.control_hz
