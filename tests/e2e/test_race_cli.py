"""``python -m platform.race`` from the repository root, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT

pytestmark = pytest.mark.independent


def _run(*args):
    return subprocess.run([sys.executable, "-m", "platform.race", *args], capture_output=True, text=True, cwd=REPO_ROOT,
                          check=False, timeout=300)


@pytest.mark.slow
def test_race_cli_flies_logs_and_indexes(tmp_path):
    done = _run("--races", "2", "--laps", "1", "--storage", str(tmp_path), "--experiment", "demo")
    assert done.returncode == 0, done.stderr
    assert "finished 2/2" in done.stdout
    assert "lap time" in done.stdout
    assert sorted(p.name for p in (tmp_path / "logs/demo/baseline-split_s").iterdir()) == ["race000.mcap", "race001.mcap"]
    query = subprocess.run([sys.executable, "-m", "platform.query", "--storage", str(tmp_path), "--format", "json",
                            "SELECT count(*) AS n FROM lap_times WHERE experiment_id = 'demo'"],
                           capture_output=True, text=True, cwd=REPO_ROOT, check=True)
    assert json.loads(query.stdout) == [{"n": 2}]  # --format json: one array



@pytest.mark.parametrize(
    ("args", "message"),
    [(["--track", "nope"], "known tracks: marv_like, split_s"), (["--races", "0"], "--races must be at least 1"),
     (["--drone", "x.yaml"], "drone file not found")],
)
def test_race_cli_bad_input_exits_2(args, message):
    done = _run(*args)
    assert done.returncode == 2
    assert message in done.stdout + done.stderr
