"""``python -m platform.ingest`` from the repository root: a batch of real PX4 logs and a bad file."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO_ROOT

ULOGS = REPO_ROOT / "examples" / "logs" / "px4-ulog"  # PX4's sample logs (BSD-3)


def test_a_batch_of_real_logs_and_a_bad_one(tmp_path):
    bad = tmp_path / "broken.ulg"
    bad.write_bytes(b"ULog\x01\x12\x35" + b"\x00" * 64)  # a ULog magic and nothing behind it
    logs = sorted(ULOGS.glob("*.ulg"))
    root = tmp_path / "store"

    def ingest(*files):
        return subprocess.run([sys.executable, "-m", "platform.ingest", *map(str, files), "--format", "ulog",
                               "--pilot", "px4", "--storage", str(root)], capture_output=True, text=True, cwd=REPO_ROOT,
                              check=False, timeout=300)

    done = ingest(*logs, bad)
    assert done.returncode == 2, done.stderr
    assert f"imported {len(logs)} file(s), refused 1" in done.stdout
    assert f"refused: {bad}:" in done.stderr
    for log in logs:
        assert f"{log}: " in done.stdout
    query = subprocess.run([sys.executable, "-m", "platform.query", "--storage", str(root), "--format", "csv",
                            "SELECT count(*) AS n, count(DISTINCT rollout_id) AS r FROM rollouts WHERE kind = 'import'"],
                           capture_output=True, text=True, cwd=REPO_ROOT, check=False, timeout=120)
    assert query.returncode == 0 and query.stdout.splitlines()[1] == f"{len(logs)},{len(logs)}"
    again = ingest(logs[0])  # idempotent from the command line too
    assert again.returncode == 0 and "replaced the earlier import" in again.stdout
