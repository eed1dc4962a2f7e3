"""The training worker without Ray: batches in MCAP, checkpoints on disk, resume from its own checkpoint."""

from __future__ import annotations

from controllers.rl import checkpoint as ckpt
from datasets.indexer import index
from datasets.reader import read_rollout
from tests.unit.test_rl import tiny_config
from workers.train import TrainOutputs, best_policy, eval_score, latest_checkpoint, run_training


def test_run_training_logs_batches_and_episodes_and_checkpoints(tmp_path):
    config = tiny_config(**{"env.max_time_s": 0.1})  # 10-step episodes: some end in every iteration
    outputs = TrainOutputs(tmp_path, "exp-train", "trial-0", checkpoint_every=2)
    reported = []
    result = run_training(config, outputs, report=lambda metrics, path: reported.append((metrics, path)))
    assert [m["iteration"] for m, _ in reported] == [1, 2, 3]
    assert [p is not None for _, p in reported] == [False, True, True]  # every 2nd and the last
    assert latest_checkpoint(outputs) == outputs.checkpoint_dir / ckpt.FILE_NAME
    assert ckpt.load(latest_checkpoint(outputs))["iteration"] == 3

    data = read_rollout(outputs.log_path, telemetry=False)
    assert data.complete and data.metadata["kind"] == "train" and data.metadata["run_id"] == "trial-0"
    assert "/train/block" in data.topics
    finished = sum(r.episodes for r in result.reports)
    assert finished > 0 and len(data.episodes) == finished
    assert {e["outcome"] for e in data.episodes} <= {"finished", "crash", "timeout"}
    assert all((e["crash_reason"] != "") == (e["outcome"] == "crash") for e in data.episodes)

    index(tmp_path)  # training episodes become rollouts rows
    import duckdb

    rows = duckdb.sql(f"SELECT count(*), count(*) FILTER (success), count(*) FILTER (crash_reason = 'none') "
                      f"FROM read_parquet('{tmp_path}/index/rollouts/**/*.parquet')").fetchall()[0]
    assert rows == (finished, sum(e["outcome"] == "finished" for e in data.episodes), 0)


def test_a_restarted_run_resumes_from_its_own_checkpoint(tmp_path):
    outputs = TrainOutputs(tmp_path, "exp-train", "trial-1", checkpoint_every=1)
    first = tiny_config(total_env_steps=64 * 8 * 2)
    run_training(first, outputs, log=False)
    resumed = run_training(tiny_config(), outputs, log=False)  # a larger budget: continues at iteration 3
    assert [r.iteration for r in resumed.reports] == [3]


def test_a_run_its_wall_budget_ends_keeps_its_last_checkpoint_and_says_it_is_final(tmp_path):
    """TrainConfig.wall_budget_s in the worker: the iteration past the budget is the last one, it is
    checkpointed (whatever checkpoint_every says) and reported as final_iteration (what the Tune
    trial holds back until its result file exists)."""
    outputs = TrainOutputs(tmp_path, "exp-train", "trial-4", checkpoint_every=5)
    reported = []
    result = run_training(tiny_config(total_env_steps=64 * 8 * 50, wall_budget_s=1e-6), outputs, log=False,
                          report=lambda metrics, path: reported.append((metrics, path)))
    assert [r.iteration for r in result.reports] == [1]
    ((metrics, path),) = reported
    assert metrics["final_iteration"] is True and metrics["eval_success_rate"] >= 0.0
    assert path is not None and ckpt.load(latest_checkpoint(outputs))["iteration"] == 1


def test_best_policy_keeps_the_best_evaluation_across_a_resume(tmp_path):
    outputs = TrainOutputs(tmp_path, "exp-train", "trial-2", checkpoint_every=1)
    reported = []

    def report(metrics, path):
        reported.append(metrics)

    run_training(tiny_config(**{"eval.every_iterations": 1, "total_env_steps": 64 * 8 * 2}), outputs, report=report, log=False)
    run_training(tiny_config(**{"eval.every_iterations": 1, "total_env_steps": 64 * 8 * 4}), outputs, report=report, log=False)
    assert [m["iteration"] for m in reported] == [1, 2, 3, 4]
    evals = [{k.removeprefix("eval_"): v for k, v in m.items() if k.startswith("eval_")} for m in reported]
    scores = [eval_score(e) for e in evals]
    expected = scores.index(max(scores))  # the first of the best: a tie does not replace it
    best = ckpt.load(best_policy(outputs))
    assert best["iteration"] == expected + 1 and best["resumable"] is False
    assert best["eval"]["success_rate"] == evals[expected]["success_rate"]
    assert reported[-1]["best_eval_mean_gates_passed"] == evals[expected]["mean_gates_passed"]
    model, _ = ckpt.load_policy(best_policy(outputs))  # a policy-only checkpoint any controller loads
    assert model.obs_dim > 0


def test_eval_score_orders_success_then_gates_then_lap_time():
    def score(success, gates, lap):
        return eval_score({"success_rate": success, "mean_gates_passed": gates, "mean_lap_time_s": lap})

    assert score(0.9, 3, 10.0) > score(0.8, 14, 9.0)
    assert score(0.0, 4, float("nan")) > score(0.0, 3, float("nan"))
    assert score(1.0, 14, 9.5) > score(1.0, 14, 9.7) > score(1.0, 14, float("nan"))


def test_a_better_evaluation_is_kept_only_if_it_passes_at_the_kept_delays():
    from workers.train import keep_as_best

    def ev(success, lap):
        return {"success_rate": success, "mean_gates_passed": 14 * success, "mean_lap_time_s": lap}

    asked = []

    def at(rates):
        def fly():
            asked.append(rates)
            return rates
        return fly

    assert keep_as_best(ev(0.5, 9.0), None, at({"20ms": 0.0})) == ev(0.5, 9.0) and asked == []  # below 95 %: not asked
    assert keep_as_best(ev(0.4, 9.0), ev(0.5, 9.0), at({"20ms": 1.0})) is None and asked == []  # not better: not asked
    assert keep_as_best(ev(1.0, 6.0), ev(0.5, 9.0), at({"20ms": 1.0, "60ms": 0.9})) is None  # fails at 60 ms
    kept = keep_as_best(ev(1.0, 6.0), ev(0.5, 9.0), at({"20ms": 1.0, "60ms": 0.95}))
    assert kept == {**ev(1.0, 6.0), "success_20ms": 1.0, "success_60ms": 0.95}
    assert keep_as_best(ev(1.0, 5.9), kept, at({"20ms": 0.0})) is None  # faster, but crashes at 20 ms
    assert keep_as_best(ev(1.0, 5.9), kept, None) == ev(1.0, 5.9)  # no kept delays: the evaluation decides
    assert len(asked) == 3


def test_run_training_with_kept_delays_reports_what_it_rejected(tmp_path):
    outputs = TrainOutputs(tmp_path, "exp-train", "trial-3", checkpoint_every=1)
    reported = []
    config = tiny_config(**{"eval.every_iterations": 1, "eval.kept_delays_s": [0.02, 0.06], "total_env_steps": 64 * 8 * 2})
    run_training(config, outputs, report=lambda metrics, path: reported.append(metrics), log=False)
    assert [m["best_rejected_at_kept_delays"] for m in reported] == [0, 0]  # an untrained policy passes nothing
    assert best_policy(outputs) is not None  # the most successful so far, unchecked below 95 %
