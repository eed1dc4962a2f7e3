"""``python -m platform.index``: bring the Parquet index and the DuckDB catalog up to date with the logs.

    python -m platform.index                # index the runs that changed
    python -m platform.index --rebuild      # recreate the whole index from the MCAP files
    python -m platform.index --compact EXP  # merge a finished experiment's fragments into one file per table
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

from rich.console import Console

from datasets.catalog import build_catalog
from datasets.compaction import compact
from datasets.indexer import index
from datasets.storage import check_id, path_under
from platform import cli
from platform.storage import open_storage
from sim.errors import BadInputError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m platform.index", description=__doc__.splitlines()[0])
    parser.add_argument("--storage", help="storage root (default $RACING_STORAGE or ./runs)")
    parser.add_argument("--rebuild", action="store_true", help="recreate the whole index from the logs")
    parser.add_argument("--experiment", action="append", help="only this experiment (repeatable)")
    parser.add_argument("--compact", action="append", metavar="EXPERIMENT",
                        help="after indexing, compact this experiment's fragments (repeatable)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    return cli.run(lambda: _main(args, cli.console()), cli.console(stderr=True))


def _main(args: argparse.Namespace, console: Console) -> int:
    for option, ids in (("--experiment", args.experiment), ("--compact", args.compact)):
        for experiment in ids or []:
            check_id(experiment, option)
    store = open_storage(args.storage)
    root = store.local
    if store.remote:  # index in the mirror: the logs (of the chosen experiments), the references and the index
        store.pull(*([f"logs/{e}" for e in args.experiment] if args.experiment else ["logs"]), "references")
        store.pull("index", delete=True)
    if not (root / "logs").is_dir() and not (root / "references").is_dir():
        raise BadInputError(f"no logs under {store.uri_of('logs')} and no planned references under {store.uri_of('references')}")
    unknown = [e for e in args.compact or [] if not path_under(root, "logs", e).is_dir()]
    if unknown:  # refused before anything is indexed
        raise BadInputError(f"no experiment {unknown[0]!r} under {root}/logs", where="--compact")
    started = time.perf_counter()
    report = index(root, experiments=args.experiment, rebuild=args.rebuild)
    for experiment in args.compact or []:
        files = compact(root, experiment)
        console.print(f"compacted {experiment}: {files} fragment(s) merged into one file per table")
    if args.compact:
        build_catalog(root)
    if store.remote:  # publish the index; the catalog stays in the mirror
        store.push("index", delete=True)
    for line in report.repaired:
        console.print(f"repaired: {line}")
    for line in report.reference_errors:
        console.print(f"skipped reference: {line}", highlight=False, soft_wrap=True)
    console.print(
        f"indexed {report.runs} run(s), {report.rollouts} rollout(s), {report.telemetry_rows} telemetry rows"
        f" in {time.perf_counter() - started:.1f} s; {report.errors} file(s) in index_errors"
        + (f"; {len(report.repaired)} damaged or missing index file(s) rebuilt from the logs" if report.repaired else "")
        + f"; {report.references} reference(s) into reference_laps"
        + (f" ({len(report.reference_errors)} unreadable, skipped)" if report.reference_errors else "")
        + f"; catalog {root / 'catalog.duckdb'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
