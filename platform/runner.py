"""Running a plan on Ray (driver side): Tune for training sweeps, tasks for evaluations and flights.

Only the driver lives here; everything that runs remotely is a plain function of ``workers/``
wrapped with ``ray.remote`` at call time, and code is shipped with a ``working_dir`` that
excludes ``/platform/`` (see docs/ARCHITECTURE.md, the name trap), so workers import the stdlib ``platform``.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datasets.storage import Storage, check_id, is_remote, path_under
from platform import local_ray
from platform.plan import EvalTaskPlan, FlightPlan, Plan, TrialPlan
from platform.spec import EvaluateJob, FlightJob, Spec, TrainJob
from sim.errors import BadInputError, InfrastructureError, RacingError

log = logging.getLogger(__name__)
REPO_ROOT = Path(__file__).resolve().parents[1]
SHIP_EXCLUDES = ["/platform/", "/.venv/", "/.git/", "/runs/", "*.mcap", "*.parquet", "*.duckdb", "*.pt", "*.rrd",
                 "__pycache__/", "/.pytest_cache/", "/benchmarks/results/"]


LOCK_FILE = ".driver.lock"  # a dot name: never published to an object store


class JobFailedError(RacingError):
    """Work of a job errored or never finished: the experiment is not done (exit 1)."""


class ExperimentLockedError(BadInputError):
    """Another driver runs this experiment now."""


def experiment_dir(root: Path, experiment_id: str) -> Path:
    """``<root>/experiments/<id>``: the id checked, the folder inside the root."""
    return path_under(root, "experiments", check_id(experiment_id))


def done_dir(root: Path, experiment_id: str) -> Path:
    return experiment_dir(root, experiment_id) / "done"


@contextlib.contextmanager
def experiment_lock(root: Storage | Path, experiment_id: str) -> Iterator[Path]:
    """Hold the experiment's driver lock (``experiments/<id>/.driver.lock``, fcntl.flock) while the
    block runs: a second driver of the same experiment (``--resume`` while the first runs) is
    refused with the holder's PID. The kernel drops the lock when its holder dies, so a crashed
    driver never leaves the experiment locked. Only drivers on this machine (or on a shared
    filesystem with working flock) see it; an object store's mirror is local to each machine."""
    directory = experiment_dir(Storage.of(root).local, experiment_id)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            raise ExperimentLockedError(
                f"experiment {experiment_id} is being run by another driver (PID {holder}); wait for it to end, "
                f"or stop it and run --resume {experiment_id} again", where=str(path)) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield path
    finally:
        os.close(fd)  # releases the lock (the file stays: removing it would race with a new holder)


def mark_done(root: Storage | Path, experiment_id: str, task_id: str, summary: dict[str, Any]) -> None:
    store = Storage.of(root)
    check_id(task_id, "task id")
    directory = done_dir(store.local, experiment_id)
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / f".{task_id}.json.tmp"
    tmp.write_text(json.dumps(summary))
    tmp.replace(directory / f"{task_id}.json")
    store.push(f"experiments/{experiment_id}/done/{task_id}.json")


