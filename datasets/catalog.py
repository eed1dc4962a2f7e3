"""The DuckDB catalog (views only, rebuildable) and the read-only, sandboxed connection users get.

``catalog.duckdb`` holds one view per table over the hive-partitioned Parquet index (and one over
``reference_laps``, the planned lap-time limits), and the named views users ask for most:
``lap_times``, ``throttle_saturation``, ``voltage_drops``, ``pilot_comparison``,
``lap_time_to_limit``. It is rebuilt as a new file and renamed into place (DuckDB locks a file while
a writer holds it). Views use absolute paths, so the DuckDB CLI opens the file as it is.

User SQL runs read-only: only read statements (SELECT, WITH, DESCRIBE, SHOW, SUMMARIZE, EXPLAIN),
no file access outside the storage root, no extension loading, configuration locked, a timeout.
"""

from __future__ import annotations

import logging
import os
import re
import threading
from pathlib import Path

import duckdb
import pyarrow as pa

from datasets.tables import GLOBAL_SCHEMAS, SCHEMAS
from sim.errors import BadInputError

log = logging.getLogger(__name__)
CATALOG_FILE = "catalog.duckdb"
CATALOG_STORAGE_VERSION = "v1.0.0"
"""The DuckDB storage format the catalog is written in: v1.0.0 is storage version 64, which every
DuckDB since 0.10 reads (CLI 1.5.x reads up to 68). The Python duckdb 2.x writes version 999 by
default, which no 1.x CLI opens; the catalog holds views only, so the old format costs nothing."""
_DUCK_TYPES = {pa.string(): "VARCHAR", pa.int64(): "BIGINT", pa.float64(): "DOUBLE", pa.float32(): "FLOAT",
               pa.bool_(): "BOOLEAN",
               pa.timestamp("us"): "TIMESTAMP"}

NAMED_VIEWS = {
    "lap_times": """
        SELECT experiment_id, track, pilot, pilot_kind, controller, model, run_id, rollout_id, lap_id, lap_index,
               lap_time_s, max_speed_kmh, max_accel_g, throttle_saturation_frac, min_gate_margin_m
        FROM laps WHERE complete""",
    "throttle_saturation": """
        SELECT experiment_id, track, pilot, pilot_kind, controller, model, run_id, rollout_id, lap_id, lap_index,
               complete, lap_time_s, throttle_saturation_frac
        FROM laps""",
    "voltage_drops": """
        SELECT experiment_id, track, pilot, pilot_kind, controller, model, run_id, rollout_id, lap_id, lap_index,
               complete, lap_time_s, min_voltage_v, voltage_drop_v
        FROM laps WHERE min_voltage_v IS NOT NULL""",
    "pilot_comparison": """
        WITH timed AS (SELECT * FROM laps WHERE complete),
        windows AS (
            SELECT track, pilot,
                   SUM(lap_time_s) OVER w AS three_s, COUNT(*) OVER w AS n, MAX(lap_index) OVER w - lap_index AS span
            FROM timed
            WINDOW w AS (PARTITION BY experiment_id, run_id, rollout_id ORDER BY lap_index
                         ROWS BETWEEN CURRENT ROW AND 2 FOLLOWING)),
        three AS (SELECT track, pilot, MIN(three_s) AS best_three_consecutive_s FROM windows
                  WHERE n = 3 AND span = 2 GROUP BY track, pilot)
        SELECT t.track, t.pilot, any_value(t.pilot_kind) AS pilot_kind, MIN(t.lap_time_s) AS best_lap_s,
               any_value(three.best_three_consecutive_s) AS best_three_consecutive_s,
               MAX(t.max_speed_kmh) AS max_speed_kmh, COUNT(*) AS laps
        FROM timed t LEFT JOIN three USING (track, pilot)
        GROUP BY t.track, t.pilot""",
    "flight_loops": """
        SELECT experiment_id, run_id, rollout_id, controller, pilot_kind, model, track, outcome, failsafe_reason,
               duration_s, laps_completed, cycles, loop_time_p50_ms, loop_time_p99_ms, loop_time_max_ms,
               loop_jitter_p99_ms, deadline_misses, missed_per_1000, link_latency_p50_ms, link_latency_p99_ms
        FROM rollouts WHERE kind = 'flight'""",
    "lap_time_to_limit": """
        WITH limits AS (
            SELECT track, drone, 'first' AS reference_lap, min(first_lap_s) AS optimal_lap_s,
                   arg_min(cache_key, first_lap_s) AS reference_key, count(*) AS references_planned
            FROM reference_laps WHERE first_lap_s IS NOT NULL GROUP BY track, drone
            UNION ALL
            SELECT track, drone, 'periodic', min(lap_s), arg_min(cache_key, lap_s), count(*)
            FROM reference_laps WHERE lap_s IS NOT NULL GROUP BY track, drone),
        timed AS (
            SELECT *, CASE WHEN lap_index = 0 THEN 'first' ELSE 'periodic' END AS reference_lap
            FROM laps WHERE complete)
        SELECT l.experiment_id, l.track, l.drone, l.pilot, l.pilot_kind, l.controller, l.model, l.run_id, l.rollout_id,
               l.lap_id, l.lap_index, l.lap_time_s, l.reference_lap, x.optimal_lap_s,
               l.lap_time_s / x.optimal_lap_s AS limit_ratio, l.lap_time_s - x.optimal_lap_s AS gap_s,
               x.reference_key, x.references_planned
        FROM timed l LEFT JOIN limits x ON x.track = l.track AND x.drone = l.drone AND x.reference_lap = l.reference_lap""",
}
"""The named views. ``lap_time_to_limit``: every complete lap beside the time-optimal lap of its
track and drone (``reference_laps``, planned on the nominal model whatever model flew the lap):
``limit_ratio`` = lap_time_s / optimal_lap_s (1.0 is the limit), ``gap_s`` the difference. Which lap
of the reference applies (``reference_lap``): ``first`` for ``lap_index`` 0 (laps are numbered from 0
by the race; a complete lap 0 is timed from the race start, a hover, as the reference's
``first_lap_s``), ``periodic`` for the later laps (flying laps, last gate to last gate, as its
``lap_s``). Where several references exist for a track and drone (different planner configs) the
fastest of each kind is the limit (``reference_key`` says which, ``references_planned`` how many);
laps with none have NULL. Training laps count timed laps only, so a training episode that began
mid-track has its first timed (flying) lap at index 0: compare those with care."""


