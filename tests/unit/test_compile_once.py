"""The compiled env step is compiled once: reset and step hand it states of one layout.

Dynamo guards on strides and on which inputs alias; each guard failure is a whole new Inductor
compile (~45 s at 8 substeps), so a step that sees a second layout triples the cold start of a
training run. Traced here with the "eager" backend (Dynamo's guards, no Inductor): a second
compilation raises.
"""

from __future__ import annotations

import functools

import pytest
import torch
import torch._dynamo

from controllers.rl.config import training_env
from sim.config import RandomizationConfig, Range, RacingConfig
from sim.env import RacingEnv
from sim.race import race_step


@pytest.mark.parametrize("config", [training_env(), RacingConfig(randomize=RandomizationConfig(
    thrust_scale=Range(low=0.9, high=1.1), delay_s=Range(low=0.02, high=0.05)))], ids=["training", "randomised"])
def test_step_compiles_once_across_steps_and_partial_resets(config: RacingConfig) -> None:
    torch._dynamo.reset()
    env = RacingEnv(config, num_envs=16, seed=0)
    env._race_step = torch.compile(functools.partial(race_step, env.rules, env._physics_step),  # noqa: SLF001
                                   backend="eager", dynamic=False)
    env.reset()
    generator = torch.Generator().manual_seed(0)
    with torch._dynamo.config.patch(error_on_recompile=True):
        for i in range(12):
            step = env.step(torch.rand(16, 4, generator=generator) * 2 - 1)
            done = step.terminated | step.truncated
            if i % 3 == 2:
                done[: 1 + i % 5] = True  # partial resets of some envs, as training does
            if bool(done.any()):
                env.reset(done)
        env.reset()  # a full reset: fresh tensors again
        env.step(torch.zeros(16, 4))
