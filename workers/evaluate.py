"""Monte-Carlo evaluation tasks: one controller x model x delay x chunk of initial states.

    summary = run_eval_task(task, storage_root, experiment_id, policies)

Plain Python, called by a Ray task (or directly). A task flies its rollouts in one batched env,
streams each to its MCAP file under deterministic names (``logs/<exp>/<task_id>/r<k>.mcap``, k the
index of the initial state), indexes its own run (one Parquet fragment per task) and returns a
small summary. A retried task rewrites the same files and fragment, so every rollout is in the
index exactly once.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from controllers.base import Controller
from controllers.registry import CONTROLLERS, entry_type, prepare_controller
from datasets.indexer import index_run, publish_run
from datasets.provenance import CodeVersion, code_version
from datasets.sim_source import RolloutLogger
from datasets.storage import Storage
from datasets.writer import RolloutInfo, rollout_path
from sim.config import RacingConfig
from sim.env import RacingEnv
from sim.errors import BadInputError
from sim.track import TRACKS
from workers.race import fly_races


@dataclass
class TaskSummary:
    task_id: str
    job: str
    controller: str
    model: str
    delay_s: float
    n: int
    successes: int
    lap_times_s: list[float] = field(default_factory=list)
    crash_reasons: dict[str, int] = field(default_factory=dict)
    rows_indexed: int = 0
    node_id: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def node_id() -> str:
    """The Ray node this runs on ("" outside Ray)."""
    try:
        import ray

        return ray.get_runtime_context().get_node_id() if ray.is_initialized() else ""
    except Exception:  # noqa: BLE001 - only informative
        return ""


def git_sha() -> str:
    """The commit of the code this worker runs (see :mod:`datasets.provenance`: workers have no ``.git``)."""
    return code_version().git_sha


ControllerFactory = Callable[[RacingEnv], Controller]


def make_controller(spec: dict[str, Any], env_config: RacingConfig, policies: dict[str, str],
                    references_dir: Path | None = None) -> tuple[ControllerFactory, RacingConfig]:
    """How to build the controller of a plan entry for an env, and the env config it must fly
    (an rl policy's observation and command rate): through the controller registry."""
    kind = controller_type(spec)
    policy = policies.get(spec["name"])
    if CONTROLLERS.get(kind).takes_policy and policy is None:
        raise BadInputError(f"no policy checkpoint resolved for controller {spec['name']!r}")
    prepared = prepare_controller(kind, name=spec["name"], params=spec.get("params"), policy_path=policy,
                                  references_dir=None if references_dir is None else str(references_dir))
    return prepared.build, prepared.fly_config(env_config)


def local_policies(store: Storage, policies: dict[str, str]) -> dict[str, str]:
    """The policies' checkpoints as local files (downloaded from an object store if they live there)."""
    return {name: str(store.fetch(path)) for name, path in policies.items()}


def controller_type(spec: dict[str, Any]) -> str:
    return entry_type(spec.get("type"), has_policy=bool(spec.get("policy")))


def track_file(config: RacingConfig) -> Path:
    return Path(config.track) if config.track.endswith((".yaml", ".yml")) else TRACKS.directory / f"{config.track}.yaml"


def pilot_name(controller: Controller) -> str:
    """Who flies: a controller's ``pilot`` (a human's name from their profile), else its name."""
    return getattr(controller, "pilot", None) or controller.name


def rollout_logger(root: Path, experiment_id: str, run_id: str, rollout_ids: list[str], env: RacingEnv,
                   controller: Controller, *, kind: str, controller_type: str, seeds: list[int],
                   attachments_json: str, code: CodeVersion | None = None, loop_signals: tuple[str, ...] = (),
                   **source: Any) -> RolloutLogger:
    """The rollout files of a batched env's rollouts (or of a flight: ``source`` names the measured
    state's signals and telemetry, ``loop_signals`` the real-time loop's, see workers.flight.session)."""
    track = env.track.spec
    code = code or code_version()
    infos = [
        RolloutInfo(experiment_id, run_id, rid, kind=kind, controller=controller.name, pilot=pilot_name(controller),
                    pilot_kind=CONTROLLERS.get(controller_type).pilot_kind, model=env.config.model, track=track.name,
                    drone=env.drone.name, seed=seed, git_sha=code.git_sha,
                    extra={"delay_s": str(env.config.physics.delay_s), **code.metadata()})
        for rid, seed in zip(rollout_ids, seeds, strict=True)
    ]
    return RolloutLogger(
        [rollout_path(root, experiment_id, run_id, info.rollout_id) for info in infos], infos, track,
        control_dt_s=env.control_dt_s, model=env.config.model,
        diagnostics=(*CONTROLLERS.get(controller_type).signals, *loop_signals),
        attachments={"spec.json": ("application/json", attachments_json.encode()),
                     "track.yaml": ("text/yaml", track_file(env.config).read_bytes())}, **source,
    )


def run_eval_task(task: dict[str, Any], storage_root: str, experiment_id: str, policies: dict[str, str],
                  *, threads: int = 1) -> dict[str, Any]:
    """Fly one evaluation task, log and index it; returns its :class:`TaskSummary` as a dict."""
    torch.set_num_threads(threads)
    store = Storage.open(storage_root)
    root = store.local
    if store.remote and CONTROLLERS.get(controller_type(task["controller"])).plan_ahead is not None:
        store.pull("references")  # what the job's plan-ahead step made (workers.planning), on another node
    env_config = RacingConfig.model_validate(task["env"])
    build, env_config = make_controller(task["controller"], env_config, local_policies(store, policies), root / "references")
    # the chunk's initial states depend only on the start seed and the chunk, so every controller
    # and model of the job flies the same starts
    env = RacingEnv(env_config, num_envs=task["count"], seed=task["start_seed"] * 1_000_003 + task["first_start"])
    controller = build(env)
    kind = controller_type(task["controller"])
    starts = range(task["first_start"], task["first_start"] + task["count"])
    logger = None
    if task.get("log_telemetry", True):
        logger = rollout_logger(root, experiment_id, task["task_id"], [f"r{k:04d}" for k in starts], env, controller,
                                kind="evaluate", controller_type=kind, seeds=list(starts),
                                attachments_json=json.dumps(task, indent=1), code=code_version(task))
    summaries = fly_races(env, controller, seed=task["start_seed"] * 1_000_003 + task["first_start"], logger=logger)
    rows = 0
    if logger is not None:
        rows = index_run(root, experiment_id, task["task_id"]).telemetry_rows
        publish_run(store, experiment_id, task["task_id"])
    crash: dict[str, int] = {}
    for s in summaries:
        if not s.success:
            reason = "timeout" if s.truncated else s.crash_reason
            crash[reason] = crash.get(reason, 0) + 1
    return TaskSummary(task["task_id"], task["job"], controller.name, env_config.model, env_config.physics.delay_s,
                       len(summaries), sum(s.success for s in summaries),
                       [t for s in summaries for t in s.lap_times_s], crash, rows, node_id()).as_dict()
