"""Ingest speed: ``python -m benchmarks.ingest --json``.

Rows per second of ``platform.ingest``'s library path (read and check the file, write the MCAP
file, index its run) for the largest real PX4 ULog of ``examples/logs/px4-ulog`` and for a
schema-faithful "Race Against the Machine" CSV at 500 Hz (made by the tests' generator). Each
format is imported ``--repeat`` times into a fresh storage root; a line per import, with the time
split into reading the log, and writing plus indexing it. One JSON line each, with the code
version, machine and load (benchmarks.context).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from benchmarks.context import emit

REPO_ROOT = Path(__file__).resolve().parents[1]


def measure(format_name: str, path: Path, options, repeat: int, extra: dict) -> None:
    from datasets.importers import reader
    from datasets.importers.base import write_import

    read = reader(format_name)
    for k in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            started = time.perf_counter()
            log = read(path, options)
            parsed = time.perf_counter()
            result = write_import(Path(tmp), log, options)
            done = time.perf_counter()
        emit({"benchmark": "ingest", "format": format_name, "file": path.name, "file_mb": round(path.stat().st_size / 1e6, 2),
              "repeat": k, "rows": result.rows, "read_s": round(parsed - started, 3), "write_index_s": round(done - parsed, 3),
              "total_s": round(done - started, 3), "rows_per_s": round(result.rows / (done - started)), **extra})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.ingest", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="JSON lines (the default output)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--csv-seconds", type=float, default=60.0, help="length of the generated RAtM flight (500 Hz)")
    parser.add_argument("--ulog", type=Path, default=REPO_ROOT / "examples" / "logs" / "px4-ulog" / "sample.ulg")
    args = parser.parse_args(argv)

    from datasets.importers.base import ImportOptions
    from tests.unit.ingest_files import Circle, ratm_csv

    # warm-up: imports (torch via the gate test, pyulog, pyarrow) are not part of a format's rate
    with tempfile.TemporaryDirectory() as tmp:
        warm = Path(tmp) / "flight-00p-warm.csv"
        ratm_csv(warm, Circle(duration_s=0.5))
        measure_quiet(warm)
    if args.ulog.is_file():
        measure("ulog", args.ulog, ImportOptions(pilot="bench"), args.repeat, {})
    with tempfile.TemporaryDirectory() as tmp:
        flight = Path(tmp) / "flight-01p-bench_500hz_freq_sync.csv"
        ratm_csv(flight, Circle(duration_s=args.csv_seconds, alpha_radps2=0.0))
        measure("ratm", flight, ImportOptions(pilot="bench", track=str(REPO_ROOT / "tests/data/tiny_loop.yaml")),
                args.repeat, {"track": "tiny", "columns": 156})
    return 0


def measure_quiet(path: Path) -> None:
    from datasets.importers import reader
    from datasets.importers.base import ImportOptions, write_import

    with tempfile.TemporaryDirectory() as tmp:
        write_import(Path(tmp), reader("ratm")(path, ImportOptions(pilot="warm")), ImportOptions(pilot="warm"))


if __name__ == "__main__":
    raise SystemExit(main())
