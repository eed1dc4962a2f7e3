"""``python -m platform.query``: SQL over every flight ever logged (read-only, sandboxed).

    python -m platform.query "SELECT * FROM lap_times ORDER BY lap_time_s LIMIT 5"
    python -m platform.query --file q.sql --format csv --out laps.csv

Tables: experiments, runs, rollouts, laps, gate_passes, telemetry, index_errors, reference_laps.
Views: lap_times, throttle_saturation, voltage_drops, pilot_comparison, lap_time_to_limit (every
complete lap beside its track and drone's planned optimal lap, limit_ratio = lap_time_s /
optimal_lap_s). Only read statements run; a SQL error prints DuckDB's message and exits with 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
from rich.table import Table
from rich.text import Text

from datasets.catalog import connect, run_query
from platform import cli
from platform.storage import open_storage, sync_index
from sim.errors import BadInputError


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m platform.query", description=__doc__.splitlines()[0])
    parser.add_argument("sql", nargs="?", help="the SQL (or use --file)")
    parser.add_argument("--file", type=Path, help="read the SQL from this file")
    parser.add_argument("--storage", help="storage root (default $RACING_STORAGE or ./runs)")
    parser.add_argument("--format", choices=["table", "csv", "json", "jsonl", "parquet"], default="table",
                        help="table (default), csv, json (one array), jsonl (one object per line), parquet (needs --out)")
    parser.add_argument("--out", type=Path, help="write the result here instead of standard output")
    parser.add_argument("--timeout-s", type=float, default=60.0)
    parser.add_argument("--max-rows", type=cli.positive_int, default=100, help="rows shown by --format table (default 100)")
    return parser


def _render_table(result: pa.Table, max_rows: int) -> Table:
    """The result as a rich table; every header and value a Text, never read as markup."""
    table = Table(show_lines=False)
    for name in result.column_names:
        table.add_column(Text(name), overflow="fold")
    for row in result.slice(0, max_rows).to_pylist():
        table.add_row(*(Text("NULL" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)) for v in row.values()))
    return table


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    return cli.run(lambda: _main(args), cli.console(stderr=True))


def _main(args: argparse.Namespace) -> int:
    if (args.sql is None) == (args.file is None):
        raise BadInputError("give the SQL as an argument or with --file, not both")
    if args.file is not None:
        try:
            sql = args.file.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise BadInputError(f"cannot read {args.file}: {getattr(exc, 'strerror', None) or exc}") from None
    else:
        sql = args.sql
    if args.format == "parquet" and args.out is None:
        raise BadInputError("--format parquet needs --out FILE")
    con = connect(sync_index(open_storage(args.storage)))
    result = run_query(con, sql, timeout_s=args.timeout_s)
    if result is None:
        return 0
    if args.format == "parquet":
        pq.write_table(result, args.out)
    elif args.format == "csv":
        if args.out:
            pacsv.write_csv(result, args.out)
        else:
            sink = pa.BufferOutputStream()
            pacsv.write_csv(result, sink)
            sys.stdout.write(sink.getvalue().to_pybytes().decode())
    elif args.format in ("json", "jsonl"):
        import json

        rows = result.to_pylist()
        if args.format == "json":  # one JSON array: what json.load and jq read
            text = json.dumps(rows, default=str) + "\n"
        else:  # JSON lines: one object per row
            text = "\n".join(json.dumps(row, default=str) for row in rows) + ("\n" if rows else "")
        if args.out:
            args.out.write_text(text)
        else:
            sys.stdout.write(text)
    else:
        target = cli.console(file=args.out.open("w"), width=200) if args.out else cli.console()
        target.print(_render_table(result, args.max_rows))
        if result.num_rows > args.max_rows:
            target.print(f"... {result.num_rows - args.max_rows} more rows (use --format csv --out FILE for all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
