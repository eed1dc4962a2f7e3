"""Which checkpoint an evaluation's ``{from_job: ...}`` policy resolves to (no training: summaries
as finished trials leave them)."""

from __future__ import annotations

import json

import pytest

from platform.plan import make_plan
from platform.runner import done_dir, select_policy
from platform.spec import Spec

SPEC = {"experiment": "sel", "track": "split_s", "jobs": [
    {"kind": "train", "name": "ppo", "total_steps": 1000, "seeds": [0, 1, 2]}]}


def _finished(root, plan, finals, bests):
    directory = done_dir(root, plan.experiment_id)
    directory.mkdir(parents=True)
    for trial, final, best in zip(plan.trials_of("ppo"), finals, bests, strict=True):
        folder = root / "checkpoints" / plan.experiment_id / trial.trial_id
        folder.mkdir(parents=True)
        (folder / "checkpoint.pt").write_bytes(b"final")
        summary = {"trial_id": trial.trial_id, "kind": "train", "job": "ppo", "checkpoint": str(folder / "checkpoint.pt"),
                   "metrics": {"eval_success_rate": final}, "best_policy": None, "best_eval": {}}
        if best is not None:
            (folder / "best.pt").write_bytes(b"best")
            summary |= {"best_policy": str(folder / "best.pt"), "best_eval": {"success_rate": best}}
        (directory / f"{trial.trial_id}.json").write_text(json.dumps(summary))


def test_best_trial_by_its_best_evaluation_and_its_best_policy(tmp_path):
    spec = Spec.model_validate(SPEC)
    plan = make_plan(spec, "sel")
    # trial 0 ended best, trial 1 was best once and then collapsed, trial 2 never evaluated a best
    _finished(tmp_path, plan, finals=[0.5, 0.04, 0.2], bests=[0.6, 0.98, None])
    ids = [t.trial_id for t in plan.trials_of("ppo")]
    best = select_policy(plan, spec, "ppo", "best", tmp_path)
    assert best.endswith(f"{ids[1]}/best.pt")
    assert select_policy(plan, spec, "ppo", "best", tmp_path, "final").endswith(f"{ids[0]}/checkpoint.pt")
    assert select_policy(plan, spec, "ppo", "last", tmp_path).endswith(f"{ids[2]}/checkpoint.pt")  # no best.pt


def test_a_seeds_policy_is_chosen_among_that_seeds_trials_only(tmp_path):
    spec = Spec.model_validate(SPEC)
    plan = make_plan(spec, "sel")
    _finished(tmp_path, plan, finals=[0.5, 0.04, 0.2], bests=[0.6, 0.98, None])
    ids = {t.seed: t.trial_id for t in plan.trials_of("ppo")}
    for seed, expected in ((0, "best.pt"), (1, "best.pt"), (2, "checkpoint.pt")):
        chosen = select_policy(plan, spec, "ppo", "best", tmp_path, seed=seed)
        assert chosen.endswith(f"{ids[seed]}/{expected}"), (seed, chosen)
    evaluate = {"kind": "evaluate", "name": "table", "controllers": [{"name": "s5", "policy": {"from_job": "ppo", "seed": 5}}]}
    with pytest.raises(ValueError, match=r"seed 5 of 'ppo', whose seeds are \[0, 1, 2\]"):
        Spec.model_validate({**SPEC, "jobs": [*SPEC["jobs"], evaluate]})
