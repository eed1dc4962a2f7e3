"""Time for PPO to learn to race: ``python -m benchmarks.train_to_lap --track split_s --json``.

Trains from scratch on the nominal race_4s with 40 ms delay (the PPO defaults of
controllers/rl) and evaluates the deterministic policy every few iterations from 50 noisy race
starts. One JSON object per evaluation: ``elapsed_s`` (wall clock since the start of training,
evaluations included), ``env_steps``, ``success_rate``, ``mean_lap_time_s``, ``best_lap_time_s``,
``gates_passed``; then a final object with ``time_to_first_lap_s`` (first evaluation with a
completed lap), ``time_to_95pct_s`` (first evaluation with >= 95 % success; null if never) and
``inference_us`` (one observation through the exported TorchScript policy), and the kept policy
flown again from ``--holdout-starts`` fresh race starts it was never selected on (``holdout_*``:
the evaluations during training always fly the same 50 seeded starts, and the benchmark keeps the
first policy that passes 95 % on them).

The trained policy is kept as a policy-only checkpoint that examples and evaluations can load:
``--out PATH``, by default ``<storage>/checkpoints/benchmarks/train_to_lap/<track>_<drone>-seed<seed>.pt``
under the storage root (``--storage``, else ``$RACING_STORAGE``, else ./runs). It never writes over a
file git tracks (the kept policies in examples/policies/): to replace one, copy the new file there.
"""

from __future__ import annotations

import argparse
import copy
import logging
import math
import sys
import tempfile
import time
from pathlib import Path

import torch

from benchmarks.context import emit
from controllers.rl import checkpoint as ckpt
from controllers.rl.config import EvalConfig, PPOConfig, TrainConfig, training_env
from controllers.rl.evaluate import evaluate, summarize
from controllers.rl.export import to_torchscript
from controllers.rl.ppo import Hooks, IterationReport, train
from sim.config import RacingConfig


def _clean(value: object) -> object:
    return None if isinstance(value, float) and not math.isfinite(value) else value


def inference_us(model: torch.nn.Module, obs_dim: int, path: Path) -> float:
    scripted = torch.jit.load(str(to_torchscript(model, path, obs_dim=obs_dim)))
    x = torch.zeros(1, obs_dim)
    with torch.no_grad():
        for _ in range(200):
            scripted(x)
        t0 = time.perf_counter()
        for _ in range(2000):
            scripted(x)
    return (time.perf_counter() - t0) / 2000 * 1e6


def with_overrides(config: TrainConfig, overrides: list[str]) -> TrainConfig:
    """``config`` with ``key.path=value`` overrides (values parsed as YAML), validated again."""
    import yaml
    from pydantic import ValidationError

    data = config.model_dump(mode="json")
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        *parents, leaf = key.split(".")
        node = data
        for part in parents:
            if not isinstance(node.get(part), dict):
                raise ValueError(f"--set {key}: {part!r} is not a section of the training config")
            node = node[part]
        if leaf not in node:
            raise ValueError(f"--set {key}: no field {leaf!r} (known: {', '.join(sorted(node))})")
        node[leaf] = yaml.safe_load(text)
    try:
        return TrainConfig.model_validate(data)
    except ValidationError as exc:
        raise ValueError(str(exc)) from None


def output_path(out: Path | None, storage: str | None, track: str, drone: str, seed: int) -> Path:
    """Where the kept policy goes: ``out``, else a file under the storage root's checkpoints;
    a file git tracks is refused (ValueError)."""
    import os

    from datasets.storage import Storage

    if out is None:
        root = Storage.open(storage or os.environ.get("RACING_STORAGE") or "runs").local
        return root / "checkpoints" / "benchmarks" / "train_to_lap" / f"{Path(track).stem}_{drone}-seed{seed}.pt"
    if _tracked_by_git(out):
        raise ValueError(f"--out {out}: git tracks this file; write elsewhere and copy it there if you mean to")
    return out