def done_summaries(root: Storage | Path, experiment_id: str) -> dict[str, dict[str, Any]]:
    store = Storage.of(root)
    store.pull(f"experiments/{experiment_id}/done", delete=True)
    directory = done_dir(store.local, experiment_id)
    if not directory.is_dir():
        return {}
    summaries = {}
    for path in sorted(directory.glob("*.json")):
        try:
            summary = json.loads(path.read_bytes())
        except (OSError, ValueError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
            summary = exc
        if not isinstance(summary, dict):
            exc = summary if isinstance(summary, Exception) else f"not a JSON object: {type(summary).__name__}"
            raise BadInputError(f"the done marker of task {path.stem} is damaged ({exc}); delete it and the task "
                                f"runs again at the next --resume {experiment_id}", where=str(path)) from None
        summaries[path.stem] = summary
    return summaries


@dataclass
class Progress:
    """What the CLI shows; the runner calls these as work advances."""

    on_trial: Callable[[str, dict[str, Any]], None] = lambda trial, metrics: None
    on_rollouts: Callable[[str, int, int], None] = lambda job, done, total: None
    on_job: Callable[[str, str], None] = lambda job, state: None


@dataclass
class RunSettings:
    root: Storage | Path | str
    """The storage root: a local folder or an object store (normalised to a Storage)."""
    address: str | None = None
    num_cpus: int | None = None
    max_in_flight: int = 0  # evaluation tasks in flight (0: CPUs of the cluster + 1)
    dashboard: bool = False  # the embedded Ray's dashboard (always bound to 127.0.0.1)
    tune_quiet: bool = True
    extra_env: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.root = Storage.of(self.root)

    @property
    def store(self) -> Storage:
        assert isinstance(self.root, Storage)
        return self.root


def start_ray(settings: RunSettings) -> dict[str, Any]:
    """Embedded local Ray (with ``arena: 1``) or a connection to a cluster; returns the cluster's resources."""
    import ray

    runtime_env = {"working_dir": str(REPO_ROOT), "excludes": SHIP_EXCLUDES,
                   "env_vars": {"RAY_TRAIN_ENABLE_V2_MIGRATION_WARNINGS": "0", "RAY_CHDIR_TO_TRIAL_DIR": "0",
                                **settings.extra_env}}
    address = settings.address or os.environ.get("RAY_ADDRESS")
    # SHIP_EXCLUDES names .git, .venv and __pycache__ itself: without this, Ray warns at every run that
    # its own default excludes (the same directories plus venv/) "are now ignored by default"
    os.environ.setdefault("RAY_OVERRIDE_RUNTIME_ENV_DEFAULT_EXCLUDES", "venv")
    # inside a Ray job (--detach) the job's runtime env ships platform/: ours, which excludes it, wins
    os.environ.setdefault("RAY_OVERRIDE_JOB_RUNTIME_ENV", "1")
    if address:
        os.environ.setdefault("RAY_AUTH_MODE", "token")  # clusters run with token authentication
        try:
            ray.init(address=address, runtime_env=runtime_env, log_to_driver=False, logging_level=logging.WARNING)
        except ConnectionError as exc:
            raise InfrastructureError(f"cannot connect to the Ray cluster at {address}: {exc}") from exc
    else:  # an instance of its own, on loopback only, token auth, a private temp dir (see platform/local_ray.py)
        local_ray.prepare_environment()
        local_ray.check_token_auth()
        temp_dir = local_ray.ray_temp_dir()
        try:
            with local_ray.own_agent_port():
                ray.init(address="local", num_cpus=settings.num_cpus or os.cpu_count(), resources={"arena": 1},
                         include_dashboard=settings.dashboard, dashboard_host=local_ray.LOOPBACK,
                         _node_ip_address=local_ray.LOOPBACK, _temp_dir=str(temp_dir), runtime_env=runtime_env,
                         log_to_driver=False, logging_level=logging.WARNING, configure_logging=True)
        except Exception as exc:  # Ray raises bare Exceptions ("The current node timed out during startup")
            if ray.is_initialized():
                ray.shutdown()
            load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
            raise InfrastructureError(f"the embedded Ray did not start: {exc} (load average {load:.1f} on "
                                      f"{os.cpu_count()} cores; its logs: {temp_dir}/session_latest/logs)") from exc
    return ray.cluster_resources()


def check_storage(root: Storage | Path, address: str | None) -> None:
    """Refuse a node-local storage root for a cluster whose nodes live on other machines."""
    import ray

    store = Storage.of(root)
    if not address or store.remote:  # an object store is seen by every node
        return
    root = store.local
    alive = [n for n in ray.nodes() if n.get("Alive")]
    hosts = {n.get("NodeManagerAddress") for n in alive}
    if len(hosts) <= 1:
        return  # one machine: every node sees the same disk
    if _on_shared_filesystem(root):
        return
    raise BadInputError(f"storage {root} is on a local disk but the cluster spans {len(hosts)} machines; "
                        "use a shared path (NFS)", where="--storage")


def _on_shared_filesystem(path: Path) -> bool:
    shared = ("nfs", "nfs4", "cifs", "smb3", "lustre", "gpfs", "beegfs", "glusterfs", "fuse.sshfs", "ceph", "fuse.juicefs")
    path = path.resolve()
    best, kind = "", ""
    try:
        for line in Path("/proc/mounts").read_text().splitlines():
            parts = line.split()
            if len(parts) >= 3 and str(path).startswith(parts[1]) and len(parts[1]) > len(best):
                best, kind = parts[1], parts[2]
    except OSError:
        return False
    return kind in shared


# -- training ---------------------------------------------------------------------------------------


def run_training_job(plan: Plan, job: TrainJob, settings: RunSettings, progress: Progress) -> dict[str, dict[str, Any]]:
    """Run the job's unfinished trials on Tune; returns every trial's result (finished ones included)."""
    from ray import tune

    from workers.tune_trial import finished_result, train_trial

    store = settings.store
    trials = plan.trials_of(job.name)
    payloads = [_trial_payload(plan, job, t, store) for t in trials]
    results = {p["trial_id"]: r for p in payloads if (r := finished_result(p)) is not None}
    todo = [p for p in payloads if p["trial_id"] not in results]
    if todo:
        sweep = job.sweep
        metric = sweep.metric if sweep else None
        scheduler = None
        if sweep is not None and sweep.early_stop is not None and metric is not None:
            from ray.tune.schedulers import ASHAScheduler

            iterations = max(1, max(t.config["total_env_steps"] // (t.config["ppo"]["num_envs"] * t.config["ppo"]["rollout_steps"])
                                    for t in trials))
            scheduler = ASHAScheduler(metric=metric.name, mode="max" if metric.goal == "maximize" else "min",
                                      grace_period=sweep.early_stop.grace_iterations,
                                      reduction_factor=sweep.early_stop.reduction_factor,
                                      max_t=iterations + 1)  # past the end: a trial that runs its budget finishes itself
        os.environ.setdefault("TUNE_GLOBAL_CHECKPOINT_S", "1")
        # Ctrl-C must reach us as KeyboardInterrupt: Tune's own handler ends fit() "gracefully", and its
        # cut-short trials then looked like trials the scheduler stopped (recorded done, never resumed)
        os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"
        # Tune's console output (its configuration box, "View detailed results", the TensorBoard hint)
        # is the new output engine's; the legacy one at verbose=0 prints nothing: our progress is ours
        os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
        by_id = {p["trial_id"]: p for p in todo}
        _PROGRESS["current"] = progress
        tune_path, tune_filesystem = store.tune_storage("tune")

        tuner = tune.Tuner(
            tune.with_resources(train_trial, {"cpu": job.resources.cpus}),
            param_space={"trial": tune.grid_search(list(by_id.values()))},
            tune_config=tune.TuneConfig(
                scheduler=scheduler,
                max_concurrent_trials=sweep.budget.max_concurrent_trials if sweep else None,
                time_budget_s=sweep.budget.time_s if sweep else None,
                trial_dirname_creator=lambda t: t.config["trial"]["trial_id"],
                trial_name_creator=lambda t: t.config["trial"]["trial_id"],
            ),
            run_config=tune.RunConfig(name=f"{plan.experiment_id}-{job.name}", storage_path=tune_path,
                                      storage_filesystem=tune_filesystem, verbose=0, callbacks=[_progress_callback()],
                                      failure_config=tune.FailureConfig(max_failures=2)),
        )
        fit_started = time.monotonic()
        try:
            grid = tuner.fit()
        except KeyboardInterrupt:
            for p in todo:  # the trials that finished before the interrupt are kept
                r = finished_result(p)
                if r is not None:
                    mark_done(store, plan.experiment_id, p["trial_id"], {"kind": "train", "job": job.name, **r})
            raise

        def checkpoint_of(trial_id: str) -> str:
            return store.uri_of(f"checkpoints/{plan.experiment_id}/{trial_id}/checkpoint.pt")

        budget_s = sweep.budget.time_s if sweep else None
        budget_spent = budget_s is not None and time.monotonic() - fit_started >= 0.95 * budget_s
        finished, failures, unrun = trial_outcomes([p["trial_id"] for p in todo], list(grid),
                                                   lambda trial_id: finished_result(by_id[trial_id]), checkpoint_of,
                                                   budget_spent=budget_spent)
        if unrun:
            log.warning("training job %s: the time budget (%s s) ran out before %s reported", job.name, budget_s, unrun)
            progress.on_job(job.name, f"the time budget ({budget_s:g} s) ran out before {', '.join(unrun)} reported "
                                      f"a result: nothing of them is kept (--resume runs them)")
        for result in finished.values():  # a trial the scheduler stopped has no result file of its own
            result.setdefault("code_version", plan.code_version)
        results.update(finished)
    else:
        failures = {}
    for trial_id, result in results.items():
        mark_done(store, plan.experiment_id, trial_id, {"kind": "train", "job": job.name, **result})
    if failures:
        raise JobFailedError(f"training job {job.name!r}: {len(failures)} of {len(trials)} trial(s) did not finish: "
                             + "; ".join(f"{t} ({why})" for t, why in sorted(failures.items()))
                             + f"; the finished ones are kept: fix the cause and run --resume {plan.experiment_id}")
    return results


def trial_outcomes(trial_ids: list[str], grid: list[Any], finished_result: Callable[[str], dict[str, Any] | None],
                   checkpoint_of: Callable[[str], str], *, budget_spent: bool = False,
                   ) -> tuple[dict[str, dict[str, Any]], dict[str, str], list[str]]:
    """What Tune left of each trial: ``(results, failures, unrun)``. A trial is a result when its
    worker wrote its result, or when the scheduler or the budget stopped it after it reported (its
    last checkpoint counts); a trial that errored is a failure with the reason; one that never
    reported is a failure too, unless the job's time budget ran out (``budget_spent``): then it is
    ``unrun`` (the user's budget stopped it, not a fault; nothing of it is kept, --resume runs it).
    Tune gives a trial that never reported an error of its own, a FileNotFoundError "Could not fetch
    metrics" (Ray 2.60)."""
    by_trial = {}
    for result in grid:
        metrics = result.metrics or {}
        trial_id = metrics.get("trial") or (result.config or {}).get("trial", {}).get("trial_id")
        if trial_id is not None:
            by_trial[trial_id] = result
    results, failures, unrun = {}, {}, []
    for trial_id in trial_ids:
        done = finished_result(trial_id)
        result = by_trial.get(trial_id)
        never_reported = result is None or (result.error is None and not result.metrics) or (
            isinstance(result.error, FileNotFoundError) and "Could not fetch metrics" in str(result.error))
        if done is not None:
            results[trial_id] = done
        elif never_reported and budget_spent:
            unrun.append(trial_id)
        elif result is not None and result.error is not None:
            log.warning("trial %s failed: %s", trial_id, result.error)
            lines = str(result.error).strip().splitlines()
            failures[trial_id] = (lines[-1] if lines else type(result.error).__name__)[:300]
        elif result is not None and result.metrics and result.metrics.get("trial") == trial_id:
            results[trial_id] = {"trial_id": trial_id, "stopped": True, "checkpoint": checkpoint_of(trial_id),
                                 "metrics": {k: v for k, v in result.metrics.items() if isinstance(v, int | float)}}
        else:
            failures[trial_id] = "never reported a result (not started, or stopped before its first report)"
    return results, failures, unrun


_PROGRESS: dict[str, Progress] = {}  # the driver's progress display, out of what Tune pickles


def _progress_callback():  # noqa: ANN202 - a ray.tune.Callback, built where ray is imported
    from ray import tune

    global _ProgressCallback  # noqa: PLW0603 - one class per process, defined on first use
    if "_ProgressCallback" not in globals():
        class _ProgressCallback(tune.Callback):
            def on_trial_result(self, iteration, trials, trial, result, **info):  # noqa: ANN001, ARG002
                hook = _PROGRESS.get("current")
                if hook is not None:
                    hook.on_trial(result.get("trial", trial.trial_id), result)

        globals()["_ProgressCallback"] = _ProgressCallback
    return globals()["_ProgressCallback"]()


def _trial_payload(plan: Plan, job: TrainJob, trial: TrialPlan, store: Storage) -> dict[str, Any]:
    return {"trial_id": trial.trial_id, "config": trial.config, "storage_root": store.uri,
            "experiment_id": plan.experiment_id, "checkpoint_every": job.checkpoint_every, "cpus": job.resources.cpus,
            "code_version": plan.code_version}


def select_policy(plan: Plan, spec: Spec, job_name: str, select: str, root: Storage | Path,
                  snapshot: str = "best_eval", seed: int | None = None) -> str:
    """The checkpoint of a training job's best (or last) trial, among those of ``seed`` if given:
    its best-evaluated policy or its final one."""
    job = spec.job(job_name)
    assert isinstance(job, TrainJob)
    store = Storage.of(root)
    done = done_summaries(store, plan.experiment_id)
    trials = [t for t in plan.trials_of(job_name) if t.trial_id in done and store.exists(done[t.trial_id]["checkpoint"])
              and (seed is None or t.seed == seed)]
    if not trials:
        of_seed = "" if seed is None else f" for seed {seed}"
        raise InfrastructureError(f"training job {job_name!r} left no checkpoint{of_seed}")
    def policy_of(summary: dict[str, Any]) -> str:
        best = summary.get("best_policy")
        return best if snapshot == "best_eval" and best and store.exists(best) else summary["checkpoint"]

    if select == "last":
        return policy_of(done[trials[-1].trial_id])
    metric = job.sweep.metric if job.sweep else None
    name, sign = (metric.name, 1 if metric.goal == "maximize" else -1) if metric else ("eval_success_rate", 1)

    def score(t: TrialPlan) -> float:
        summary = done[t.trial_id]
        value = summary["metrics"].get(name)
        if snapshot == "best_eval" and name.startswith("eval_") and summary.get("best_eval"):
            value = summary["best_eval"].get(name.removeprefix("eval_"), value)
        return sign * value if isinstance(value, int | float) else float("-inf")
    return policy_of(done[max(trials, key=score).trial_id])


def resolve_policies(plan: Plan, spec: Spec, controllers: list[dict[str, Any]], root: Storage | Path) -> dict[str, str]:
    policies = {}
    for c in controllers:
        ref = c.get("policy")
        if not ref:
            continue
        if ref.get("checkpoint"):
            given = ref["checkpoint"]
            policies[c["name"]] = given if is_remote(given) else str(Path(given).resolve())
        else:
            policies[c["name"]] = select_policy(plan, spec, ref["from_job"], ref.get("select", "best"), root,
                                                ref.get("snapshot", "best_eval"), ref.get("seed"))
    return policies


# -- evaluations and flights ------------------------------------------------------------------------------


def run_plan_ahead(plan: Plan, job_name: str, items: list[EvalTaskPlan] | list[FlightPlan], settings: RunSettings,
                   progress: Progress) -> list[dict[str, Any]]:
    """The plan-ahead step (controllers.registry, workers.planning) of every controller of a job whose
    type has one (mpc, mpcc: plan the reference), once per controller entry and track and drone,
    as Ray tasks, before the job's tasks (``items``: those still to run) build their controllers;
    returns what the steps made. A step that fails fails the job before any of its tasks starts."""
    import ray

    from controllers.registry import CONTROLLERS, entry_type
    from workers.planning import run_plan_ahead as plan_ahead_task

    wanted: dict[tuple[str, str, str], dict[str, Any]] = {}
    for item in items:
        controller = item.controller
        if CONTROLLERS.get(entry_type(controller.get("type"), has_policy=bool(controller.get("policy")))).plan_ahead is None:
            continue
        key = (controller["name"], item.env["track"], item.env["drone"])
        wanted.setdefault(key, {"controller": controller, "env": item.env, "code_version": plan.code_version})
    if not wanted:
        return []
    progress.on_job(job_name, f"planning ahead for {', '.join(sorted({k[0] for k in wanted}))}")
    remote = ray.remote(num_cpus=1, max_retries=3, retry_exceptions=[InfrastructureError])(plan_ahead_task)
    pending = {remote.remote(task, settings.store.uri): key for key, task in wanted.items()}
    results, failures = [], []
    for ref, (name, track, drone) in pending.items():
        try:
            results.append(ray.get(ref))
        except ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None) or exc
            failures.append(f"controller {name!r} on {track} with {drone}: {type(cause).__name__}: {cause}")
    if failures:
        raise JobFailedError(f"job {job_name!r}: the plan-ahead step failed, no task of the job ran: " + "; ".join(failures)
                             + "; change the controller's params (planner) or the track and submit again")
    for result in results:
        if result.get("path"):
            log.info("job %s: %s %s (%s)", job_name, "found" if result.get("cache_hit") else "planned", result["path"],
                     result.get("controller"))
    return results