class QueryRefusedError(BadInputError):
    """A statement that is not a read (COPY, ATTACH, SET, INSTALL, CREATE, ...)."""


def _quote(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def _empty(schema: pa.Schema, partitioned: bool) -> str:
    columns = ", ".join(f"CAST(NULL AS {_DUCK_TYPES[f.type]}) AS {f.name}" for f in schema)
    return f"SELECT {'CAST(NULL AS VARCHAR) AS experiment_id, ' if partitioned else ''}{columns} WHERE false"


def _table_view(name: str, index_dir: Path) -> str:
    """The view of one table over its Parquet files, or an empty one of its columns.

    Every column of the table's schema is there even when all files predate it (``laps.drone``,
    added later): the files are unioned by name with an empty row set of the schema's columns, so
    a column a file lacks reads as NULL, at query time, whichever fragments exist then. The
    ``telemetry`` table, the big one whose columns follow the signals, is read as its files are.
    """
    partitioned = name in SCHEMAS
    schema = SCHEMAS[name] if partitioned else GLOBAL_SCHEMAS[name]
    table_dir = index_dir / name
    pattern = "experiment_id=*/*.parquet" if partitioned else "*.parquet"
    if any(p for p in table_dir.glob(pattern) if not p.name.startswith(".")):
        glob = _quote(str(table_dir.resolve()) + "/" + pattern.replace("experiment_id=", ""))
        read = f"SELECT * FROM read_parquet({glob}, hive_partitioning = {str(partitioned).lower()}, union_by_name = true)"
        return read if name == "telemetry" else f"{read} UNION ALL BY NAME {_empty(schema, partitioned)}"
    return _empty(schema, partitioned)


def build_catalog(root: str | Path) -> Path:
    """Write ``<root>/catalog.duckdb`` anew (views only) and rename it into place."""
    root = Path(root).resolve()
    root.mkdir(parents=True, exist_ok=True)
    path = root / CATALOG_FILE
    tmp = root / f".{CATALOG_FILE}.tmp{os.getpid()}"
    tmp.unlink(missing_ok=True)
    con = duckdb.connect(str(tmp), config={"storage_compatibility_version": CATALOG_STORAGE_VERSION})
    try:
        for name in (*SCHEMAS, *GLOBAL_SCHEMAS):
            con.execute(f"CREATE VIEW {name} AS {_table_view(name, root / 'index')}")
        for name, sql in NAMED_VIEWS.items():
            con.execute(f"CREATE VIEW {name} AS {sql}")
    finally:
        con.close()
    os.replace(tmp, path)
    return path


_SANDBOXES: dict[Path, tuple[int, duckdb.DuckDBPyConnection]] = {}
_SANDBOX_LOCK = threading.Lock()


def connect(root: str | Path, *, threads: int = 2, memory_limit: str = "2GB") -> duckdb.DuckDBPyConnection:
    """A read-only connection to the catalog with the sandbox on (for notebooks, scripts and the CLI).

    DuckDB shares one database instance per file within a process and the sandbox settings are
    locked on that instance, so every call returns a new cursor of one sandboxed connection per
    catalog file (renewed when the catalog has been rebuilt).
    """
    root = Path(root).resolve()
    path = root / CATALOG_FILE
    if not path.exists():
        raise BadInputError(f"no catalog at {path}; index the logs first: python -m platform.index --storage {root}")
    with _SANDBOX_LOCK:
        inode = path.stat().st_ino
        cached = _SANDBOXES.get(path)
        if cached is None or cached[0] != inode:
            if cached is not None:
                cached[1].close()
            config = {"autoload_known_extensions": False, "autoinstall_known_extensions": False,
                      "threads": threads, "memory_limit": memory_limit}
            try:
                con = duckdb.connect(str(path), read_only=True, config=config)
                con.execute("SELECT count(*) FROM duckdb_views() WHERE NOT internal").fetchall()
            except duckdb.Error as exc:  # a damaged catalog: it holds views only, so it is rebuilt
                log.warning("the catalog %s is damaged (%s): rebuilding it", path, exc)
                build_catalog(root)
                inode = path.stat().st_ino
                con = duckdb.connect(str(path), read_only=True, config=config)
            # order matters: allowed_directories before external access goes off, then lock everything
            con.execute(f"SET allowed_directories = [{_quote(str(root) + '/')}]")
            con.execute("SET enable_external_access = false")
            con.execute("SET lock_configuration = true")
            _SANDBOXES[path] = (inode, con)
        return _SANDBOXES[path][1].cursor()


_EXPLAIN = re.compile(r"^\s*EXPLAIN\s+(ANALY[SZ]E\s+)?(\([^()]*\)\s*)?", re.IGNORECASE)
_READ_KEYWORDS = {"PIVOT", "PIVOT_WIDER", "UNPIVOT", "PIVOT_LONGER"}


def check_read_only(con: duckdb.DuckDBPyConnection, sql: str) -> None:
    """Refuse anything but read statements (``COPY ... TO`` still writes on a read-only connection)."""
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise BadInputError(str(exc)) from None
    if not statements:
        raise QueryRefusedError("no SQL statement given")
    for number, statement in enumerate(statements, start=1):
        kind = statement.type
        if kind == duckdb.StatementType.EXPLAIN:
            inner = _EXPLAIN.sub("", _without_comments(statement.query), count=1)
            if inner.lstrip().upper().startswith("EXPLAIN"):
                raise QueryRefusedError(f"statement {number}: EXPLAIN of an EXPLAIN")
            check_read_only(con, inner)
        elif kind == duckdb.StatementType.MULTI and _first_keyword(statement.query) in _READ_KEYWORDS:
            continue  # a PIVOT whose columns DuckDB finds first: it plans it as a temporary type and a SELECT
        elif kind != duckdb.StatementType.SELECT:
            raise QueryRefusedError(
                f"statement {number} is {kind.name}: only read statements (SELECT, WITH, DESCRIBE, SHOW, SUMMARIZE,"
                " EXPLAIN) may run")


def _without_comments(sql: str) -> str:
    """``sql`` from its first token on (leading comments and blanks dropped), by DuckDB's tokenizer."""
    tokens = duckdb.tokenize(sql)
    first = next((at for at, kind in tokens if kind != duckdb.token_type.comment), len(sql))
    return sql[first:]


def _first_keyword(sql: str) -> str:
    text = _without_comments(sql)
    match = re.match(r"[A-Za-z_]+", text)
    return match.group().upper() if match else ""


def run_query(con: duckdb.DuckDBPyConnection, sql: str, *, timeout_s: float = 60.0) -> pa.Table:
    """Run user SQL in the sandbox and return the last statement's result as Arrow.

    DuckDB errors become :class:`BadInputError` with DuckDB's message; past ``timeout_s`` the
    query is interrupted.
    """
    check_read_only(con, sql)
    timer = threading.Timer(timeout_s, con.interrupt)
    timer.start()
    try:
        result = None
        for statement in con.extract_statements(sql):
            relation = con.sql(statement.query)
            result = relation.to_arrow_table() if relation is not None else None
        return result
    except duckdb.InterruptException:
        raise BadInputError(f"query interrupted after the {timeout_s:g} s timeout") from None
    except duckdb.Error as exc:
        message = str(exc)
        if not isinstance(exc, duckdb.PermissionException) and ".parquet" in message:
            message += "\n(a damaged index file: python -m platform.index checks the index and rebuilds it from the logs)"
        raise BadInputError(message) from None
    finally:
        timer.cancel()
