"""DroneRacing-v0 works unchanged with Stable-Baselines3 (which makes it with render_mode="rgb_array")."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim
from sim.errors import BadInputError

sb3 = pytest.importorskip("stable_baselines3")


def test_rgb_array_render_passes_check_env():
    env = gym.make(sim.ENV_ID, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # unbounded observations are intended
        check_env(env.unwrapped)
    env.reset(seed=0)
    first = env.render()
    for _ in range(50):  # climb and pitch: the drone moves across the picture
        _, _, terminated, truncated, _ = env.step(np.array([0.3, 0.0, 0.4, 0.0], np.float32))
        if terminated or truncated:
            break
    later = env.render()
    assert first.shape == later.shape == (256, 256, 3) and first.dtype == np.uint8
    assert not np.array_equal(first, later)  # the drone moved and left a trail
    plain = gym.make(sim.ENV_ID)
    plain.reset(seed=0)
    assert plain.render() is None  # no render mode: nothing drawn
    from sim.envs.gym_env import DroneRacingEnv

    with pytest.raises(BadInputError, match="unknown render_mode 'ansi'; known: rgb_array"):
        DroneRacingEnv(render_mode="ansi")  # (gym.make wraps rgb_array in HumanRendering for 'human')


@pytest.mark.slow
def test_sb3_ppo_learns_a_few_hundred_steps_from_the_env_id():
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    model = sb3.PPO("MlpPolicy", sim.ENV_ID, n_steps=128, batch_size=64, n_epochs=1, seed=0, device="cpu")
    sb3_check_env(model.get_env().envs[0].unwrapped, warn=False)
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    action, _ = model.predict(model.get_env().reset(), deterministic=True)
    assert action.shape == (1, 4) and np.all(np.abs(action) <= 1.0)


@pytest.mark.slow
def test_sb3_make_vec_env_and_ppo():
    from stable_baselines3.common.env_util import make_vec_env

    vec = make_vec_env(sim.ENV_ID, n_envs=2, seed=0, env_kwargs={"track": "marv_like"})
    assert vec.num_envs == 2 and vec.render_mode == "rgb_array"
    model = sb3.PPO("MlpPolicy", vec, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=128)
    assert model.num_timesteps >= 128
    frames = vec.get_images()
    assert len(frames) == 2 and frames[0].shape == (256, 256, 3)
