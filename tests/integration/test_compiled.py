"""Compiled physics (torch.compile and AOTInductor) computes what eager torch computes."""

from __future__ import annotations

import pytest
import torch

from sim.config import RacingConfig
from sim.env import RacingEnv

pytestmark = pytest.mark.independent


def _trajectory(env, steps=50):
    env.reset(seed=0)
    gen = torch.Generator().manual_seed(0)
    out = []
    for _ in range(steps):
        action = torch.rand(env.num_envs, 4, generator=gen) * 0.4 - 0.2
        action[:, 0] += 0.1
        out.append(env.step(action).observation)
    return torch.stack(out)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["jit", "aot"])
def test_compiled_step_matches_eager(mode, tmp_path, monkeypatch):
    monkeypatch.setenv("RACING_CACHE_DIR", str(tmp_path))
    # two substeps: the compiled graph unrolls the substep loop, and its compile time grows with it
    config = RacingConfig(physics={"substeps": 2}, randomize={"thrust_scale": [0.9, 1.1], "delay_s": [0.0, 0.04]})
    eager = _trajectory(RacingEnv(config, num_envs=3, seed=0))
    compiled = _trajectory(RacingEnv(config, num_envs=3, seed=0, compile=mode))
    assert torch.allclose(compiled, eager, atol=1e-4, rtol=1e-4)
    if mode == "aot":
        assert len(list(tmp_path.glob("step-*.pt2"))) == 1  # cached for the next process
