"""``python -m platform.submit SPEC``: validate, plan and run an experiment on Ray.

    python -m platform.submit examples/quickstart.yaml                 # embedded local Ray
    python -m platform.submit sweep.yaml --dry-run                     # the plan only; nothing runs
    python -m platform.submit sweep.yaml --address ray://head:10001    # a cluster (token auth)
    python -m platform.submit sweep.yaml --set jobs.ppo.total_steps=2e6
    python -m platform.submit sweep.yaml --resume quickstart-20261212-101500

Bad input exits 2 before anything is written or started; a failure while running exits 1.
"""

from __future__ import annotations

import os
import sys

# Ray reads RAY_AUTH_MODE when it is imported (and torchrl, pulled in below, may import it): a
# client of a cluster, which runs with token authentication, must set it before anything else.
if os.environ.get("RAY_ADDRESS") or any(arg == "--address" or arg.startswith("--address=") for arg in sys.argv):
    os.environ.setdefault("RAY_AUTH_MODE", "token")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import shlex  # noqa: E402
import signal  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from datasets.provenance import ENV_VAR as PROVENANCE_ENV
from datasets.provenance import capture as capture_code_version
from datasets.storage import Storage, check_id, is_remote
from platform import cli
from platform.plan import MAX_TASKS, describe, load_plan, make_plan, save_plan
from platform.runner import (
    SHIP_EXCLUDES,
    RunSettings,
    check_storage,
    done_summaries,
    experiment_dir,
    experiment_lock,
    run_plan,
    start_ray,
)
from platform.runner import Progress as RunProgress
from platform.spec import FlightJob, Spec, TrainJob, load_spec, validate
from platform.storage import finalize_experiment, open_storage
from sim.errors import BadInputError

CONNECT_TIMEOUT_S = 15.0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m platform.submit", description=__doc__.splitlines()[0])
    parser.add_argument("spec", help="experiment spec (YAML; with an object-store --storage, also its URI there)")
    parser.add_argument("--address", help="Ray cluster address (default $RAY_ADDRESS, else an embedded local Ray)")
    parser.add_argument("--storage", help="storage root (default $RACING_STORAGE or ./runs)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a spec field (jobs.<name>.<field> for a job); repeatable")
    parser.add_argument("--dry-run", action="store_true", help="print the plan and exit; starts and writes nothing")
    parser.add_argument("--resume", metavar="EXPERIMENT_ID", help="continue an experiment: finished work is kept")
    parser.add_argument("--detach", action="store_true", help="submit through the Ray Jobs API and return")
    parser.add_argument("--num-cpus", type=cli.positive_int, help="CPUs of the embedded Ray (default: all)")
    parser.add_argument("--max-tasks", type=cli.positive_int, default=MAX_TASKS,
                        help=f"the most trials, evaluation tasks and flights a spec may plan (default {MAX_TASKS:,})")
    parser.add_argument("--dashboard", action="store_true", help="start the embedded Ray's dashboard (on 127.0.0.1)")
    return parser


def _experiment_id(spec: Spec) -> str:
    return f"{spec.experiment}-{datetime.now(UTC).strftime('%Y%m%d-%H%M%S')}"


def _print_plan(console: Console, plan, spec: Spec, experiment_id: str) -> None:  # noqa: ANN001
    table = Table(title=f"plan of {experiment_id}")
    for column in ("job", "kind", "work", "resources"):
        table.add_column(column)
    for row in describe(plan, spec):
        table.add_row(*row)
    console.print(table)
    for trial in plan.trials:
        if trial.parameters or len(plan.trials) > 1:
            params = ", ".join(f"{k}={v}" for k, v in trial.parameters.items())
            console.print(f"  {trial.trial_id}: seed {trial.seed}" + (f", {params}" if params else ""))


