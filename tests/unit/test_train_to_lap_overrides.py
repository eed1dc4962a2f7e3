"""The PPO benchmark's --set overrides: dotted paths into TrainConfig, validated, typos refused."""

from __future__ import annotations

from pathlib import Path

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


def test_the_lap_ratio_weighs_the_first_lap_from_the_hover_start_and_the_flying_laps():
    import math

    from benchmarks.train_to_lap import lap_ratio

    assert lap_ratio(5.5, (5.0, 5.0), 2) == 1.1
    assert lap_ratio(6.0, (6.0, 4.0), 2) == 1.2  # the mean of a 2-lap race's optimum is 5.0
    assert math.isnan(lap_ratio(float("nan"), (5.0, 5.0), 2)) and math.isnan(lap_ratio(5.0, None, 2))


def test_the_kept_policy_goes_under_the_storage_root_never_over_a_tracked_file(tmp_path, monkeypatch):
    from benchmarks.train_to_lap import output_path
    from tests.conftest import REPO_ROOT

    monkeypatch.setenv("RACING_STORAGE", str(tmp_path / "store"))
    default = output_path(None, None, "split_s", "race_4s", 3)
    assert default == tmp_path / "store/checkpoints/benchmarks/train_to_lap/split_s_race_4s-seed3.pt"
    assert output_path(None, str(tmp_path / "other"), "split_s", "race_4s", 0).is_relative_to(tmp_path / "other")
    assert output_path(tmp_path / "mine.pt", None, "split_s", "race_4s", 0) == tmp_path / "mine.pt"
    tracked = REPO_ROOT / "examples/policies/split_s_race_4s.pt"
    assert tracked.is_file()
    with pytest.raises(ValueError, match="git tracks this file"):
        output_path(tracked, None, "split_s", "race_4s", 0)


