"""The Ray Tune trainable of training jobs: one trial = one :func:`workers.train.run_training`.

Tune gets the metrics of every iteration through ``ray.tune.report``; checkpoints live in the
platform's own deterministic per-trial directory (``<root>/checkpoints/<exp>/<trial_id>/``), so
a restarted or resumed trial continues from its latest checkpoint whatever Tune's experiment
state says. A finished trial leaves ``result.json`` next to its checkpoint and has indexed its
own training log (as evaluation tasks do). With an object-store root the trial works in its
node's mirror and uploads its checkpoint and log at every checkpoint (so a trial stopped by the
scheduler or moved to another node loses nothing it checkpointed), and again at the end.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from controllers.rl import checkpoint as ckpt
from controllers.rl.config import TrainConfig
from datasets.indexer import index_run, publish_run
from datasets.provenance import code_version
from datasets.storage import Storage
from workers.train import BEST_FILE, TrainOutputs, best_policy, run_training

RESULT_FILE = "result.json"


def trial_outputs(trial: dict[str, Any], store: Storage | None = None) -> TrainOutputs:
    store = store or Storage.open(trial["storage_root"])
    return TrainOutputs(store.local, trial["experiment_id"], trial["trial_id"],
                        checkpoint_every=trial.get("checkpoint_every", 10), code_version=code_version(trial))


def _relative(outputs: TrainOutputs, path: Path) -> str:
    return path.relative_to(outputs.storage_root).as_posix()


def finished_result(trial: dict[str, Any]) -> dict[str, Any] | None:
    store = Storage.open(trial["storage_root"])
    outputs = trial_outputs(trial, store)
    path = outputs.checkpoint_dir / RESULT_FILE
    store.pull(_relative(outputs, path))
    return json.loads(path.read_text()) if path.is_file() else None


def _finite(metrics: dict[str, Any]) -> dict[str, float]:
    """The finite numbers of a metrics dict (what Tune and result.json take), as floats."""
    return {k: float(v) for k, v in metrics.items()
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)}


def train_trial(param: dict[str, Any]) -> None:
    """Tune function trainable; ``param["trial"]`` = {trial_id, config, storage_root, experiment_id, ...}."""
    from ray import tune  # a worker-side import: the trainable runs inside Ray

    trial = param["trial"]
    config = TrainConfig.model_validate(trial["config"])
    if not config.threads:
        config = config.model_copy(update={"threads": max(1, int(trial.get("cpus", 1)))})
    store = Storage.open(trial["storage_root"])
    outputs = trial_outputs(trial, store)
    checkpoints = _relative(outputs, outputs.checkpoint_dir)
    logs = _relative(outputs, outputs.log_path.parent)
    store.pull(checkpoints)  # a trial restarted on another node resumes from its last checkpoint
    carried: dict[str, float] = {}
    last_result: dict[str, Any] = {}

    def report(metrics: dict[str, Any], checkpoint: Path | None) -> None:
        clean = _finite(metrics)
        for key in [k for k in clean if k.startswith("eval_")]:
            carried[key] = clean[key]
        if checkpoint is not None:
            store.push(checkpoints, logs)
        # schedulers need the metric in every result: carry the latest evaluation forward
        result = {**carried, **clean, "trial": trial["trial_id"]}
        if metrics.get("final_iteration"):  # total_env_steps reached or wall_budget_s spent (a bool: not in clean)
            # the last iteration is reported once result.json exists: a scheduler's rung may fall on
            # it, and a trial stopped there while indexing would lose its finished result
            last_result.update(result)
            return
        tune.report(result)

    result = run_training(config, outputs, report=report)
    index_run(outputs.storage_root, outputs.experiment_id, outputs.run_id)
    publish_run(store, outputs.experiment_id, outputs.run_id)
    final = result.final.metrics() if result.final else {}
    best = best_policy(outputs)  # its metrics from the file: a resumed trial may report no iteration
    summary = {"trial_id": trial["trial_id"], "checkpoint": store.uri_of(f"{checkpoints}/{ckpt.FILE_NAME}"),
               "best_policy": store.uri_of(f"{checkpoints}/{BEST_FILE}") if best else None,
               "best_eval": _finite(ckpt.load(best)["eval"]) if best else {},
               "metrics": _finite({**carried, **final}), "code_version": outputs.code.as_dict()}
    path = outputs.checkpoint_dir / RESULT_FILE
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(summary, indent=1))
    tmp.replace(path)
    store.push(checkpoints)
    if last_result:
        tune.report(last_result)
