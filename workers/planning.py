"""The plan-ahead step of a job: what its controllers need made once, before its tasks run.

    result = run_plan_ahead(task, storage_root)

Plain Python, called by a Ray task the driver starts once per controller of an evaluation or
flight job whose type has a plan-ahead step (``controllers.registry``: the ``mpc`` and ``mpcc``
types plan their time-optimal reference into ``<root>/references/<key>.npz``), so the job's
parallel tasks find the reference cached instead of each planning the same track at once. The
reference carries the code version of the plan (``datasets.provenance``), which the indexer puts
into the ``reference_laps`` table. An object store gets the file too, and evaluation tasks fetch
``references/`` before they build their controllers.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from controllers.registry import entry_type, plan_ahead
from datasets.provenance import code_version
from datasets.storage import Storage
from sim.config import RacingConfig

REFERENCES = "references"


def run_plan_ahead(task: dict[str, Any], storage_root: str, *, threads: int = 1) -> dict[str, Any]:
    """The plan-ahead step of one controller entry (``task``: ``controller``, ``env``, ``code_version``)
    for the env it flies; returns what it made (``{}`` for a type without such a step)."""
    torch.set_num_threads(threads)
    store = Storage.open(storage_root)
    controller = task["controller"]
    kind = entry_type(controller.get("type"), has_policy=bool(controller.get("policy")))
    env_config = RacingConfig.model_validate(task["env"])
    result = plan_ahead(kind, name=controller["name"], params=controller.get("params"), env_config=env_config,
                        references_dir=str(store.local / REFERENCES),
                        meta={"code_version": code_version(task).as_dict()})
    if result is None:
        return {}
    path = result.get("path")
    if store.remote and path:
        relative = store.relative(Path(path))
        if relative is not None:
            store.push(relative)
    return {"controller": controller["name"], **result}


__all__ = ["run_plan_ahead"]
