"""The scripted baseline pilot finishes laps on every registered track (sim + controllers + workers)."""

from __future__ import annotations

import pytest

from controllers.baseline import BaselinePilot
from sim.config import RacingConfig
from sim.env import RacingEnv
from workers.race import fly_races

pytestmark = pytest.mark.independent


@pytest.mark.slow
@pytest.mark.parametrize("track", ["split_s", "marv_like"])
def test_baseline_finishes_a_lap_under_randomisation(track):
    config = RacingConfig(
        track=track,
        laps=1,
        max_time_s=60,
        initial_state={"race_start_noise_m": 0.3},
        randomize={"thrust_scale": [0.9, 1.1], "mass_scale": [0.9, 1.1], "drag_scale": [0.8, 1.2], "delay_s": [0.0, 0.05]},
    )
    env = RacingEnv(config, num_envs=8, seed=0)
    summaries = fly_races(env, BaselinePilot(env.track, env.drone), seed=0)
    assert all(s.success for s in summaries), [s.outcome for s in summaries]
    for s in summaries:
        assert s.gates_passed == 7 and len(s.lap_times_s) == 1
        assert 10 < s.lap_times_s[0] < 60
        assert 0.15 <= s.min_gate_margin_m <= 0.75
