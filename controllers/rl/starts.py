"""Reference starts for training: ``env.initial_state.reference: planned`` resolved to the plan's file.

Episodes that start on the time-optimal plan (sim.initial_states.ReferenceStarts) practise its line
from anywhere along the lap: where the gate-progress reward's own starts (segments, gate-pass
buffer) never put the drone, e.g. the split-S's dive through the upper gate. The plan comes from
controllers.oc.planner for the env's track and drone, planned once and cached like the MPCs'.
"""

from __future__ import annotations

from pathlib import Path

from controllers.rl.config import TrainConfig


def planned_starts(config: TrainConfig, references_dir: str | Path | None = None) -> TrainConfig:
    """``config`` with ``env.initial_state.reference: planned`` replaced by the file of the env's
    time-optimal plan (planned now if it is not cached under ``references_dir``, by default the MPCs'
    ``runs/references``; ~1-2 minutes once) when reference starts are drawn (``reference_weight > 0``); any other config unchanged."""
    init = config.env.initial_state
    if init.reference != "planned" or init.reference_weight <= 0:  # nothing to plan for
        return config
    from controllers.oc.planner import plan_for_env
    from controllers.oc.registration import DEFAULT_REFERENCES_DIR

    cache = Path(references_dir) if references_dir is not None else DEFAULT_REFERENCES_DIR
    path = Path(plan_for_env(config.env, cache).meta["cache_path"])
    env = config.env.model_copy(update={"initial_state": init.model_copy(update={"reference": str(path.resolve())})})
    return config.model_copy(update={"env": env})