def run_evaluation_job(plan: Plan, spec: Spec, job: EvaluateJob, settings: RunSettings, progress: Progress) -> list[dict[str, Any]]:
    import ray

    from workers.evaluate import run_eval_task

    store = settings.store
    tasks = plan.tasks_of(job.name)
    done = done_summaries(store, plan.experiment_id)
    policies = resolve_policies(plan, spec, [c.model_dump(mode="json") for c in job.controllers], store)
    summaries = [done[t.task_id] for t in tasks if t.task_id in done]
    todo = [t for t in tasks if t.task_id not in done]
    total = sum(t.count for t in tasks)
    finished = sum(s["n"] for s in summaries)
    run_plan_ahead(plan, job.name, todo, settings, progress)
    progress.on_rollouts(job.name, finished, total)
    remote = ray.remote(num_cpus=1, max_retries=3, retry_exceptions=[InfrastructureError])(run_eval_task)
    limit = settings.max_in_flight or int(ray.cluster_resources().get("CPU", 1)) + 1
    pending: dict[Any, EvalTaskPlan] = {}
    queue = list(todo)
    root_s = store.uri
    while queue or pending:
        while queue and len(pending) < limit:
            task = queue.pop(0)
            ref = remote.remote(_task_dict(task, plan), root_s, plan.experiment_id, policies)
            pending[ref] = task
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            task = pending.pop(ref)
            summary = ray.get(ref)
            mark_done(store, plan.experiment_id, task.task_id, {"kind": "evaluate", **summary})
            summaries.append(summary)
            finished += summary["n"]
            progress.on_rollouts(job.name, finished, total)
    return summaries