def _tracked_by_git(path: Path) -> bool:
    import subprocess

    path = path.expanduser().resolve()
    if not path.parent.is_dir():
        return False
    try:
        done = subprocess.run(["git", "ls-files", "--error-unmatch", path.name], cwd=path.parent, capture_output=True,
                              check=False, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return False  # no git here (a Ray working_dir, a container): nothing is tracked
    return done.returncode == 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--track", default="split_s")
    parser.add_argument("--drone", default="race_4s")
    parser.add_argument("--budget-s", type=float, default=600.0, help="stop after this much wall clock")
    parser.add_argument("--max-steps", type=int, default=40_000_000,
                        help="the config's total_env_steps, over which the learning rate decays linearly "
                             "(40 M: about what 10 minutes collect on the 2-core machine)")
    parser.add_argument("--eval-every", type=int, default=10, help="iterations between evaluations")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", "--keep", dest="out", type=Path, default=None,
                        help="policy checkpoint to write (default: under the storage root, "
                             "checkpoints/benchmarks/train_to_lap/); never a file git tracks")
    parser.add_argument("--storage", help="storage root of the default --out (default $RACING_STORAGE or ./runs)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a TrainConfig field by its dotted path, the value read as YAML "
                             "(e.g. ppo.num_envs=2048, env.physics.control_hz=50); repeatable")
    parser.add_argument("--holdout-starts", type=int, default=200,
                        help="fresh race starts (another seed) the kept policy is flown from at the end; 0: none")
    parser.add_argument("--json", action="store_true", help="JSON lines (the default output)")
    args = parser.parse_args(argv)

    env = RacingConfig.model_validate({**training_env().model_dump(), "track": args.track, "drone": args.drone})
    base = TrainConfig(env=env, ppo=PPOConfig(), eval=EvalConfig(every_iterations=args.eval_every),
                       total_env_steps=args.max_steps, seed=args.seed, threads=args.threads)
    try:
        config = with_overrides(base, args.overrides)
        keep = output_path(args.out, args.storage, args.track, args.drone, args.seed)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines go to stdout, among the JSON
    first_lap_s: float | None = None
    first_95_s: float | None = None
    kept: dict = {}

    def on_iteration(report: IterationReport, state) -> bool:  # noqa: ANN001 - the hook's signature
        nonlocal first_lap_s, first_95_s
        if report.eval is not None:
            e = report.eval
            line = {"elapsed_s": round(report.elapsed_s, 2), "env_steps": report.env_steps,
                    "success_rate": e.success_rate, "mean_lap_time_s": _clean(e.mean_lap_time_s),
                    "best_lap_time_s": _clean(e.best_lap_time_s), "gates_passed": e.mean_gates_passed,
                    "train_env_steps_per_s": round(report.env_steps_per_s),
                    "train_gates_per_episode": _clean(report.gates_passed),
                    "train_crash_reasons": report.crash_reasons}
            emit(line)
            if first_lap_s is None and math.isfinite(e.mean_lap_time_s):
                first_lap_s = report.elapsed_s
            kept.clear()  # the policy as it is now: training changes the weights in place afterwards
            kept.update(copy.deepcopy(ckpt.policy_only(state())))
            if e.success_rate >= 0.95:
                first_95_s = report.elapsed_s
                return True
        return report.elapsed_s >= args.budget_s

    started = time.perf_counter()
    result = train(config, hooks=Hooks(on_iteration=on_iteration))
    wall_s = time.perf_counter() - started
    final = result.final
    last_eval = next((r.eval for r in reversed(result.reports) if r.eval is not None), None)
    if kept:
        ckpt.save(keep, kept)
    obs_dim = result.model.obs_dim
    holdout = None
    if kept and args.holdout_starts > 0:
        holdout = summarize(evaluate(ckpt.load_policy(keep)[0].deterministic(), config.evaluation_env(),
                                     num_starts=args.holdout_starts, seed=config.eval.seed + 1,
                                     stall_timeout_s=config.eval.stall_timeout_s))
    summary = {
        "track": args.track, "drone": args.drone, "delay_s": config.env.physics.delay_s, "seed": args.seed,
        "overrides": args.overrides,
        "time_to_first_lap_s": first_lap_s, "time_to_95pct_s": first_95_s,
        "final_success_rate": last_eval.success_rate if last_eval else None,  # of the last evaluation
        "final_mean_lap_time_s": _clean(last_eval.mean_lap_time_s) if last_eval else None,
        "env_steps": final.env_steps if final else 0, "wall_s": round(wall_s, 1),
        "inference_us": round(inference_us(result.model, obs_dim, Path(tempfile.mkdtemp()) / "policy.ts"), 1),
        "checkpoint": str(keep) if kept else None,
        "holdout_starts": holdout.n if holdout else 0,
        "holdout_success_rate": holdout.success_rate if holdout else None,
        "holdout_mean_lap_time_s": _clean(holdout.mean_lap_time_s) if holdout else None,
        "holdout_crash_rate": holdout.crash_rate if holdout else None,
    }
    emit(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
