"""``python -m platform.ingest``: real flight logs into the MCAP + index form of every rollout.

    python -m platform.ingest flight.ulg --format ulog --pilot anna
    python -m platform.ingest flight-01p-trackRATM_500hz_freq_sync.csv --format ratm --track split_s --pilot mck
    python -m platform.ingest session.csv --format mocap --mapping mocap.yaml --track tiny.yaml \\
        --transform 1.5,-2,0,90 --pilot bo

Each file becomes one rollout (``kind: import``, ``model: real``) named by the sha256 of its bytes,
in the experiment ``imports`` (``--experiment``): importing a file again replaces its rows. With
``--track``, gate passes and laps come from the logged positions by the simulator's own gate test
(``--transform x,y,z,yaw``: where the log's frame lies in the track's, metres and degrees); without,
the rollout is indexed with its telemetry and statistics and no laps. A malformed file is refused
with the file, line or field at fault and nothing of it is written; the other files of the batch
are still imported. Exit code 2 when any file was refused.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from rich.console import Console

from datasets.catalog import build_catalog
from datasets.importers import FORMATS, reader
from datasets.importers.base import EXPERIMENT, PILOT_KINDS, ImportOptions, Transform, write_import
from datasets.indexer import write_experiment
from datasets.storage import check_id
from platform import cli
from platform.storage import open_storage
from sim.errors import BadInputError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m platform.ingest", description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", type=Path, metavar="FILE")
    parser.add_argument("--format", required=True, choices=sorted(FORMATS), help="the log format")
    parser.add_argument("--pilot", required=True, help="the pilot's name (the rollouts' pilot column)")
    parser.add_argument("--pilot-kind", choices=PILOT_KINDS,
                        help="default: the format's view (human; RAtM autonomous flights: scripted)")
    parser.add_argument("--track", help="registered track name or track YAML: gate passes and laps (default: none)")
    parser.add_argument("--transform", type=str, metavar="X,Y,Z,YAW",
                        help="the log's frame in the track's frame: metres and degrees (p_track = Rz(yaw) p_log + xyz)")
    parser.add_argument("--drone", default="race_4s", help="drone whose collision radius is the gate margin (default race_4s)")
    parser.add_argument("--mapping", type=Path, help="mocap: the YAML column mapping")
    parser.add_argument("--controller", help="the rollouts' controller column (default: the pilot kind)")
    parser.add_argument("--timed-from-start", action="store_true",
                        help="time the first lap from the log's first row (default: flown untimed)")
    parser.add_argument("--experiment", default=EXPERIMENT, help=f"experiment id (default {EXPERIMENT})")
    parser.add_argument("--storage", help="storage root (default $RACING_STORAGE or ./runs)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    return cli.run(lambda: _main(args, cli.console(), cli.console(stderr=True)), cli.console(stderr=True))


def _options(args: argparse.Namespace) -> ImportOptions:
    from sim.drone import load_drone
    from sim.track import load_track

    check_id(args.experiment, "--experiment")
    if not args.pilot.strip():
        raise BadInputError("the pilot's name is empty", where="--pilot")
    if args.transform and not args.track:
        raise BadInputError("a transform places the log on a track: give --track too", where="--transform")
    if args.mapping is not None and args.format != "mocap":
        raise BadInputError(f"only the mocap format takes a mapping, not {args.format}", where="--mapping")
    if args.track:
        load_track(args.track)  # an unknown track is refused before any file is read
    load_drone(args.drone)
    return ImportOptions(pilot=args.pilot, pilot_kind=args.pilot_kind, track=args.track,
                         transform=Transform.parse(args.transform) if args.transform else None, drone=args.drone,
                         experiment=args.experiment, controller=args.controller, timed_from_start=args.timed_from_start,
                         mapping=args.mapping)


def _main(args: argparse.Namespace, out: Console, err: Console) -> int:
    options = _options(args)
    store = open_storage(args.storage)
    if store.remote:
        raise BadInputError("ingest writes to a local storage root only for now (import locally, then copy the logs "
                            "and run python -m platform.index there)", where="--storage")
    root = store.local
    read = reader(args.format)
    refused, imported = 0, 0
    started = time.perf_counter()
    for path in args.files:
        began = time.perf_counter()
        try:
            log = read(path, options)
            result = write_import(root, log, options)
        except BadInputError as exc:
            refused += 1
            cli.error(err, exc, label="refused")
            continue
        imported += 1
        seconds = time.perf_counter() - began
        out.print(f"{path}: {result.rows} rows in {seconds:.2f} s -> {result.experiment_id}/{result.rollout_id}"
                  f" ({result.gates_passed} gate passes, {result.laps_completed} laps"
                  f"{'; replaced the earlier import' if result.replaced else ''})")
    if imported:
        write_experiment(root, root / "index", options.experiment)
        build_catalog(root)
    out.print(f"imported {imported} file(s), refused {refused}, in {time.perf_counter() - started:.1f} s"
              + (f"; catalog {root / 'catalog.duckdb'}" if imported else ""))
    return cli.EXIT_BAD_INPUT if refused else cli.EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
