"""platform.submit on an embedded local Ray: a killed worker, a killed driver, ASHA, a time budget, both
models. (The whole small experiment end to end, every job kind, runs on an object store:
tests/integration/test_object_storage.py.)"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT
from tests.processes import descendants, kill, titled, wait_gone

pytestmark = [pytest.mark.ray, pytest.mark.slow, pytest.mark.independent]

SPEC = """\
experiment: small
track: tests/data/tiny_loop.yaml
jobs:
  - kind: train
    name: ppo
    total_steps: {steps}
    config:
      ppo: {{num_envs: 64, rollout_steps: 16, minibatches: 2, compile_env: false}}
      eval: {{every_iterations: 2, num_starts: 4, max_time_s: 2.0}}
      env: {{max_time_s: 0.5}}
    checkpoint_every: 1
    resources: {{cpus: 1}}
    sweep:
      parameters:
        reward.bodyrate_coef: {{values: [0.005, 0.01]}}
      metric: {{name: eval_mean_gates_passed}}
  - kind: evaluate
    name: table
    controllers:
      - {{name: ppo-best, policy: {{from_job: ppo}}}}
      - {{name: baseline, type: baseline}}
    initial_states: {{count: {count}, seed: 7}}
    laps: 1
    max_time_s: {max_time}
    rollouts_per_task: {per_task}
  - kind: flight
    name: session
    controller: {{name: baseline, type: baseline}}
    laps: 1
    safety: {{max_time_s: 2}}
"""

EVAL_SPEC = """\
experiment: small
track: tests/data/tiny_loop.yaml
jobs:
  - kind: evaluate
    name: table
    controllers:
      - {name: baseline, type: baseline}
    initial_states: {count: 6, seed: 7}
    laps: 1
    max_time_s: 12
    rollouts_per_task: 3
