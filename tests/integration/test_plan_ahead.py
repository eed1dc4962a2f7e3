"""The plan-ahead step of an evaluation with mpc controllers, on an embedded local Ray."""

from __future__ import annotations

import pytest

from tests.integration.test_submit import submit

pytestmark = [pytest.mark.ray, pytest.mark.slow]

SPEC = """\
experiment: plan-first
track: tests/data/tiny_loop.yaml
jobs:
  - kind: evaluate
    name: oc
    controllers:
      - {name: tt, type: mpc, params: {planner: {gate_margin_m: 1.0}}}
      - {name: baseline, type: baseline}
    initial_states: {count: 2, seed: 7}
    laps: 1
    max_time_s: 5
    rollouts_per_task: 2
"""


def test_a_reference_that_cannot_be_planned_fails_the_job_before_any_task(tmp_path):
    """A gate margin that leaves the drone no room: the planner refuses at once (no solve), in the
    job's plan-ahead Ray task, and no evaluation task of the job runs (not even the baseline's)."""
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC)
    storage = tmp_path / "storage"
    done = submit([str(spec), "--storage", str(storage)])
    out = done.stdout + done.stderr
    assert done.returncode == 1, out
    assert "the plan-ahead step failed" in out and "controller 'tt'" in out and "no room" in out, out
    assert not (storage / "logs").exists() or not any((storage / "logs").rglob("*.mcap"))
    (experiment,) = (storage / "experiments").iterdir()
    assert not any((experiment / "done").glob("*.json")) if (experiment / "done").exists() else True
