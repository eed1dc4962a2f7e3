"""The benchmark script runs and prints the JSON lines BENCHMARKS.md is built from (no timing checks)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT

pytestmark = pytest.mark.independent


def test_sim_throughput_prints_json_lines():
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.sim_throughput", "--json", "--num-envs", "1", "64", "--modes", "eager",
         "--scopes", "physics", "env", "--seconds", "0.05"],
        capture_output=True, text=True, cwd=REPO_ROOT, check=False, timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    rows = [json.loads(line) for line in done.stdout.splitlines()]
    assert [(r["num_envs"], r["scope"]) for r in rows] == [(1, "physics"), (64, "physics"), (1, "env"), (64, "env")]
    for row in rows:
        assert row["model"] == "nominal" and row["env_steps_per_s"] > 0 and row["peak_rss_mb"] > 0
        assert row["git_sha"] and row["cpu_cores"] >= 1 and "cpu_model" in row and "git_dirty" in row  # provenance


def test_logging_benchmark_quick_run_prints_every_measurement():
    done = subprocess.run([sys.executable, "-m", "benchmarks.logging", "--json", "--quick"], capture_output=True, text=True,
                          cwd=REPO_ROOT, check=False, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    rows = [json.loads(line) for line in done.stdout.splitlines()]
    assert [r["benchmark"] for r in rows] == ["eval_logging", "training_blocks", "indexing", "lap_times_view",
                                               "lap_times_view", "lap_times_view", "per_lap_aggregate"]
    assert rows[0]["logged_over_unlogged"] > 0 and rows[2]["telemetry_rows"] > 0
