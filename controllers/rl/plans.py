"""The plan a training run uses, resolved: ``env.initial_state.reference: planned`` (reference starts)
and ``imitation.reference: planned`` (controllers.rl.imitation) become the plan's file.

Episodes that start on the time-optimal plan (sim.initial_states.ReferenceStarts) practise its line
from anywhere along the lap: where the gate-progress reward's own starts (segments, gate-pass
buffer) never put the drone, e.g. the split-S's dive through the upper gate. The plan comes from
controllers.oc.planner for the env's track and drone, planned once and cached like the MPCs'.
"""

from __future__ import annotations

from pathlib import Path

from controllers.rl.config import TrainConfig


def resolve_plans(config: TrainConfig, references_dir: str | Path | None = None) -> TrainConfig:
    """``config`` with ``planned`` replaced by the file of the env's time-optimal plan (planned now if
    it is not cached under ``references_dir``, by default the MPCs' ``runs/references``; ~1-2 minutes
    once) where a plan is used: reference starts (``env.initial_state.reference`` with
    ``reference_weight > 0``) and the plan's imitation (``imitation.reference`` with ``coef > 0``);
    any other config unchanged."""
    init, imitation = config.env.initial_state, config.imitation
    starts = init.reference == "planned" and init.reference_weight > 0
    imitates = imitation.reference == "planned" and imitation.coef > 0
    if not (starts or imitates):  # nothing to plan for
        return config
    from controllers.oc.planner import plan_for_env
    from controllers.oc.registration import DEFAULT_REFERENCES_DIR

    cache = Path(references_dir) if references_dir is not None else DEFAULT_REFERENCES_DIR
    path = str(Path(plan_for_env(config.env, cache).meta["cache_path"]).resolve())
    update: dict = {}
    if starts:
        update["env"] = config.env.model_copy(update={"initial_state": init.model_copy(update={"reference": path})})
    if imitates:
        update["imitation"] = imitation.model_copy(update={"reference": path})
    return config.model_copy(update=update)
