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
import logging  # noqa: E402
import shlex  # noqa: E402
import signal  # noqa: E402
import statistics  # noqa: E402
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from datasets.storage import Storage, is_remote
from platform.plan import describe, load_plan, make_plan, save_plan
from platform.runner import (
    SHIP_EXCLUDES,
    RunSettings,
    check_storage,
    done_summaries,
    experiment_dir,
    run_plan,
    start_ray,
)
from platform.runner import Progress as RunProgress
from platform.spec import FlightJob, Spec, TrainJob, load_spec, validate
from platform.storage import finalize_experiment, open_storage
from sim.errors import BadInputError, RacingError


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
    parser.add_argument("--num-cpus", type=int, help="CPUs of the embedded Ray (default: all)")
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
            console.print(f"  {trial.trial_id}: seed {trial.seed}" + (f", {params}" if params else ""), highlight=False)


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
    console = Console(stderr=False, width=None if sys.stdout.isatty() else 160)
    try:
        store = open_storage(args.storage)
        root = store.local
        spec_path = Path(args.spec)
        if is_remote(args.spec):  # a spec kept in the object store (a detached job's)
            spec_path = store.fetch(args.spec)
        spec, data = load_spec(spec_path, overrides=args.overrides)
        if args.resume:
            store.pull(f"experiments/{args.resume}")
            plan = load_plan(experiment_dir(root, args.resume))
            stored = validate(Spec, plan.spec, source=str(experiment_dir(root, args.resume) / "plan.json"))
            if stored != spec:
                raise BadInputError(f"the spec differs from the one experiment {args.resume} was planned with",
                                    where=str(args.spec))
            experiment_id = args.resume
        else:
            experiment_id = _experiment_id(spec)
            plan = make_plan(spec, experiment_id, data=data, source=str(args.spec))
    except BadInputError as exc:
        console.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
        return 2
    _print_plan(console, plan, spec, experiment_id)
    if args.dry_run:
        return 0
    if args.detach:
        try:
            _store(plan, store, experiment_id)
            return _detach(args, console, store, experiment_id)
        except BadInputError as exc:
            console.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
            return 2
    logging.basicConfig(level=logging.WARNING)
    if args.address or os.environ.get("RAY_ADDRESS"):
        os.environ.setdefault("RAY_AUTH_MODE", "token")  # read when ray is imported: clusters use token auth
    import ray

    stored = bool(args.resume)
    try:
        resources = start_ray(RunSettings(root=store, address=args.address, num_cpus=args.num_cpus, dashboard=args.dashboard))
        check_storage(store, args.address or os.environ.get("RAY_ADDRESS"))
        if not args.resume:
            _store(plan, store, experiment_id)
            stored = True
        console.print(f"experiment {experiment_id} on Ray ({resources.get('CPU', 0):g} CPUs, "
                      f"arena {resources.get('arena', 0):g})", highlight=False)
        results = _run_with_progress(console, plan, spec, store)
    except BadInputError as exc:
        console.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
        return 2
    except KeyboardInterrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # let the shutdown below finish: a second Ctrl-C broke it
        _interrupted(console, args, store, plan, experiment_id, stored)
        return 130
    except (RacingError, ray.exceptions.RayError) as exc:
        console.print(f"[red]failed:[/red] {exc}", highlight=False, soft_wrap=True)
        return 1
    finally:
        if ray.is_initialized():
            ray.shutdown()
    _finish(console, store, spec, experiment_id, results)
    return 0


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


def _interrupted(console: Console, args: argparse.Namespace, store: Storage, plan, experiment_id: str,  # noqa: ANN001
                 stored: bool) -> None:
    if not stored:
        console.print(f"interrupted before experiment {experiment_id} started; nothing was run", highlight=False)
        return
    kept = ""
    if not store.remote:
        total = len(plan.trials) + len(plan.evaluations) + len(plan.flights)
        kept = f" ({len(done_summaries(store, experiment_id))} of {total} trials and tasks finished and kept)"
    console.print(f"interrupted: experiment {experiment_id} stopped{kept}; trials resume from their last "
                  f"checkpoint.\ncontinue with: {resume_command(args, store, experiment_id)}", highlight=False,
                  soft_wrap=True)


def _run_with_progress(console: Console, plan, spec: Spec, store: Storage) -> dict[str, Any]:  # noqa: ANN001
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
               TimeElapsedColumn())
    with Progress(*columns, console=console, transient=False, disable=not console.is_terminal) as bars:
        tasks: dict[str, Any] = {}

        def on_trial(trial: str, metrics: dict[str, Any]) -> None:
            job = trial.rsplit("-", 1)[0]
            key = f"trial:{trial}"
            total = spec.job(job).total_steps if isinstance(spec.job(job), TrainJob) else None
            steps = int(metrics.get("env_steps", 0))
            info = f"success {metrics.get('eval_success_rate', float('nan')):.0%}  return {metrics.get('episode_return', float('nan')):.2f}"
            if key not in tasks:
                tasks[key] = bars.add_task(f"train {trial}", total=total or steps or 1, info=info)
            bars.update(tasks[key], completed=steps, info=info)
            if not console.is_terminal:
                logging.getLogger("platform.submit").info("%s: %d steps, %s", trial, steps, info)

        def on_rollouts(job: str, done: int, total: int) -> None:
            key = f"eval:{job}"
            if key not in tasks:
                tasks[key] = bars.add_task(f"evaluate {job}", total=total, info="rollouts")
            bars.update(tasks[key], completed=done)

        def on_job(job: str, state: str) -> None:
            if not console.is_terminal:
                console.print(f"job {job}: {state}", highlight=False)

        return run_plan(plan, spec, RunSettings(root=store), RunProgress(on_trial, on_rollouts, on_job))


def _finish(console: Console, store: Storage, spec: Spec, experiment_id: str, results: dict[str, Any]) -> None:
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
                    console.print(f"flight {s['task_id']}: {s['outcome']}, laps {s['laps_s']}, "
                                  f"{s['deadline_misses']} deadline misses", highlight=False)
    table = _summary_table(spec, {k: v for k, v in summaries.items() if v.get("kind") == "evaluate"})
    if table is not None:
        console.print(table)
    console.print(f"experiment {experiment_id} done in {results.get('_wall_s', 0):.0f} s\n"
                  f"  logs:    {store.uri_of(f'logs/{experiment_id}')}\n  catalog: {catalog}\n"
                  f"  query:   python -m platform.query --storage {store.uri} "
                  f"\"SELECT * FROM lap_times WHERE experiment_id = '{experiment_id}'\"", highlight=False)


if __name__ == "__main__":
    sys.exit(main())
