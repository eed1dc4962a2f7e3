"""``python -m platform.race`` from the repository root, as a user runs it."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT


def _run(*args):
    return subprocess.run([sys.executable, "-m", "platform.race", *args], capture_output=True, text=True, cwd=REPO_ROOT,
                          check=False, timeout=300)


@pytest.mark.slow
def test_race_cli_flies_and_prints_a_summary():
    done = _run("--races", "2", "--laps", "1")
    assert done.returncode == 0, done.stderr
    assert "finished 2/2" in done.stdout
    assert "lap time" in done.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--track", "nope"], "known tracks: marv_like, split_s"), (["--races", "0"], "--races must be at least 1"),
     (["--drone", "x.yaml"], "drone file not found")],
)
def test_race_cli_bad_input_exits_2(args, message):
    done = _run(*args)
    assert done.returncode == 2
    assert message in done.stdout + done.stderr
