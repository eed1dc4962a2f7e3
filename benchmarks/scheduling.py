"""Scheduling overhead of the platform: ``python -m benchmarks.scheduling --json``.

One JSON object per line:

- ``evaluation``: N evaluation rollouts (baseline pilot, tiny loop, 1 lap, fully logged and
  indexed) through the platform (plan -> Ray tasks on an embedded cluster) against the same
  rollouts, chunked the same way, in one plain process with one thread. ``efficiency`` =
  plain_s / (cpus x platform_s): 1.0 means every CPU of the cluster did useful work all the time.
- ``tune``: Tune's fixed cost per sweep and per trial, from sweeps of 1 and of K trivial trials
  (one PPO iteration of 16 envs each) run one at a time.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from benchmarks.context import emit

TINY = str(Path(__file__).resolve().parents[1] / "tests" / "data" / "tiny_loop.yaml")


def _spec(rollouts: int, per_task: int) -> dict:
    return {"experiment": "bench", "track": TINY, "jobs": [{
        "kind": "evaluate", "name": "mc", "controllers": [{"name": "baseline", "type": "baseline"}],
        "initial_states": {"count": rollouts, "seed": 1, "noise_m": 0.3}, "laps": 1, "max_time_s": 20.0,
        "rollouts_per_task": per_task}]}


def evaluation(rollouts: int, per_task: int) -> dict:
    import ray

    from platform.plan import make_plan
    from platform.runner import Progress, RunSettings, run_evaluation_job, start_ray
    from platform.spec import Spec
    from workers.evaluate import run_eval_task

    spec = Spec.model_validate(_spec(rollouts, per_task))
    plan = make_plan(spec, "bench-plain")
    work = Path(tempfile.mkdtemp(prefix="bench-sched-"))
    try:
        t0 = time.perf_counter()
        for task in plan.evaluations:  # the plain process: the same tasks one after the other, 1 thread
            run_eval_task(dict(task.__dict__), str(work / "plain"), "bench-plain", {}, threads=1)
        plain_s = time.perf_counter() - t0

        settings = RunSettings(root=work / "platform")
        t0 = time.perf_counter()
        resources = start_ray(settings)
        started_s = time.perf_counter() - t0
        cpus = int(resources.get("CPU", 1))
        plan = make_plan(spec, "bench-platform")
        t1 = time.perf_counter()
        summaries = run_evaluation_job(plan, spec, spec.jobs[0], settings, Progress())
        platform_s = time.perf_counter() - t1
        ray.shutdown()
        assert sum(s["n"] for s in summaries) == rollouts
        return {"benchmark": "evaluation", "rollouts": rollouts, "rollouts_per_task": per_task, "tasks": len(plan.evaluations),
                "cpus": cpus, "plain_s": round(plain_s, 2), "platform_s": round(platform_s, 2),
                "ray_start_s": round(started_s, 2), "efficiency": round(plain_s / (cpus * platform_s), 3),
                "efficiency_with_start": round(plain_s / (cpus * (platform_s + started_s)), 3)}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def tune_costs(trials: int) -> dict:
    import ray

    from platform.plan import make_plan
    from platform.runner import Progress, RunSettings, run_training_job, start_ray
    from platform.spec import Spec

    work = Path(tempfile.mkdtemp(prefix="bench-tune-"))
    try:
        settings = RunSettings(root=work)
        start_ray(settings)
        timings = {}
        for k in (1, trials):
            spec = Spec.model_validate({"experiment": f"tune{k}", "track": TINY, "jobs": [{
                "kind": "train", "name": "t", "total_steps": 16 * 4, "seeds": list(range(k)),
                "config": {"ppo": {"num_envs": 16, "rollout_steps": 4, "minibatches": 1, "compile_env": False},
                           "eval": {"every_iterations": 1000, "num_starts": 1, "max_time_s": 0.1},
                           "logging": {"blocks": "none"}},
                "resources": {"cpus": 2}}]})  # 2 CPUs: trials run one at a time
            plan = make_plan(spec, f"tune{k}")
            t0 = time.perf_counter()
            run_training_job(plan, spec.jobs[0], settings, Progress())
            timings[k] = time.perf_counter() - t0
        ray.shutdown()
        per_trial = (timings[trials] - timings[1]) / (trials - 1)
        return {"benchmark": "tune", "trials": trials, "sweep_1_trial_s": round(timings[1], 2),
                f"sweep_{trials}_trials_s": round(timings[trials], 2), "per_trial_s": round(per_trial, 2),
                "fixed_per_sweep_s": round(timings[1] - per_trial, 2)}
    finally:
        shutil.rmtree(work, ignore_errors=True)


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """Everything written to stdout meanwhile goes to stderr, at the descriptor level: Tune prints
    its console boxes even at verbose=0, and stdout must stay JSON lines."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="JSON lines (the default output)")
    parser.add_argument("--rollouts", type=int, default=1000)
    parser.add_argument("--per-task", type=int, default=50)
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--only", choices=["evaluation", "tune"])
    args = parser.parse_args(argv)
    os.environ.setdefault("RAY_TRAIN_ENABLE_V2_MIGRATION_WARNINGS", "0")
    if args.only in (None, "evaluation"):
        with _stdout_to_stderr():
            line = evaluation(args.rollouts, args.per_task)
        emit(line)
    if args.only in (None, "tune"):
        with _stdout_to_stderr():
            line = tune_costs(args.trials)
        emit(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