@pytest.mark.slow
def test_a_tiny_benchmark_run_writes_its_policy_under_the_storage_root(tmp_path):
    import hashlib
    import json
    import os
    import subprocess
    import sys

    from sim.track import load_track
    from tests.conftest import REPO_ROOT
    from tests.logged import TINY_TRACK

    kept = REPO_ROOT / "examples/policies/split_s_race_4s.pt"
    before = hashlib.sha256(kept.read_bytes()).hexdigest()
    args = [sys.executable, "-m", "benchmarks.train_to_lap", "--json", "--track", str(TINY_TRACK), "--budget-s", "0",
            "--eval-every", "1", "--holdout-starts", "1", "--threads", "1", "--max-steps", "1024",
            "--lap-target", "1.05", "--optimal-lap-s", "2.0", "--holdout-models", "realistic", "--holdout-delays-s", "0.06",
            "--set", "ppo.num_envs=64", "--set", "ppo.rollout_steps=8", "--set", "ppo.minibatches=2",
            "--set", "ppo.epochs=1", "--set", "ppo.compile_env=false", "--set", "eval.num_starts=2",
            "--set", "eval.max_time_s=0.5", "--set", "env.max_time_s=1.0"]
    done = subprocess.run(args, cwd=REPO_ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "RACING_STORAGE": str(tmp_path)})
    assert done.returncode == 0, done.stdout + done.stderr
    summary = json.loads(done.stdout.splitlines()[-1])
    evaluations = [json.loads(x) for x in done.stdout.splitlines()[:-1] if x.startswith('{"elapsed_s"')]
    assert evaluations and all(0.0 < e["train_updates_done_fraction"] <= 1.0 for e in evaluations), evaluations
    assert summary["checkpoint"] is not None and Path(summary["checkpoint"]).is_relative_to(tmp_path)
    assert Path(summary["checkpoint"]).is_file()
    assert hashlib.sha256(kept.read_bytes()).hexdigest() == before
    # the lap target and the extra holdouts: an untrained policy reaches neither 95 % nor the target
    assert summary["optimal_lap_s"] == 2.0 and summary["lap_target"] == 1.05 and summary["time_to_lap_target_s"] is None
    assert summary["time_to_95pct_s"] is None and summary["kept_mean_lap_time_s"] is None
    for prefix in ("holdout", "holdout_realistic", "holdout_delay_60ms"):
        assert 0.0 <= summary[f"{prefix}_success_rate"] <= 1.0 and 0.0 <= summary[f"{prefix}_crash_rate"] <= 1.0, summary
        # where the unfinished races ended: "<gate flown to> <reason>", one count per race
        gates = {gate.name for gate in load_track(TINY_TRACK).gates}
        ends = summary[f"{prefix}_ends"]
        assert sum(ends.values()) == round((1 - summary[f"{prefix}_success_rate"]) * 1), ends
        assert all(key.split(" ")[0] in gates and len(key.split(" ")) == 2 for key in ends), ends
    refused = subprocess.run([*args, "--out", str(kept)], cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert refused.returncode == 2 and "git tracks this file" in refused.stderr


@pytest.mark.slow  # two 2-lap races of split_s in the eager simulator
def test_holdout_of_flies_a_kept_policy_on_the_nominal_parameters_and_the_named_delays(capsys, tmp_path):
    import json

    from benchmarks.train_to_lap import main
    from tests.conftest import REPO_ROOT

    policy = REPO_ROOT / "examples" / "policies" / "split_s_race_4s.pt"
    assert main(["--holdout-of", str(policy), "--holdout-starts", "1", "--holdout-delays-s", "0.02",
                 "--optimal-lap-s", "5.0", "--lap-target", "1.05"]) == 0
    (line,) = [json.loads(x) for x in capsys.readouterr().out.splitlines() if x.startswith("{")]
    assert line["policy"] == str(policy) and line["track"] == "split_s" and line["holdout_starts"] == 1
    assert line["holdout_success_rate"] == 1.0 and 5.2 < line["holdout_mean_lap_time_s"] < 8.0  # the kept policy: ~5.6 s, the limit 5.23 s
    assert line["holdout_delay_20ms_success_rate"] == 1.0 and line["git_sha"]
    assert line["holdout_ends"] == {} and line["holdout_delay_20ms_ends"] == {}  # every race finished
    assert line["holdout_lap_ratio"] == pytest.approx(line["holdout_mean_lap_time_s"] / 5.0)
    assert main(["--holdout-of", str(tmp_path / "missing.pt")]) == 2
    assert "missing.pt" in capsys.readouterr().err


def test_a_candidate_for_the_kept_policy_is_flown_at_each_delay():
    from controllers.rl import checkpoint as ckpt
    from controllers.rl.config import EvalConfig, PPOConfig, TrainConfig, training_env
    from controllers.rl.evaluate import robust, success_by_delay
    from controllers.rl.policy import ActorCritic
    from sim.config import RacingConfig
    from sim.env import RacingEnv
    from tests.logged import TINY_TRACK

    env = RacingConfig.model_validate({**training_env().model_dump(), "track": str(TINY_TRACK), "max_time_s": 1.0,
                                       "randomize": {"delay_s": [0.02, 0.06]}})
    config = TrainConfig(env=env, ppo=PPOConfig(num_envs=8, compile_env=False),
                         eval=EvalConfig(num_starts=2, max_time_s=0.3))
    obs_dim = RacingEnv(config.env, num_envs=1, seed=0).reset().shape[-1]
    state = {"model": ActorCritic(obs_dim, config.policy).state_dict()}
    policy = ckpt.policy_of(state, config).deterministic()
    at = success_by_delay(policy, config, [0.02, 0.06])
    assert list(at) == ["20ms", "60ms"] and all(rate == 0.0 for rate in at.values()), at  # untrained: no race finished
    assert not robust(at) and robust({"20ms": 0.95, "60ms": 1.0}) and not robust({"20ms": 0.94})
    kept = config.model_copy(update={"eval": config.eval.model_copy(update={"kept_delays_s": [0.03]})})
    assert list(success_by_delay(policy, kept)) == ["30ms"]  # the config's delays by default


def test_the_budget_ends_the_run_inside_train_so_its_last_iteration_is_evaluated(capsys, tmp_path):
    """--budget-s is TrainConfig.wall_budget_s: the iteration past it is evaluated (a candidate for
    the kept policy) even between --eval-every evaluations."""
    import json

    from benchmarks.train_to_lap import main
    from tests.logged import TINY_TRACK

    assert main(["--track", str(TINY_TRACK), "--budget-s", "0.001", "--eval-every", "1000", "--holdout-starts", "0",
                 "--threads", "1", "--max-steps", "100000", "--out", str(tmp_path / "kept.pt"),
                 "--set", "ppo.num_envs=64", "--set", "ppo.rollout_steps=8", "--set", "ppo.minibatches=2",
                 "--set", "ppo.epochs=1", "--set", "ppo.compile_env=false", "--set", "eval.num_starts=2",
                 "--set", "eval.max_time_s=0.5", "--set", "env.max_time_s=1.0"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines() if x.startswith("{")]
    evaluations = [x for x in lines if "success_rate" in x and "elapsed_s" in x]
    assert len(evaluations) == 1 and evaluations[0]["env_steps"] == 64 * 8, lines  # one iteration, evaluated
    assert lines[-1]["env_steps"] == 64 * 8 and lines[-1]["checkpoint"] == str(tmp_path / "kept.pt")
    # the checkpoint names the code version the lines name (read once, as the run began)
    from controllers.rl import checkpoint as ckpt

    version = ckpt.load(tmp_path / "kept.pt")["code_version"]
    assert version["git_sha"] == lines[-1]["git_sha"] and version["git_dirty"] == lines[-1]["git_dirty"]