def _summary_table(spec: Spec, summaries: dict[str, dict[str, Any]]) -> Table | None:
    rows: dict[tuple[str, str, float], list[dict[str, Any]]] = {}
    for s in summaries.values():
        if s.get("kind") == "evaluate":
            rows.setdefault((s["controller"], s["model"], s["delay_s"]), []).append(s)
    if not rows:
        return None
    table = Table(title="evaluation: success rate and lap time per controller x model")
    for column in ("controller", "model", "delay (ms)", "success", "lap time (s)", "n"):
        table.add_column(column, justify="right")
    for (controller, model, delay), parts in sorted(rows.items()):
        n = sum(p["n"] for p in parts)
        ok = sum(p["successes"] for p in parts)
        laps = [t for p in parts for t in p["lap_times_s"]]
        lap = f"{statistics.mean(laps):.2f} ± {statistics.pstdev(laps):.2f}" if laps else "-"
        table.add_row(controller, model, f"{delay * 1000:.0f}", f"{ok / n:.0%}", lap, str(n))
    return table


def _record_code_version(console: Console, plan, *, resumed: bool) -> None:  # noqa: ANN001
    """The code version (commit, dirty, diff hash) into the plan, captured here once: workers (and a
    detached driver) run from a copy without .git. A resume where git answers runs, and records,
    the code checked out now."""
    here = capture_code_version()
    if not here.known:
        return  # a detached driver on the cluster (no .git): the plan's version, captured at submission
    if resumed and plan.code_version and plan.code_version != here.as_dict():
        console.print(f"note: resuming with other code ({here.git_sha}{' dirty' if here.git_dirty else ''}) than "
                      f"the experiment started with ({plan.code_version.get('git_sha') or 'unknown'})", highlight=False)
    plan.code_version = here.as_dict()


def _store(plan, store: Storage, experiment_id: str) -> None:  # noqa: ANN001
    """The plan and the resolved spec (overrides applied) under ``experiments/<id>/``."""
    import yaml

    root = store.local

    directory = experiment_dir(root, experiment_id)
    save_plan(plan, directory)
    (directory / "spec.yaml").write_text(yaml.safe_dump(plan.spec, sort_keys=False))
    store.push(f"experiments/{experiment_id}")


def _detach(args: argparse.Namespace, console: Console, store: Storage, experiment_id: str) -> int:
    """Submit ``platform.submit --resume ID`` as a Ray job: it runs on the cluster, not in this terminal."""
    from ray.job_submission import JobSubmissionClient

    address = args.address or os.environ.get("RAY_ADDRESS")
    if not address or not address.startswith(("http://", "https://")):
        raise BadInputError("--detach needs --address http://HEAD:DASHBOARD_PORT (the Jobs API of a cluster)",
                            where="--address")
    # the job's working directory is a temporary copy: pass absolute paths (or the object store's URIs)
    spec_file = store.uri_of(f"experiments/{experiment_id}/spec.yaml")
    entry = ["python", "-m", "platform.submit", spec_file, "--address", "auto", "--storage", store.uri,
             "--resume", experiment_id]
    client = JobSubmissionClient(address)
    job = client.submit_job(entrypoint=" ".join(entry), submission_id=experiment_id,
                            runtime_env={"working_dir": str(Path(__file__).resolve().parents[1]),
                                         "excludes": [e for e in SHIP_EXCLUDES if e != "/platform/"]},
                            metadata={"experiment_id": experiment_id})
    follow = ray_command(["job", "logs", "--address", address, "--follow", job])
    console.print(f"submitted job {job} to {address}; follow it with: {follow}", highlight=False, soft_wrap=True)
    return 0


def _interpreter_dir_command(name: str) -> str:
    """A command installed next to this interpreter (the venv's), as a user in this directory types it."""
    path = Path(sys.executable).parent / name
    if not path.exists():
        return name
    return os.path.relpath(path) if path.is_relative_to(Path.cwd()) else str(path)


