"""Time for PPO to learn to race: ``python -m benchmarks.train_to_lap --track split_s --json``.

Trains from scratch on the nominal race_4s with 40 ms delay (the PPO defaults of
controllers/rl) and evaluates the deterministic policy every few iterations from 50 noisy race
starts (the nominal parameters and delay: a run trained with domain randomisation is evaluated
without it, ``eval.randomize``). One JSON object per evaluation: ``elapsed_s`` (wall clock since the start of training,
evaluations included), ``env_steps``, ``success_rate``, ``mean_lap_time_s``, ``best_lap_time_s``,
``gates_passed``; then a final object with ``time_to_first_lap_s`` (first evaluation with a
completed lap), ``time_to_95pct_s`` (first evaluation with >= 95 % success; null if never) and
``inference_us`` (one observation through the exported TorchScript policy), and the kept policy
flown again from ``--holdout-starts`` fresh race starts it was never selected on (``holdout_*``:
the evaluations during training always fly the same 50 seeded starts, and the benchmark keeps the
first policy that passes 95 % on them).

With ``--lap-target RATIO`` (issue: 1.05) training goes on past 95 % until an evaluation has both
>= 95 % success and a mean lap within RATIO x the time-optimal lap of the same track and drone
(the planner's, controllers.oc.planner, cached under the storage root's references/: planned once,
about a minute for split_s; or ``--optimal-lap-s``), or the budget ends; the kept policy is then the
evaluation with the lowest mean lap among those with >= 95 % success. The summary adds
``optimal_lap_s``, ``time_to_lap_target_s``, ``kept_mean_lap_time_s`` and ``kept_lap_ratio``.
``--holdout-models realistic`` and ``--holdout-delays-s 0.02 0.06`` fly the kept policy again on
another model and other actuation delays (``holdout_<model>_*``, ``holdout_delay_<ms>ms_*``), each
with the nominal parameters otherwise (before 2026-12-21 late evening they kept the training
randomisation: a "realistic" holdout then also drew thrust, drag and delay from the training ranges).
With ``--set eval.randomize=true`` a holdout on another model keeps the randomisation that model
accepts (``RacingConfig.on_model``: the nominal model's translational lift is dropped on the realistic
one, whose rotors have their own). Each holdout's ``*_ends`` counts its unfinished races by the gate they were flying to and why
(``{"g2 gate_frame": 34}``). ``--kept-delays-s 0.02 0.06`` keeps a faster policy only if it also
passes 95 % from the evaluation's starts at each of those delays (a line ``candidate_success_by_delay``
for each candidate; the summary's ``kept_candidates_rejected``), and the lap target counts only for
such a policy: the kept policy is then the fastest robust one, not the fastest at 40 ms.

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
from collections import Counter
from pathlib import Path

import torch

from benchmarks.context import emit, run_code_version
from controllers.rl import checkpoint as ckpt
from controllers.rl.config import EvalConfig, PPOConfig, TrainConfig, training_env
from controllers.rl.evaluate import evaluate, robust, success_by_delay, summarize
from controllers.rl.export import to_torchscript
from controllers.rl.plans import resolve_plans
from controllers.rl.ppo import Hooks, IterationReport, train
from sim.config import RacingConfig
from sim.track import load_track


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


def optimal_laps(args: argparse.Namespace, config: TrainConfig) -> tuple[float, float]:
    """(first lap from the hover start, flying lap) of the time-optimal plan for the track and drone."""
    if args.optimal_lap_s is not None:
        return args.optimal_lap_s, args.optimal_lap_s
    from controllers.oc.planner import plan_for_env

    ref = plan_for_env(config.env, references_dir(args))
    return float(ref.first_lap_time_s), float(ref.lap_time_s)


def references_dir(args: argparse.Namespace) -> Path:
    """The storage root's references/ (planned references, cached)."""
    import os

    from datasets.storage import Storage

    return Storage.open(args.storage or os.environ.get("RACING_STORAGE") or "runs").local / "references"


def lap_ratio(mean_lap_s: float, optimal: tuple[float, float] | None, laps: int) -> float:
    """A mean lap over ``laps``-lap races against the optimal mean (the first lap from the hover
    start, the others flying laps): 1.0 is the limit."""
    if optimal is None or not math.isfinite(mean_lap_s):
        return math.nan
    first, flying = optimal
    return mean_lap_s / ((first + (laps - 1) * flying) / laps)


def holdout_of(policy: torch.nn.Module, config: TrainConfig, env: RacingConfig, starts: int):  # noqa: ANN201
    """(summary, ends): ends counts the races that did not finish by the gate they were flying to
    and why ("g2 gate_frame": 34), so a failed holdout says where it fails."""
    results = evaluate(policy, env, num_starts=starts, seed=config.eval.seed + 1,
                       stall_timeout_s=config.eval.stall_timeout_s)
    gates = [gate.name for gate in load_track(env.track).gates]
    ends = Counter(f"{gates[r.gates_passed % len(gates)]} {r.crash_reason}" for r in results if not r.success)
    return summarize(results), dict(ends.most_common())


