"""The training worker: one PPO run with its batches logged to MCAP and checkpoints on disk.

    result = run_training(TrainConfig(...), TrainOutputs(storage_root, experiment_id, run_id))

Plain Python (runs without Ray); the Tune trainable of the submission layer calls it with a
``report`` callback that forwards metrics and checkpoints to Tune. Checkpoints go to a
deterministic per-run directory (``<root>/checkpoints/<experiment>/<run>/``), and a run whose
directory already holds one resumes from it, so a restarted trial continues where it stopped.
Next to it, ``best.pt`` keeps the policy (policy-only) of the best evaluation so far — success
rate first, then gates passed, then lap time — with that evaluation's metrics: PPO's curve is not
monotone, and the last policy of a run may be worse than one it had minutes before. With
``eval.kept_delays_s`` a better evaluation that passes 95 % is kept only if the policy also passes
95 % at each of those delays (:func:`keep_as_best`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from torch import Tensor

from controllers.rl import checkpoint as ckpt
from controllers.rl.config import TrainConfig
from controllers.rl.evaluate import KEPT_SUCCESS, robust, success_by_delay
from controllers.rl.plans import resolve_plans
from controllers.rl.ppo import Hooks, IterationReport, TrainResult, train
from datasets.provenance import CodeVersion, code_version
from datasets.training_log import TrainingLogger, TrainingLogPolicy
from datasets.writer import RolloutInfo, rollout_path
from sim.task import CrashReason

BEST_FILE = "best.pt"

Reporter = Callable[[dict[str, Any], Path | None], None]
"""Called every iteration with the flat metrics and the checkpoint written at it (or None)."""


@dataclass(frozen=True)
class TrainOutputs:
    """Where one training run writes: its MCAP log and its checkpoints."""

    storage_root: Path
    experiment_id: str
    run_id: str
    checkpoint_every: int = 10
    """Iterations between checkpoints (the last iteration always writes one)."""
    log_compression: str = "zstd"
    code_version: CodeVersion | None = None
    """The code that trains (the plan's); None: ask :func:`datasets.provenance.code_version`."""

    @property
    def code(self) -> CodeVersion:
        return self.code_version or code_version()

    @property
    def checkpoint_dir(self) -> Path:
        return Path(self.storage_root) / "checkpoints" / self.experiment_id / self.run_id

    @property
    def log_path(self) -> Path:
        return rollout_path(Path(self.storage_root), self.experiment_id, self.run_id, "train")


def latest_checkpoint(outputs: TrainOutputs) -> Path | None:
    path = outputs.checkpoint_dir / ckpt.FILE_NAME
    return path if path.is_file() else None


def best_policy(outputs: TrainOutputs) -> Path | None:
    """The policy-only checkpoint of the run's best evaluation so far, if it evaluated."""
    path = outputs.checkpoint_dir / BEST_FILE
    return path if path.is_file() else None


def eval_score(metrics: dict[str, Any]) -> tuple[float, float, float]:
    """Orders evaluations: success rate, then mean gates passed, then the shorter mean lap time."""
    lap = metrics.get("mean_lap_time_s", float("nan"))
    return (float(metrics["success_rate"]), float(metrics["mean_gates_passed"]),
            -float(lap) if np.isfinite(lap) else float("-inf"))


def keep_as_best(metrics: dict[str, Any], best: dict[str, Any] | None,
                 at_delays: Callable[[], dict[str, float]] | None) -> dict[str, Any] | None:
    """The metrics to keep as the run's new best evaluation, or None to keep the old one.

    A better evaluation (:func:`eval_score`) replaces the best; with ``at_delays`` (the success by
    delay at the config's ``eval.kept_delays_s``: :func:`controllers.rl.evaluate.success_by_delay`)
    one that passes 95 % must also pass it at each of those delays (asked only then: it flies the
    policy again), and its success there is kept beside its metrics (``success_20ms``). A better
    evaluation below 95 % is never checked: until one passes, the best is the most successful so far.
    """
    if best is not None and eval_score(metrics) <= eval_score(best):
        return None
    if at_delays is None or not metrics["success_rate"] >= KEPT_SUCCESS:
        return metrics
    at = at_delays()
    return {**metrics, **{f"success_{delay}": rate for delay, rate in at.items()}} if robust(at) else None


def run_training(
    config: TrainConfig,
    outputs: TrainOutputs,
    *,
    report: Reporter | None = None,
    resume: Path | None = None,
    log: bool = True,
) -> TrainResult:
    """Train, log every batch step (per ``config.logging``) and checkpoint every few iterations.

    ``resume``: a checkpoint to continue from; by default the run's own latest checkpoint, if any.
    """
    resume = resume if resume is not None else latest_checkpoint(outputs)
    config = resolve_plans(config, Path(outputs.storage_root) / "references")  # reference starts, imitation: the plan's file
    logger = None
    if log:
        policy = TrainingLogPolicy(blocks=config.logging.blocks, every_k=config.logging.every_k,
                                   compression=outputs.log_compression)  # type: ignore[arg-type]
        path = outputs.log_path
        if resume is not None and path.exists():  # keep the log of the run before the resume
            path = path.with_name(f"train-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}.mcap")
        info = RolloutInfo(
            experiment_id=outputs.experiment_id, run_id=outputs.run_id, rollout_id=path.stem, kind="train",
            controller="ppo", pilot="ppo", pilot_kind="policy", model=config.env.model, track=config.env.track,
            drone=config.env.drone, seed=config.seed, git_sha=outputs.code.git_sha,
            extra={"config": config.model_dump_json(), **outputs.code.metadata()},
        )
        logger = TrainingLogger(path, info, policy=policy)
    horizon = config.ppo.rollout_steps
    best_path = outputs.checkpoint_dir / BEST_FILE
    best_eval: dict[str, Any] | None = ckpt.load(best_path)["eval"] if resume is not None and best_path.is_file() else None
    labels = {int(r): r.label for r in CrashReason}
    code = outputs.code.as_dict()  # in every checkpoint: which code trained it

    def on_batch_step(iteration: int, step: int, arrays: dict[str, Tensor]) -> None:
        assert logger is not None
        logger.log_batch(iteration * horizon + step, {k: v.numpy() for k, v in arrays.items()})

    def on_episodes(iteration: int, eps: dict[str, Tensor]) -> None:
        assert logger is not None
        success = eps["success"].numpy()
        labelled = [labels[int(r)] for r in eps["crash_reason"]]
        # the contract's outcomes (finished | crash | timeout, as race events); no crash reason unless it crashed
        outcome = ["finished" if s else ("crash" if r != "none" else "timeout") for s, r in zip(success, labelled, strict=True)]
        reasons = [r if o == "crash" else "" for o, r in zip(outcome, labelled, strict=True)]
        laps = [[float(t) for t in row if np.isfinite(t)] for row in eps["lap_times_s"].numpy()]
        logger.log_episodes(iteration * horizon, eps["env"].numpy(), eps["return"].numpy(), eps["length_steps"].numpy(),
                            outcome, reasons, eps["gates_passed"].numpy(), laps, eps["max_speed_mps"].numpy())

    rejected = 0  # better evaluations not kept: they failed 95 % at one of eval.kept_delays_s

    def on_iteration(rep: IterationReport, state: Callable[[], dict[str, Any]]) -> bool:
        nonlocal best_eval, rejected
        last = rep.final_iteration  # total_env_steps reached or wall_budget_s spent
        path = None
        snapshot = None
        if rep.eval is not None:
            def at_delays() -> dict[str, float]:  # asked only for a better evaluation that passes 95 %
                nonlocal snapshot, rejected
                snapshot = snapshot or state()
                at = success_by_delay(ckpt.policy_of(snapshot, config).deterministic(), config)
                rejected += not robust(at)
                return at

            kept = keep_as_best(rep.eval.metrics(), best_eval, at_delays if config.eval.kept_delays_s else None)
            if kept is not None:
                best_eval = kept
                snapshot = snapshot or state()
                ckpt.save(best_path, ckpt.policy_only(snapshot) | {"eval": best_eval, "code_version": code})
        if rep.iteration % outputs.checkpoint_every == 0 or last:
            path = ckpt.save(outputs.checkpoint_dir, (snapshot or state()) | {"code_version": code})
        if report is not None:
            best = {f"best_eval_{k}": v for k, v in best_eval.items()} if best_eval is not None else {}
            extra = {"best_rejected_at_kept_delays": rejected} if config.eval.kept_delays_s else {}
            report({**rep.metrics(), **best, **extra}, path)
        return False

    hooks = Hooks(
        on_batch_step=on_batch_step if logger is not None and config.logging.blocks != "none" else None,
        on_episodes=on_episodes if logger is not None else None,
        on_iteration=on_iteration,
    )
    try:
        return train(config, hooks=hooks, resume=resume)
    finally:
        if logger is not None:
            logger.close()
