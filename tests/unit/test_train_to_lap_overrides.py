"""The PPO benchmark's --set overrides: dotted paths into TrainConfig, validated, typos refused."""

from __future__ import annotations

import pytest

from benchmarks.train_to_lap import with_overrides
from controllers.rl.config import TrainConfig


def test_overrides_reach_nested_fields_and_are_validated():
    config = with_overrides(TrainConfig(), ["ppo.num_envs=2048", "env.physics.control_hz=50",
                                            "env.initial_state.segment_fraction=[0.8, 0.95]", "policy.init_log_std=-1"])
    assert config.ppo.num_envs == 2048 and config.env.physics.control_hz == 50
    assert (config.env.initial_state.segment_fraction.low, config.env.initial_state.segment_fraction.high) == (0.8, 0.95)
    assert config.policy.init_log_std == -1.0


@pytest.mark.parametrize(("item", "message"), [
    ("ppo.num_env=2048", "no field 'num_env'"),
    ("pop.num_envs=1", "'pop' is not a section"),
    ("ppo.num_envs", "expected KEY=VALUE"),
    ("ppo.num_envs=-3", "greater than or equal to 1"),
])
def test_bad_overrides_say_what_is_wrong(item, message):
    with pytest.raises(ValueError, match=message):
        with_overrides(TrainConfig(), [item])