"""


def submit(args: list[str], **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "platform.submit", *args], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=600, **kwargs)


def query(storage: Path, sql: str) -> list[dict]:
    out = subprocess.run([sys.executable, "-m", "platform.query", "--storage", str(storage), "--format", "jsonl", sql],
                         cwd=REPO_ROOT, capture_output=True, text=True, timeout=120, check=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.strip()]


def experiment_id(storage: Path) -> str:
    (exp,) = [p.name for p in (storage / "experiments").iterdir()]
    return exp


def _wait_for(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.2)
    return False


def test_a_killed_worker_leaves_every_rollout_once(tmp_path):
    """SIGKILL the worker of an evaluation task mid-flight: Ray retries it; the index holds each rollout once."""
    spec = tmp_path / "spec.yaml"
    spec.write_text(EVAL_SPEC)  # the evaluation alone: what is tested is the retried task, not the training
    storage = tmp_path / "storage"
    proc = subprocess.Popen([sys.executable, "-m", "platform.submit", str(spec), "--storage", str(storage)],
                            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        logs = storage / "logs"
        assert _wait_for(lambda: any(logs.glob("*/table-baseline-*/.*.part")), 300), "no evaluation started"  # being written
        # only this test's workers: the evaluation workers below the driver it started (never by name machine-wide)
        workers: list = []

        def running() -> bool:
            workers[:] = titled(descendants(proc.pid), "ray::run_eval_task")
            return bool(workers)

        assert _wait_for(running, 120), "no evaluation worker to kill"
        kill(workers)
        out, _ = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 0, out
    exp = experiment_id(storage)
    rows = query(storage, f"SELECT controller, count(*) AS n, count(DISTINCT rollout_id || run_id) AS ids "
                          f"FROM rollouts WHERE experiment_id = '{exp}' AND kind = 'evaluate' GROUP BY ALL")
    assert {r["controller"]: (r["n"], r["ids"]) for r in rows} == {"baseline": (6, 6)}


def test_a_killed_driver_resumes_without_losing_or_repeating_trials(tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.format(steps=64 * 16 * 8, count=3, max_time=5, per_task=3).split("  - kind: evaluate")[0]
                    .replace("values: [0.005, 0.01]", "values: [0.005, 0.01, 0.02]"))
    storage = tmp_path / "storage"
    proc = subprocess.Popen([sys.executable, "-m", "platform.submit", str(spec), "--storage", str(storage)],
                            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    checkpoints = storage / "checkpoints"
    try:
        assert _wait_for(lambda: any(checkpoints.glob("*/*/checkpoint.pt")), 300), "no checkpoint written"
        time.sleep(1.0)
        started = descendants(proc.pid)  # the Ray this driver started: gone with it, or killed below
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its process group
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    kill(wait_gone(started, timeout_s=10))  # any of them that left the group, by PID (other users' Rays share the machine)
    exp = experiment_id(storage)
    before = {p.parent.name: p.stat().st_mtime for p in checkpoints.glob(f"{exp}/*/result.json")}
    iterations = {}
    for path in checkpoints.glob(f"{exp}/*/checkpoint.pt"):
        import torch

        iterations[path.parent.name] = torch.load(path, weights_only=True)["iteration"]
    resumed = submit([str(spec), "--storage", str(storage), "--resume", exp])
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    results = {p.parent.name: json.loads(p.read_text()) for p in checkpoints.glob(f"{exp}/*/result.json")}
    assert sorted(results) == ["ppo-000", "ppo-001", "ppo-002"]
    for trial, mtime in before.items():  # finished before the kill: not run again
        assert (checkpoints / exp / trial / "result.json").stat().st_mtime == mtime
    for r in results.values():
        assert r["metrics"]["env_steps"] == 64 * 16 * 8
    # a trial interrupted mid-way resumed from its checkpoint: its log of the resumed part starts later
    interrupted = [t for t in iterations if t not in before]
    assert interrupted, f"the kill interrupted no trial (checkpoints {iterations}, finished {sorted(before)})"
    for trial in interrupted:
        resumed_logs = sorted((storage / "logs" / exp / trial).glob("train-*.mcap"))
        assert resumed_logs, f"{trial} did not resume from its checkpoint"


def test_asha_stops_the_worse_trials_early(tmp_path):
    spec = tmp_path / "asha.yaml"
    spec.write_text(SPEC.format(steps=64 * 16 * 4, count=1, max_time=5, per_task=3).split("  - kind: evaluate")[0]
                    .replace("values: [0.005, 0.01]", "values: [0.0, 0.01, 0.1, 1.0]")
                    .replace("metric: {name: eval_mean_gates_passed}",
                             "metric: {name: reward_per_step, goal: maximize}\n"
                             "      early_stop: {kind: asha, grace_iterations: 1, reduction_factor: 2}")
                    .replace("eval: {every_iterations: 2,", "eval: {every_iterations: 100,"))
    storage = tmp_path / "storage"
    done = submit([str(spec), "--storage", str(storage)])
    assert done.returncode == 0, done.stdout + done.stderr
    exp = experiment_id(storage)
    results = [json.loads(p.read_text()) for p in (storage / "experiments" / exp / "done").glob("*.json")]
    assert len(results) == 4
    stopped = [r for r in results if r.get("stopped")]
    finished = [r for r in results if not r.get("stopped")]
    assert stopped and finished  # some trials cut at a rung, at least one ran its whole budget
    assert all(r["metrics"]["env_steps"] < 64 * 16 * 4 for r in stopped)


def test_a_sweep_time_budget_stops_the_trials_and_keeps_their_checkpoints(tmp_path):
    spec = tmp_path / "budget.yaml"
    spec.write_text(SPEC.format(steps=64 * 16 * 100_000, count=1, max_time=5, per_task=3).split("  - kind: evaluate")[0]
                    .replace("      metric: {name: eval_mean_gates_passed}",
                             "      metric: {name: eval_mean_gates_passed}\n      budget: {time_s: 20}"))
    storage = tmp_path / "storage"
    started = time.monotonic()
    done = submit([str(spec), "--storage", str(storage)])
    assert done.returncode == 0, done.stdout + done.stderr
    assert time.monotonic() - started < 240  # the trials would run for hours without the budget
    exp = experiment_id(storage)
    results = [json.loads(p.read_text()) for p in (storage / "experiments" / exp / "done").glob("*.json")]
    # both trials, unless the host was so slow that one had not reported when the budget ran out: the
    # budget is the user's, so that is said (and --resume runs it), not an error
    unrun = {"ppo-000", "ppo-001"} - {r["trial_id"] for r in results}
    assert len(results) >= 1 and all(r["stopped"] for r in results), results
    said = next((line for line in done.stdout.splitlines() if "time budget (20 s) ran out before" in line), "")
    assert all(t in said for t in unrun) and bool(said) == bool(unrun), done.stdout
    for r in results:
        assert 0 < r["metrics"]["env_steps"] < 64 * 16 * 100_000
        assert Path(r["checkpoint"]).exists()


REALISTIC_SPEC = """\
experiment: models
track: tests/data/tiny_loop.yaml
jobs:
  - kind: evaluate
    name: table
    controllers:
      - {name: baseline, type: baseline}
    models: [nominal, realistic]
    initial_states: {count: 2, seed: 7}
    laps: 1
    max_time_s: 12
    rollouts_per_task: 2
"""


def test_an_evaluation_over_both_models_fills_the_battery_views_for_the_realistic_model_only(tmp_path):
    spec = tmp_path / "models.yaml"
    spec.write_text(REALISTIC_SPEC)
    storage = tmp_path / "storage"
    done = submit([str(spec), "--storage", str(storage)])
    assert done.returncode == 0, done.stdout + done.stderr
    drops = query(storage, "SELECT model, count(*) AS laps, min(min_voltage_v) AS low_v, min(voltage_drop_v) AS drop_v "
                           "FROM voltage_drops GROUP BY model")
    assert [r["model"] for r in drops] == ["realistic"] and drops[0]["laps"] == 2  # nominal laps: NULL voltage
    assert 10.0 < drops[0]["low_v"] < 17.0 and drops[0]["drop_v"] > 0.1  # a 4S pack sags under the lap's load
    saturation = query(storage, "SELECT model, count(*) AS laps, count(throttle_saturation_frac) AS known "
                                "FROM throttle_saturation GROUP BY model ORDER BY model")
    assert saturation == [{"model": "nominal", "laps": 2, "known": 2}, {"model": "realistic", "laps": 2, "known": 2}]
    laps = query(storage, "SELECT model, count(*) AS n FROM lap_times GROUP BY model ORDER BY model")
    assert laps == [{"model": "nominal", "n": 2}, {"model": "realistic", "n": 2}]  # both models fly the lap