def _task_dict(task: EvalTaskPlan | FlightPlan, plan: Plan) -> dict[str, Any]:
    return {**task.__dict__, "code_version": plan.code_version}  # workers have no .git to ask


def run_flight_job(plan: Plan, spec: Spec, job: FlightJob, settings: RunSettings, progress: Progress) -> list[dict[str, Any]]:
    import ray

    from workers.flight.session import run_flight

    store = settings.store
    done = done_summaries(store, plan.experiment_id)
    out = []
    policies = resolve_policies(plan, spec, [job.controller.model_dump(mode="json")], store)
    # flights hold the arena (one at a time, only on the node that owns it) and are never retried
    run_plan_ahead(plan, job.name, [f for f in plan.flights_of(job.name) if f.task_id not in done], settings, progress)
    remote = ray.remote(num_cpus=1, resources={"arena": 1}, max_retries=0)(run_flight)
    for flight in plan.flights_of(job.name):
        if flight.task_id in done:
            out.append(done[flight.task_id])
            continue
        progress.on_job(job.name, "flying")
        ref = remote.remote(_task_dict(flight, plan), store.uri, plan.experiment_id, policies)
        try:
            summary = ray.get(ref)
        except KeyboardInterrupt:
            # the session's kill switch: cancelling raises KeyboardInterrupt inside the task, whose
            # supervisor then commands its kill response (workers.flight.session), logs and indexes
            # the session and returns its summary (outcome "failsafe: kill")
            ray.cancel(ref)
            try:
                summary = ray.get(ref, timeout=30)
            except Exception as exc:  # noqa: BLE001 - cancelled before it could answer
                log.warning("flight %s cancelled: %s", flight.task_id, exc)
                summary = None
            if isinstance(summary, dict):
                # it flew: its log and index rows are kept, and a resume must not fly it again over
                # the same names (a flight is never retried); the interrupted message prints it
                mark_done(store, plan.experiment_id, flight.task_id, {"kind": "flight", **summary})
            raise
        mark_done(store, plan.experiment_id, flight.task_id, {"kind": "flight", **summary})
        out.append(summary)
    return out


def run_plan(plan: Plan, spec: Spec, settings: RunSettings, progress: Progress) -> dict[str, Any]:
    """Every job in order (each after the jobs it depends on); returns their results by job name."""
    results: dict[str, Any] = {}
    started = time.perf_counter()
    for job in spec.jobs:
        progress.on_job(job.name, "running")
        if isinstance(job, TrainJob):
            results[job.name] = run_training_job(plan, job, settings, progress)
        elif isinstance(job, EvaluateJob):
            results[job.name] = run_evaluation_job(plan, spec, job, settings, progress)
        else:
            results[job.name] = run_flight_job(plan, spec, job, settings, progress)
        progress.on_job(job.name, "done")
    results["_wall_s"] = time.perf_counter() - started
    return results
