"""The compiled env step is compiled once: reset and step hand it states of one layout, for any
number of envs.

Dynamo guards on strides, on which inputs alias and on sizes; each guard failure is a whole new
Inductor compile (~60 s at 8 substeps), so a step that sees a second layout multiplies the cold
start of a training run, and an evaluation env of another size would pay its own. Traced here
with the "eager" backend (Dynamo's guards, no Inductor): a second compilation raises.
"""

from __future__ import annotations

import pytest
import torch
import torch._dynamo

import sim.env
from controllers.rl.config import TrainConfig, training_env
from sim.config import RacingConfig, RandomizationConfig, Range
from sim.env import RacingEnv


@pytest.fixture()
def traced(monkeypatch):
    monkeypatch.setattr(sim.env, "COMPILE_BACKEND", "eager")
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def _fly(env: RacingEnv, steps: int, generator: torch.Generator) -> None:
    n = env.num_envs
    for i in range(steps):
        step = env.step(torch.rand(n, 4, generator=generator) * 2 - 1)
        done = step.terminated | step.truncated
        if i % 3 == 2:
            done[: 1 + i % 5] = True  # partial resets of some envs, as training does
        if bool(done.any()):
            env.reset(done)


@pytest.mark.parametrize("config", [training_env(), RacingConfig(randomize=RandomizationConfig(
    thrust_scale=Range(low=0.9, high=1.1), delay_s=Range(low=0.02, high=0.05)))], ids=["training", "randomised"])
def test_step_compiles_once_across_steps_and_partial_resets(traced, config: RacingConfig) -> None:
    env = RacingEnv(config, num_envs=16, seed=0, compile=True)
    env.reset()
    generator = torch.Generator().manual_seed(0)
    with torch._dynamo.config.patch(error_on_recompile=True):
        _fly(env, 12, generator)
        env.reset()  # a full reset: fresh tensors again
        env.step(torch.zeros(16, 4))


@pytest.mark.parametrize("randomize", [RandomizationConfig(), RandomizationConfig(
    thrust_scale=Range(low=0.9, high=1.1), delay_s=Range(low=0.02, high=0.06))], ids=["nominal", "randomised"])
def test_an_evaluation_env_of_another_size_reuses_the_training_compilation(traced, randomize) -> None:
    # a randomised training env is evaluated on the nominal parameters, on its own delay line
    config = TrainConfig(env=training_env().model_copy(update={"randomize": randomize}))
    generator = torch.Generator().manual_seed(0)
    train_env = RacingEnv(config.env, num_envs=64, seed=0, compile=True)
    train_env.reset()
    _fly(train_env, 3, generator)
    with torch._dynamo.config.patch(error_on_recompile=True):
        for n in (50, 7):
            eval_env = RacingEnv(config.evaluation_env(), num_envs=n, seed=1, compile=True)
            eval_env.reset()
            _fly(eval_env, 4, generator)
