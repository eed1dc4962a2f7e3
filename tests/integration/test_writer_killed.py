"""A writer process killed with SIGKILL mid-rollout keeps everything up to its last flush, in its
temporary file (rollout files get their name only when closed, so the index never holds half a
rollout that a retry rewrites)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from datasets import connect, run_query
from datasets.indexer import index
from datasets.reader import read_rollout
from tests.conftest import REPO_ROOT

SCRIPT = """
import sys
from pathlib import Path
from tests.logged import fly_logged
fly_logged(Path(sys.argv[1]), "exp-kill", "run", n=2, laps=50, max_time_s=600.0)
"""


@pytest.mark.slow
def test_sigkill_keeps_every_flushed_second(tmp_path):
    process = subprocess.Popen([sys.executable, "-c", SCRIPT, str(tmp_path)], cwd=REPO_ROOT)
    run_dir = tmp_path / "logs/exp-kill/run"
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline:
            parts = sorted(run_dir.glob(".r000.mcap.*.part"))
            if parts and parts[0].stat().st_size > 200_000:  # several seconds of flight flushed
                path = parts[0]
                break
            time.sleep(0.2)
        else:
            pytest.fail("the writer never got going")
    finally:
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
    assert process.returncode == -signal.SIGKILL
    data = read_rollout(path)
    assert not data.complete
    steps = data.telemetry["step"]
    assert len(steps) >= 300 and len(steps) % 100 == 0  # whole flushed seconds
    assert np.array_equal(steps, np.arange(len(steps)))
    assert data.metadata["experiment_id"] == "exp-kill"
    assert not list(run_dir.glob("*.mcap"))
    report = index(tmp_path)  # the unfinished files are not rollouts yet
    assert report.rollouts == 0 and report.errors == 0
    assert run_query(connect(tmp_path), "SELECT count(*) AS n FROM rollouts").to_pylist() == [{"n": 0}]
    path.rename(run_dir / "r000.mcap")  # recovering one by hand: it indexes as incomplete
    index(tmp_path)
    rows = run_query(connect(tmp_path), "SELECT outcome, complete_file, n_telemetry_rows FROM rollouts").to_pylist()
    assert len(rows) == 1 and rows[0]["outcome"] == "incomplete" and not rows[0]["complete_file"]
    assert rows[0]["n_telemetry_rows"] >= 300
