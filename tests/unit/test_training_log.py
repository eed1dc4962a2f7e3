"""Training batches in MCAP: blocks per batch step, episode summaries, the logging policy, indexing."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader

from datasets import connect, run_query
from datasets.indexer import index
from datasets.reader import read_rollout
from datasets.training_log import TRAIN_TOPICS, TrainingLogger, TrainingLogPolicy
from datasets.writer import RolloutInfo, rollout_path


def _train(root, policy, steps=30, n=8):
    info = RolloutInfo("exp-train", "trial-0", "worker-0", kind="train", controller="ppo", pilot="ppo-trial-0",
                       pilot_kind="policy", track="split_s", drone="race_4s", seed=0)
    rng = np.random.default_rng(0)
    with TrainingLogger(rollout_path(root, "exp-train", "trial-0", "worker-0"), info, policy=policy) as log:
        written = 0
        for step in range(steps):
            arrays = {"p_world_m": rng.normal(size=(n, 3)).astype(np.float32), "action": rng.uniform(-1, 1, (n, 4)).astype(np.float32),
                      "reward": rng.normal(size=n).astype(np.float32), "done": np.zeros(n, dtype=bool)}
            written += log.log_batch(step, arrays)
            if step % 10 == 9:
                log.log_episodes(step, np.array([0, 1]), np.array([5.0, -3.0]), np.array([500, 120]), ["finished", "crash"],
                                 ["", "gate_frame"], np.array([14, 3]), [[5.1, 4.9], []], np.array([20.0, 9.0]))
    return written


def _messages(path, topic):
    with path.open("rb") as f:
        return [m for _, _, m in make_reader(f).iter_messages(topics=[topic])]


@pytest.mark.parametrize(("policy", "expected"), [
    (TrainingLogPolicy(), 30), (TrainingLogPolicy(blocks="every_k", every_k=10), 3), (TrainingLogPolicy(blocks="none"), 0)])
def test_logging_policy_and_block_round_trip(tmp_path, policy, expected):
    assert _train(tmp_path, policy) == expected
    path = rollout_path(tmp_path, "exp-train", "trial-0", "worker-0")
    blocks = _messages(path, TRAIN_TOPICS["block"])
    assert len(blocks) == expected
    if blocks:
        from datasets.schemas import ArrayBlock

        block = ArrayBlock.FromString(blocks[0].data)
        arrays = {a.name: np.frombuffer(a.data, dtype=a.dtype).reshape(a.shape) for a in block.arrays}
        assert arrays["p_world_m"].shape == (8, 3) and arrays["action"].dtype == np.float32 and block.num_envs == 8
    data = read_rollout(path)
    assert data.complete and len(data.episodes) == 6
    assert data.episodes[0]["lap_times_s"] == pytest.approx([5.1, 4.9])


def test_episode_summaries_never_share_a_chunk_with_blocks(tmp_path):
    _train(tmp_path, TrainingLogPolicy(flush_every_s=1e-9))
    path = rollout_path(tmp_path, "exp-train", "trial-0", "worker-0")
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.id: c.topic for c in summary.channels.values()}
    for chunk in summary.chunk_indexes:
        chunk_topics = {topics[cid] for cid in chunk.message_index_offsets}
        assert len(chunk_topics) == 1, chunk_topics


def test_training_episodes_become_rollouts_and_laps(tmp_path):
    _train(tmp_path, TrainingLogPolicy(blocks="every_k"))
    index(tmp_path)
    con = connect(tmp_path)
    rollouts = run_query(con, "SELECT kind, outcome, crash_reason, pilot_kind FROM rollouts ORDER BY rollout_id").to_pylist()
    assert len(rollouts) == 6 and {r["kind"] for r in rollouts} == {"train"}
    assert [r["outcome"] for r in rollouts].count("crash") == 3
    laps = run_query(con, "SELECT lap_time_s FROM lap_times ORDER BY lap_time_s").to_pylist()
    assert [r["lap_time_s"] for r in laps] == pytest.approx([4.9, 4.9, 4.9, 5.1, 5.1, 5.1])
    assert run_query(con, "SELECT count(*) AS n FROM telemetry").to_pylist() == [{"n": 0}]


@pytest.mark.parametrize(("outcomes", "reasons"), [
    (["finished", "timeout", "crash"], ["", "", "ground"]),  # as the training worker writes them now
    (["success", "timeout", "crash"], ["none", "none", "ground"]),  # files written before the fix
])
def test_training_outcomes_index_as_the_contract_says(tmp_path, outcomes, reasons):
    info = RolloutInfo("exp-train", "trial-0", "worker-0", kind="train", controller="ppo", pilot="ppo",
                       pilot_kind="policy", track="split_s", drone="race_4s", seed=0)
    with TrainingLogger(rollout_path(tmp_path, "exp-train", "trial-0", "worker-0"), info,
                        policy=TrainingLogPolicy(blocks="none")) as log:
        log.log_episodes(0, np.arange(3), np.zeros(3), np.full(3, 10), outcomes, reasons, np.array([14, 2, 1]),
                         [[5.0], [], []], np.full(3, 10.0))
    index(tmp_path)
    rows = run_query(connect(tmp_path), "SELECT outcome, success, crash_reason FROM rollouts ORDER BY rollout_id").to_pylist()
    assert rows == [{"outcome": "finished", "success": True, "crash_reason": None},
                    {"outcome": "timeout", "success": False, "crash_reason": None},
                    {"outcome": "crash", "success": False, "crash_reason": "ground"}]
