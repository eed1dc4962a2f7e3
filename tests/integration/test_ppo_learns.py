"""A short PPO run (about 15 s) learns to fly towards the gate on a toy task (no Ray)."""

from __future__ import annotations

import statistics

import pytest
import torch

from controllers.rl.ppo import train
from sim.env import RacingEnv
from tests.unit.test_rl import tiny_config

pytestmark = pytest.mark.slow  # one torch thread: two spin-wait against the other pytest worker (8x slower under load)


def deterministic_return(model, config, n: int = 64) -> float:
    env = RacingEnv(config.env, num_envs=n, seed=77)
    obs = env.reset()
    total, alive = torch.zeros(n), torch.ones(n, dtype=torch.bool)
    policy = model.deterministic()
    with torch.no_grad():
        for _ in range(int(config.env.max_time_s * config.env.physics.control_hz)):
            step = env.step(policy(obs))
            total += step.reward * alive
            alive &= ~(step.terminated | step.truncated)
            obs = step.observation
    return float(total.mean())


def test_a_short_training_run_improves_the_return():
    # the toy task: 1 s episodes from hover near a segment's middle on the tiny loop, rewarded for
    # progress towards the gate only (no crash or body-rate terms), so any gain is progress
    config = tiny_config(**{"ppo.num_envs": 128, "ppo.rollout_steps": 16, "ppo.minibatches": 2, "ppo.epochs": 2,
                            "ppo.critic_warmup_iterations": 1, "env.max_time_s": 1.0, "env.reward.crash_reward": 0.0,
                            "env.reward.bodyrate_coef": 0.0, "total_env_steps": 128 * 16 * 100, "threads": 1})
    untrained = train(config.model_copy(update={"total_env_steps": 1}))
    trained = train(config)
    per_step = [r.reward_per_step for r in trained.reports]
    assert statistics.mean(per_step[-6:]) > statistics.mean(per_step[:6])  # ~one episode length each
    before, after = deterministic_return(untrained.model, config), deterministic_return(trained.model, config)
    assert after > before + 0.3, (before, after)  # metres of progress in the 1 s episode