def ray_command(arguments: list[str]) -> str:
    """A ``ray`` CLI command to print for later: runnable as printed against a cluster with token auth
    (``RAY_AUTH_MODE=token``, and the token's path where the user keeps it elsewhere; never the token)."""
    env = ["RAY_AUTH_MODE=token"]
    if os.environ.get("RAY_AUTH_TOKEN_PATH"):
        env.append(f"RAY_AUTH_TOKEN_PATH={shlex.quote(os.environ['RAY_AUTH_TOKEN_PATH'])}")
    return " ".join([*env, shlex.join([_interpreter_dir_command("ray"), *arguments])])


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    console = cli.console()
    return cli.run(lambda: _main(args, console), console)


def _main(args: argparse.Namespace, console: Console) -> int:
    store = open_storage(args.storage)
    root = store.local
    spec_path = Path(args.spec)
    if is_remote(args.spec):  # a spec kept in the object store (a detached job's)
        spec_path = store.fetch(args.spec)
    spec, data = load_spec(spec_path, overrides=args.overrides)
    if args.resume is not None:  # "" too (an unset shell variable): refused, never a fresh experiment
        experiment_id = check_id(args.resume, "--resume")
        store.pull(f"experiments/{experiment_id}")
        directory = experiment_dir(root, experiment_id)
        plan = load_plan(directory)
        if plan.experiment_id != experiment_id:
            raise BadInputError(f"the plan is experiment {plan.experiment_id!r}'s, not {experiment_id!r}",
                                where=str(directory / "plan.json"))
        stored = validate(Spec, plan.spec, source=str(directory / "plan.json"))
        if stored != spec:
            raise BadInputError(f"the spec differs from the one experiment {experiment_id} was planned with",
                                where=str(args.spec))
        done_summaries(store, experiment_id)  # a damaged done marker is reported now, before Ray starts
    else:
        experiment_id = _experiment_id(spec)
        plan = make_plan(spec, experiment_id, data=data, source=str(args.spec), max_tasks=args.max_tasks)
    _record_code_version(console, plan, resumed=args.resume is not None)
    _print_plan(console, plan, spec, experiment_id)
    if args.dry_run:
        return 0
    address = args.address or os.environ.get("RAY_ADDRESS")
    if address:
        check_reachable(address)
    if args.detach:
        _store(plan, store, experiment_id)
        return _detach(args, console, store, experiment_id)
    with experiment_lock(store, experiment_id):  # a second driver of this experiment exits 2 here
        if args.resume is None and (experiment_dir(root, experiment_id) / "plan.json").exists():
            raise BadInputError(f"experiment {experiment_id} exists already (submitted twice in one second?): "
                                "submit again, or --resume it")
        results = _run(args, console, plan, spec, store, experiment_id, address)
        if isinstance(results, int):
            return results
        return _finish(console, store, spec, experiment_id, results)


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Refuse a cluster address whose host does not answer within ``timeout_s`` (ray.init would hang)."""
    import socket
    from urllib.parse import urlsplit

    if address in ("auto", "local"):
        return
    parts = urlsplit(address if "://" in address else f"ray://{address}")
    default_port = {"ray": 10001, "http": 80, "https": 443}.get(parts.scheme, 6379)
    try:
        host, port = parts.hostname, parts.port or default_port
    except ValueError as exc:
        raise BadInputError(f"{address!r} is not a HOST:PORT address ({exc})", where="--address") from None
    if not host:
        raise BadInputError(f"{address!r} names no host", where="--address")
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as exc:
        raise BadInputError(f"cannot reach the Ray cluster at {address} ({host}:{port}) within {timeout_s:g} s: "
                            f"{exc.strerror or exc}", where="--address") from None


def _run(args: argparse.Namespace, console: Console, plan, spec: Spec, store: Storage, experiment_id: str,
         address: str | None) -> dict[str, Any] | int:
    """The plan on Ray: its results, or an exit code."""
    logging.basicConfig(level=logging.WARNING)
    if address:
        os.environ.setdefault("RAY_AUTH_MODE", "token")  # read when ray is imported: clusters use token auth
    import ray

    stored = args.resume is not None
    sigint = None  # the handler before an interrupt's SIG_IGN, restored after the shutdown (a caller in-process)
    try:
        resources = start_ray(RunSettings(root=store, address=args.address, num_cpus=args.num_cpus, dashboard=args.dashboard,
                                          extra_env={PROVENANCE_ENV: json.dumps(plan.code_version)}))
        check_storage(store, address)
        if args.resume is None:
            _store(plan, store, experiment_id)
            stored = True
        console.print(f"experiment {experiment_id} on Ray ({resources.get('CPU', 0):g} CPUs, "
                      f"arena {resources.get('arena', 0):g})")
        return _run_with_progress(console, plan, spec, store)
    except KeyboardInterrupt:
        sigint = signal.signal(signal.SIGINT, signal.SIG_IGN)  # let the shutdown below finish: a second Ctrl-C broke it
        _interrupted(console, args, store, plan, experiment_id, stored)
        return 130
    except ray.exceptions.RayError as exc:
        cli.error(console, exc, label="failed")
        return 1
    finally:
        if ray.is_initialized():
            ray.shutdown()
        if sigint is not None:
            signal.signal(signal.SIGINT, sigint)


def resume_command(args: argparse.Namespace, store: Storage, experiment_id: str) -> str:
    """The command that continues ``experiment_id``, to print: the stored spec (overrides applied, so no
    ``--set``), the storage and the cluster spelled out, the interpreter as this one was started."""
    python = sys.executable
    if Path(python).is_relative_to(Path.cwd()):
        python = os.path.relpath(python)
    command = [python, "-m", "platform.submit", store.uri_of(f"experiments/{experiment_id}/spec.yaml"),
               "--storage", store.uri, "--resume", experiment_id]
    if args.address:
        command += ["--address", args.address]
    if args.num_cpus:
        command += ["--num-cpus", str(args.num_cpus)]
    return shlex.join(command)


def flight_line(s: dict[str, Any]) -> str:
    """One flight session's summary: its outcome, laps, loop and the trigger that ended it."""
    failsafe = s.get("failsafe") or {}
    why = (f", failsafe {failsafe['reason']} at {failsafe['t_s']:.2f} s ({failsafe.get('detail', '')}) -> "
           f"{failsafe['response']}" if failsafe else "")
    checks = f", pre-flight: {'; '.join(s['preflight'])}" if s.get("preflight") else ""
    reason = f" ({s['stop_reason']})" if s.get("stop_reason") else ""
    return (f"flight {s['task_id']}: {s['outcome']}{reason}, laps {s['laps_s']}, "
            f"{s.get('deadline_misses', 0)} deadline misses in {s.get('steps', 0)} cycles{why}{checks}")


