"""``python -m platform.status [EXPERIMENT_ID]``: experiments and their jobs, from the index and the plans.

Without an id: one line per experiment (runs, rollouts, kinds, planned work done). With an id: its
jobs with the trials / tasks finished and their results so far.
"""

from __future__ import annotations

import argparse
import sys

from rich.console import Console
from rich.table import Table

from datasets.catalog import connect, run_query
from datasets.storage import check_id
from platform import cli
from platform.plan import load_plan
from platform.runner import done_summaries, experiment_dir
from platform.storage import open_storage, sync_index
from sim.errors import BadInputError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m platform.status", description=__doc__.splitlines()[0])
    parser.add_argument("experiment", nargs="?", help="an experiment id (default: list them all)")
    parser.add_argument("--storage", help="storage root (default $RACING_STORAGE or ./runs)")
    args = parser.parse_args(argv)
    console = cli.console()
    return cli.run(lambda: _main(args, console), console)


def _main(args: argparse.Namespace, console: Console) -> int:
    store = open_storage(args.storage)
    if args.experiment is not None:
        check_id(args.experiment, "EXPERIMENT_ID")
    if store.remote:  # plans, done markers and the index, into the mirror
        store.pull("experiments")
        sync_index(store)
    root = store.local
    if args.experiment is None:
        return _list(console, root, store.uri)
    return _one(console, root, args.experiment, store.uri)


def _indexed(root, experiment_id: str | None = None) -> dict[str, dict]:  # noqa: ANN001
    if not (root / "index" / "experiments").exists():
        return {}
    con = connect(root)
    where = f"WHERE experiment_id = '{experiment_id.replace(chr(39), chr(39) * 2)}'" if experiment_id else ""
    table = run_query(con, f"SELECT experiment_id, n_runs, n_rollouts, kinds FROM experiments {where} ORDER BY experiment_id")
    return {row["experiment_id"]: row for row in table.to_pylist()}


def _list(console: Console, root, name: str) -> int:  # noqa: ANN001
    indexed = _indexed(root)
    planned = sorted(p.name for p in (root / "experiments").iterdir() if p.is_dir() and (p / "plan.json").exists()
                     ) if (root / "experiments").is_dir() else []
    names = sorted(set(indexed) | set(planned))
    if not names:
        console.print(f"no experiments under {name}", highlight=False)
        return 0
    damaged: list[str] = []
    table = Table(title=f"experiments in {name}")
    for column in ("experiment", "runs", "rollouts", "kinds", "planned work done"):
        table.add_column(column)
    for name in names:
        row = indexed.get(name, {})
        progress = "-"
        if name in planned:
            try:
                plan = load_plan(experiment_dir(root, name))
                total = len(plan.trials) + len(plan.evaluations) + len(plan.flights)
                progress = f"{len(done_summaries(root, name))}/{total}"
            except BadInputError as exc:  # one damaged experiment does not hide the others
                progress = "damaged (below)"
                damaged.append(str(exc))
        table.add_row(name, str(row.get("n_runs", 0)), str(row.get("n_rollouts", 0)), row.get("kinds", "") or "", progress)
    console.print(table)
    for problem in damaged:
        cli.error(console, problem)
    return 2 if damaged else 0


def _one(console: Console, root, experiment_id: str, name: str) -> int:  # noqa: ANN001
    directory = experiment_dir(root, experiment_id)
    indexed = _indexed(root, experiment_id)
    if not directory.is_dir() and not indexed:
        raise BadInputError(f"no experiment {experiment_id!r} under {name}", where="EXPERIMENT_ID")
    done = done_summaries(root, experiment_id)
    table = Table(title=f"experiment {experiment_id}")
    for column in ("job", "kind", "done", "result so far"):
        table.add_column(column)
    if directory.is_dir():
        plan = load_plan(directory)
        for job in plan.spec["jobs"]:
            name, kind = job["name"], job["kind"]
            items = {"train": [t.trial_id for t in plan.trials_of(name)], "evaluate": [t.task_id for t in plan.tasks_of(name)],
                     "flight": [f.task_id for f in plan.flights_of(name)]}[kind]
            finished = [done[i] for i in items if i in done]
            table.add_row(name, kind, f"{len(finished)}/{len(items)}", _result(kind, finished))
    console.print(table)
    if indexed:
        row = indexed[experiment_id]
        console.print(f"index: {row['n_runs']} runs, {row['n_rollouts']} rollouts ({row['kinds']})", highlight=False)
    return 0


def _result(kind: str, finished: list[dict]) -> str:
    if not finished:
        return "-"
    if kind == "train":
        best = max((f["metrics"].get("eval_success_rate", 0.0) for f in finished), default=0.0)
        return f"best eval success {best:.0%}"
    if kind == "evaluate":
        n = sum(f["n"] for f in finished)
        return f"{sum(f['successes'] for f in finished)}/{n} rollouts finished"
    return ", ".join(f["outcome"] for f in finished)


if __name__ == "__main__":
    sys.exit(main())
