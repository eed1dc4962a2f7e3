"""The training worker without Ray: batches in MCAP, checkpoints on disk, resume from its own checkpoint."""

from __future__ import annotations

from controllers.rl import checkpoint as ckpt
from datasets.indexer import index
from datasets.reader import read_rollout
from tests.unit.test_rl import tiny_config
from workers.train import TrainOutputs, latest_checkpoint, run_training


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
    assert {e["outcome"] for e in data.episodes} <= {"success", "crash", "timeout"}

    index(tmp_path)  # training episodes become rollouts rows
    import duckdb

    rows = duckdb.sql(f"SELECT count(*) FROM read_parquet('{tmp_path}/index/rollouts/**/*.parquet')").fetchall()[0][0]
    assert rows == finished


def test_a_restarted_run_resumes_from_its_own_checkpoint(tmp_path):
    outputs = TrainOutputs(tmp_path, "exp-train", "trial-1", checkpoint_every=1)
    first = tiny_config(total_env_steps=64 * 8 * 2)
    run_training(first, outputs, log=False)
    resumed = run_training(tiny_config(), outputs, log=False)  # a larger budget: continues at iteration 3
    assert [r.iteration for r in resumed.reports] == [3]