def _interrupted(console: Console, args: argparse.Namespace, store: Storage, plan, experiment_id: str,  # noqa: ANN001
                 stored: bool) -> None:
    if not stored:
        console.print(f"interrupted before experiment {experiment_id} started; nothing was run", highlight=False)
        return
    kept = ""
    try:
        done = done_summaries(store, experiment_id)
    except Exception:  # noqa: BLE001 - an unreachable object store: say what we can
        done = {}
    for s in done.values():  # a flight the Ctrl-C stopped: its kill response and how it ended
        if s.get("kind") == "flight":
            console.print(flight_line(s), highlight=False, soft_wrap=True)
    if not store.remote:
        total = len(plan.trials) + len(plan.evaluations) + len(plan.flights)
        kept = f" ({len(done)} of {total} trials and tasks finished and kept)"
    console.print(f"interrupted: experiment {experiment_id} stopped{kept}; trials resume from their last "
                  f"checkpoint.\ncontinue with: {resume_command(args, store, experiment_id)}", highlight=False,
                  soft_wrap=True)


PIPED_PROGRESS_S = 30.0
"""When stdout is not a terminal, a progress line per trial or job at most this often (silence looks like a hang)."""


def _run_with_progress(console: Console, plan, spec: Spec, store: Storage) -> dict[str, Any]:  # noqa: ANN001
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
               TimeElapsedColumn())
    piped = not console.is_terminal
    last_line: dict[str, float] = {}

    def now_and_then(key: str, text: str, *, force: bool = False) -> None:
        """When output is piped, a plain progress line per job or trial every PIPED_PROGRESS_S at most."""
        if piped and (force or time.monotonic() - last_line.get(key, -PIPED_PROGRESS_S) >= PIPED_PROGRESS_S):
            last_line[key] = time.monotonic()
            console.print(f"{datetime.now(UTC):%H:%M:%S} {text}", soft_wrap=True)

    with Progress(*columns, console=console, transient=False, disable=piped) as bars:
        tasks: dict[str, Any] = {}

        def on_trial(trial: str, metrics: dict[str, Any]) -> None:
            job = trial.rsplit("-", 1)[0]
            key = f"trial:{trial}"
            total = spec.job(job).total_steps if isinstance(spec.job(job), TrainJob) else None
            steps = int(metrics.get("env_steps", 0))
            success = metrics.get("eval_success_rate")
            success_text = f"{success:.0%}" if isinstance(success, int | float) and success == success else "-"  # NaN: no eval yet
            info = f"eval success {success_text}  return {metrics.get('episode_return', float('nan')):.2f}"
            if key not in tasks:
                tasks[key] = bars.add_task(f"train {trial}", total=total or steps or 1, info=info)
            bars.update(tasks[key], completed=steps, info=info)
            now_and_then(key, f"train {trial}: {steps:,}" + (f" of {total:,}" if total else "") + f" env steps, {info}")

        def on_rollouts(job: str, done: int, total: int) -> None:
            key = f"eval:{job}"
            if key not in tasks:
                tasks[key] = bars.add_task(f"evaluate {job}", total=total, info="rollouts")
            bars.update(tasks[key], completed=done)
            now_and_then(key, f"evaluate {job}: {done} of {total} rollouts", force=done == total)

        def on_job(job: str, state: str) -> None:
            now_and_then(f"job:{job}", f"job {job}: {state}", force=True)

        return run_plan(plan, spec, RunSettings(root=store), RunProgress(on_trial, on_rollouts, on_job))