def _holdout_fields(prefix: str, holdout) -> dict:  # noqa: ANN001
    summary, ends = holdout
    return {f"{prefix}_success_rate": summary.success_rate, f"{prefix}_mean_lap_time_s": _clean(summary.mean_lap_time_s),
            f"{prefix}_crash_rate": summary.crash_rate, f"{prefix}_ends": ends}


def holdouts(policy: torch.nn.Module, config: TrainConfig, args: argparse.Namespace):  # noqa: ANN201
    """The kept policy from ``args.holdout_starts`` fresh race starts: on the evaluation env, then
    on each of ``args.holdout_models`` and at each of ``args.holdout_delays_s``; (summary, fields)."""
    holdout, ends = holdout_of(policy, config, config.evaluation_env(), args.holdout_starts)
    more: dict = {"holdout_ends": ends}
    for model in args.holdout_models:
        more.update(_holdout_fields(f"holdout_{model}", holdout_of(
            policy, config, config.evaluation_env().on_model(model), args.holdout_starts)))
    for delay in args.holdout_delays_s:
        more.update(_holdout_fields(f"holdout_delay_{round(delay * 1000)}ms",
                                    holdout_of(policy, config, config.evaluation_env_at(delay), args.holdout_starts)))
    return holdout, more


def holdout_only(args: argparse.Namespace) -> int:
    """``--holdout-of PATH...``: no training; each kept policy's holdouts under its own training config."""
    for path in args.holdout_of:
        try:
            model, config = ckpt.load_policy(path)
        except (OSError, ValueError, KeyError) as exc:
            print(f"error: {path}: {exc}", file=sys.stderr)
            return 2
        holdout, more = holdouts(model.deterministic(), config, args)
        optimal = optimal_laps(args, config) if args.lap_target is not None else None
        line = {"policy": str(path), "track": config.env.track, "drone": config.env.drone,
                "delay_s": config.env.physics.delay_s, "holdout_starts": holdout.n,
                "holdout_success_rate": holdout.success_rate, "holdout_mean_lap_time_s": _clean(holdout.mean_lap_time_s),
                "holdout_crash_rate": holdout.crash_rate, **more}
        if optimal is not None:
            line.update(optimal_first_lap_s=optimal[0], optimal_lap_s=optimal[1],
                        holdout_lap_ratio=_clean(lap_ratio(holdout.mean_lap_time_s, optimal, config.eval.laps)))
        emit(line)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--track", default="split_s")
    parser.add_argument("--drone", default="race_4s")
    parser.add_argument("--budget-s", type=float, default=600.0,
                        help="stop after this much wall clock (TrainConfig.wall_budget_s: the last iteration is "
                             "evaluated; a --set wall_budget_s=... wins; 0: after one iteration)")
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
    parser.add_argument("--lap-target", type=float, default=None, metavar="RATIO",
                        help="go on past 95 %% until the mean lap is within RATIO x the optimal lap (e.g. 1.05)")
    parser.add_argument("--optimal-lap-s", type=float, default=None,
                        help="the optimal lap for --lap-target (default: planned, controllers.oc.planner, cached)")
    parser.add_argument("--holdout-models", nargs="*", default=[], help="more holdouts on these models (e.g. realistic)")
    parser.add_argument("--holdout-delays-s", nargs="*", type=float, default=[],
                        help="more holdouts at these actuation delays (e.g. 0.02 0.06)")
    parser.add_argument("--kept-delays-s", nargs="*", type=float, default=[],
                        help="a faster policy is kept only if it also passes 95 %% at each of these delays "
                             "(the evaluation's starts; e.g. 0.02 0.06, the training range's ends): "
                             "= --set 'eval.kept_delays_s=[...]'")
    parser.add_argument("--holdout-of", nargs="+", type=Path, default=None, metavar="POLICY",
                        help="train nothing: fly these kept policies' holdouts (with --holdout-models, "
                             "--holdout-delays-s, --lap-target for the ratio) under each one's training config")
    parser.add_argument("--json", action="store_true", help="JSON lines (the default output)")
    args = parser.parse_args(argv)
    version = run_code_version()  # now, once (cached for the lines): a file edited while the plan is made is not this run's code
    if args.holdout_of:
        logging.getLogger("torchrl").setLevel(logging.WARNING)
        return holdout_only(args)

    env = RacingConfig.model_validate({**training_env().model_dump(), "track": args.track, "drone": args.drone})
    base = TrainConfig(env=env, ppo=PPOConfig(), eval=EvalConfig(every_iterations=args.eval_every),
                       total_env_steps=args.max_steps, seed=args.seed, threads=args.threads)
    try:
        config = with_overrides(base, args.overrides)
        if args.kept_delays_s:
            config = with_overrides(config, [f"eval.kept_delays_s={args.kept_delays_s}"])
        if args.budget_s > 0 and config.wall_budget_s is None:
            # the run's own budget: its last iteration is evaluated (a candidate like any other);
            # a --set wall_budget_s=... wins over --budget-s
            config = with_overrides(config, [f"wall_budget_s={args.budget_s}"])
        keep = output_path(args.out, args.storage, args.track, args.drone, args.seed)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines go to stdout, among the JSON
    config = resolve_plans(config, references_dir(args))  # reference starts, imitation (--set imitation.coef=1.0): the plan's file
    optimal = optimal_laps(args, config) if args.lap_target is not None else None
    first_lap_s: float | None = None
    first_95_s: float | None = None
    first_target_s: float | None = None
    kept: dict = {}
    kept_lap_s = math.inf
    rejected = [0]  # candidates that failed --kept-delays-s

    def on_iteration(report: IterationReport, state) -> bool:  # noqa: ANN001 - the hook's signature
        nonlocal first_lap_s, first_95_s, first_target_s, kept_lap_s
        if report.eval is not None:
            e = report.eval
            line = {"elapsed_s": round(report.elapsed_s, 2), "env_steps": report.env_steps,
                    "success_rate": e.success_rate, "mean_lap_time_s": _clean(e.mean_lap_time_s),
                    "best_lap_time_s": _clean(e.best_lap_time_s), "gates_passed": e.mean_gates_passed,
                    "train_env_steps_per_s": round(report.env_steps_per_s),
                    "train_gates_per_episode": _clean(report.gates_passed),
                    "train_crash_reasons": report.crash_reasons,
                    "train_action_std": round(report.action_std, 4)}  # the actor's noise (mean over the 4 axes)
            if "loss_imitation" in report.losses:  # the plan's imitation term (TrainConfig.imitation)
                line["train_imitation_loss"] = round(report.losses["loss_imitation"], 4)
            if "updates_done_fraction" in report.losses:  # < 1: the KL guard (ppo.target_kl) cut the update short
                line["train_updates_done_fraction"] = round(report.losses["updates_done_fraction"], 3)
            if config.ppo.entropy_coef > 0:  # the bonus's coefficient now (ppo.entropy_final_fraction)
                line["train_entropy_coef"] = round(report.entropy_coef, 6)
            ratio = lap_ratio(e.mean_lap_time_s, optimal, config.eval.laps) if optimal else None
            if ratio is not None:
                line["lap_ratio"] = _clean(round(ratio, 4))
            emit(line)
            if first_lap_s is None and math.isfinite(e.mean_lap_time_s):
                first_lap_s = report.elapsed_s
            passed = e.success_rate >= 0.95
            if first_95_s is None and passed:
                first_95_s = report.elapsed_s
            candidate = None
            if passed and not e.mean_lap_time_s >= kept_lap_s and config.eval.kept_delays_s:
                # a faster candidate must pass 95 % at the other delays too (eval.kept_delays_s)
                candidate = copy.deepcopy(ckpt.policy_only(state()))
                at = success_by_delay(ckpt.policy_of(candidate, config).deterministic(), config)
                passed = robust(at)
                line = {"env_steps": report.env_steps, "candidate_success_by_delay": at, "kept": passed}
                rejected[0] += not passed
                emit(line)
            # the policy as it is now (training changes the weights in place afterwards): the latest
            # until one passes 95 %, then the fastest of those that pass
            if (passed and not e.mean_lap_time_s >= kept_lap_s) or (not passed and math.isinf(kept_lap_s)):
                kept.clear()
                kept.update(candidate or copy.deepcopy(ckpt.policy_only(state())))
                if passed:
                    kept_lap_s = e.mean_lap_time_s
            if optimal is None and passed:
                return True
            if optimal is not None and passed and ratio is not None and ratio <= args.lap_target:
                first_target_s = report.elapsed_s
                return True
        # train() ends the run at config.wall_budget_s itself; only --budget-s 0 (none set) stops here
        return config.wall_budget_s is None and report.elapsed_s >= args.budget_s

    started = time.perf_counter()
    result = train(config, hooks=Hooks(on_iteration=on_iteration))
    wall_s = time.perf_counter() - started
    final = result.final
    last_eval = next((r.eval for r in reversed(result.reports) if r.eval is not None), None)
    if kept:  # the code that trained it (as the run began)
        ckpt.save(keep, {**kept, "code_version": version})
    obs_dim = result.model.obs_dim
    holdout = None
    more: dict = {}
    if kept and args.holdout_starts > 0:
        holdout, more = holdouts(ckpt.load_policy(keep)[0].deterministic(), config, args)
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
        **more,
    }
    if config.eval.kept_delays_s:
        summary.update(kept_delays_s=config.eval.kept_delays_s, kept_candidates_rejected=rejected[0])
    if optimal is not None:
        summary.update(optimal_first_lap_s=optimal[0], optimal_lap_s=optimal[1], lap_target=args.lap_target,
                       time_to_lap_target_s=first_target_s, kept_mean_lap_time_s=_clean(kept_lap_s),
                       kept_lap_ratio=_clean(lap_ratio(kept_lap_s, optimal, config.eval.laps)),
                       holdout_lap_ratio=_clean(lap_ratio(holdout.mean_lap_time_s, optimal, config.eval.laps))
                       if holdout else None)
    emit(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
