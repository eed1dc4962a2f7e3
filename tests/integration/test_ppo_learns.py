"""A short PPO run (about 15 s) learns to fly towards the gate on a toy task (no Ray)."""

from __future__ import annotations

import statistics

import pytest
import torch

from controllers.rl.ppo import train
from sim.env import RacingEnv
from tests.unit.test_rl import tiny_config

pytestmark = pytest.mark.slow  # one torch thread: two spin-wait against the other pytest worker (8x slower under load)


def sampled_return(model, config, n: int = 256) -> float:
    """Mean return of ``n`` episodes flown with the policy's sampled actions (the policy PPO trains;
    its own noise seeded). The deterministic (mean-action) policy of this 100-iteration toy run is no
    measure of learning: over seeds 0-3 it went from ~0 to -0.40 ... 1.13 m with this code and 0.96 /
    0.95 / -0.02 m with the code before its critic's batching changed (float noise from iteration 34
    on), while the sampled policy gained 0.45-2.95 m in every seed."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env = RacingEnv(config.env, num_envs=n, seed=77)
    obs = env.reset()
    total, alive = torch.zeros(n), torch.ones(n, dtype=torch.bool)
    torch.manual_seed(5)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        for _ in range(int(config.env.max_time_s * config.env.physics.control_hz)):
            step = env.step(model.actor(TensorDict(observation=obs, batch_size=[n]))["action"])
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
    before, after = sampled_return(untrained.model, config), sampled_return(trained.model, config)
    assert after > before + 0.3, (before, after)  # metres of progress in the 1 s episode