def _finish(console: Console, store: Storage, spec: Spec, experiment_id: str, results: dict[str, Any]) -> int:
    catalog = finalize_experiment(store, experiment_id)
    summaries = done_summaries(store, experiment_id)
    for job in spec.jobs:
        if isinstance(job, TrainJob):
            table = Table(title=f"training {job.name}")
            for column in ("trial", "env steps", "eval success", "eval lap time (s)", "best eval success", "checkpoint"):
                table.add_column(column)
            for trial_id, s in sorted(summaries.items()):
                if s.get("kind") == "train" and s.get("job") == job.name:
                    m = s["metrics"]
                    table.add_row(trial_id, f"{int(m.get('env_steps', 0)):,}", f"{m.get('eval_success_rate', float('nan')):.0%}",
                                  f"{m.get('eval_mean_lap_time_s', float('nan')):.2f}",
                                  f"{s.get('best_eval', {}).get('success_rate', float('nan')):.0%}", s["checkpoint"])
            console.print(table)
        elif isinstance(job, FlightJob):
            for s in summaries.values():
                if s.get("kind") == "flight" and s.get("job") == job.name:
                    console.print(flight_line(s), highlight=False)
    table = _summary_table(spec, {k: v for k, v in summaries.items() if v.get("kind") == "evaluate"})
    if table is not None:
        console.print(table)
    console.print(f"experiment {experiment_id} done in {results.get('_wall_s', 0):.0f} s\n"
                  f"  logs:    {store.uri_of(f'logs/{experiment_id}')}\n  catalog: {catalog}\n"
                  f"  query:   python -m platform.query --storage {store.uri} "
                  f"\"SELECT * FROM lap_times WHERE experiment_id = '{experiment_id}'\"")
    return 0


if __name__ == "__main__":
    sys.exit(main())
