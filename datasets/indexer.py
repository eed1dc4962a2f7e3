"""MCAP logs -> the Parquet index (docs/ARCHITECTURE.md storage layout), rebuildable at any time.

    <root>/index/<table>/experiment_id=<id>/run-<run_id>.parquet

The unit of indexing is a run (a folder of rollout files, written by one task): every table gets
one fragment per run, written to a temporary name and renamed into place, so re-indexing a run
replaces its rows and each rollout is in the index exactly once, however often a task was retried.
Files that cannot be read go to ``index_errors`` with the reason; the indexer never stops on one.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from datasets.compaction import COMPACTED, compacted_runs, manifest_path, remove_compacted_run
from datasets.reader import RolloutData, read_rollout
from datasets.reference_laps import index_references
from datasets.storage import Storage, check_id
from datasets.tables import SCHEMAS, TABLES, telemetry_schema
from datasets.training_log import TRAIN_TOPICS
from sim.errors import BadInputError
from sim.signals import TELEMETRY, SignalSet

log = logging.getLogger(__name__)
GRAVITY_MPS2 = 9.81
SATURATED_THROTTLE = 0.99
ACCEL_FILTER_SAMPLES = 5  # moving average of the velocity differences (50 ms at 100 Hz)
TELEMETRY_GROUP_ROWS = 100_000  # rows per Parquet row group of a run's telemetry fragment
RUN_METADATA_KEYS = ("experiment_id", "run_id", "rollout_id", "controller", "pilot", "pilot_kind", "model", "track")


@dataclass
class IndexReport:
    runs: int = 0
    rollouts: int = 0
    telemetry_rows: int = 0
    errors: int = 0
    repaired: list[str] = dataclasses.field(default_factory=list)
    """Index files found damaged or missing (against the logs) and rebuilt: one line each."""
    references: int = 0
    """Planned references (``<root>/references/*.npz``) (re)indexed into ``reference_laps``."""
    reference_errors: list[str] = dataclasses.field(default_factory=list)
    """Reference files that could not be read (``path: reason``), skipped until they can."""


def _rollout_key(data: RolloutData) -> dict[str, str]:
    meta = data.metadata
    return {"rollout_id": meta.get("rollout_id") or data.path.stem, "run_id": meta.get("run_id", data.path.parent.name),
            "controller": meta.get("controller", ""), "pilot": meta.get("pilot", ""),
            "pilot_kind": meta.get("pilot_kind", ""), "model": meta.get("model", ""), "track": meta.get("track", "")}


def _filtered_accel_g(t_ns: np.ndarray, v: np.ndarray) -> np.ndarray:
    if len(t_ns) < 2:
        return np.zeros(len(t_ns))
    dt = np.diff(t_ns) / 1e9
    accel = np.diff(v, axis=0) / np.maximum(dt, 1e-9)[:, None]
    kernel = np.ones(ACCEL_FILTER_SAMPLES) / ACCEL_FILTER_SAMPLES
    if len(accel) >= ACCEL_FILTER_SAMPLES:
        accel = np.stack([np.convolve(accel[:, k], kernel, mode="same") for k in range(3)], axis=1)
    norm = np.linalg.norm(accel, axis=1) / GRAVITY_MPS2
    return np.concatenate([[0.0], norm])


def _nan_to_none(x: float) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def _max_or_none(values: np.ndarray | None, rows: slice | np.ndarray, scale: float = 1.0) -> float | None:
    """The largest finite value of ``values[rows]`` (times ``scale``); None without values."""
    if values is None:
        return None
    part = values[rows]
    part = part[np.isfinite(part)]
    return float(part.max() * scale) if part.size else None


def _mean_or_none(flags: np.ndarray | None, rows: slice | np.ndarray) -> float | None:
    return None if flags is None else float(flags[rows].mean())


def _quantile(values: np.ndarray | None, q: float) -> float | None:
    if values is None:
        return None
    finite = values[np.isfinite(values)]
    return float(np.quantile(finite, q)) if finite.size else None


def loop_figures(tel: dict[str, np.ndarray]) -> dict[str, float | int | None]:
    """A flight's real-time loop in figures (rollouts columns), from its loop signals; NULL without them."""
    loop, missed = tel.get("loop_time_ms"), tel.get("deadline_missed")
    if loop is None or missed is None or not np.isfinite(loop).any():
        return dict.fromkeys(("cycles", "loop_time_p50_ms", "loop_time_p99_ms", "loop_time_max_ms", "loop_jitter_p99_ms",
                              "deadline_misses", "missed_per_1000", "link_latency_p50_ms", "link_latency_p99_ms"))
    flying = np.isfinite(loop)  # rows of the control loop (a failsafe's rows have no controller cycle)
    cycles, misses = int(flying.sum()), int(np.nansum(missed[flying]))
    return {"cycles": cycles, "loop_time_p50_ms": _quantile(loop, 0.5), "loop_time_p99_ms": _quantile(loop, 0.99),
            "loop_time_max_ms": float(np.nanmax(loop)), "loop_jitter_p99_ms": _quantile(tel.get("loop_jitter_ms"), 0.99),
            "deadline_misses": misses, "missed_per_1000": 1000.0 * misses / cycles,
            "link_latency_p50_ms": _quantile(tel.get("link_latency_ms"), 0.5),
            "link_latency_p99_ms": _quantile(tel.get("link_latency_ms"), 0.99)}


def rollout_tables(data: RolloutData, experiment_id: str) -> dict[str, list[dict] | pa.Table]:
    """The rows one rollout contributes to each table (telemetry as an Arrow table)."""
    key = _rollout_key(data)
    meta = data.metadata
    tel = data.telemetry
    n = len(tel.get("t_ns", ()))
    events = data.events
    outcome_event = next((e for e in reversed(events) if e["kind"] in ("finished", "crash", "timeout", "failsafe")), None)
    outcome = outcome_event["kind"] if outcome_event else ("incomplete" if not data.complete else "unknown")
    gate_events = [e for e in events if e["kind"] == "gate_passed"]
    lap_events = {e["lap_index"]: e for e in events if e["kind"] == "lap_completed"}
    rollout = {
        **key, "kind": meta.get("kind", ""), "drone": meta.get("drone", ""),
        "seed": int(meta["seed"]) if meta.get("seed", "").lstrip("-").isdigit() else None,
        "git_sha": meta.get("git_sha", ""), "path": str(data.path), "complete_file": data.complete, "outcome": outcome,
        "crash_reason": outcome_event["crash_reason"] if outcome_event and outcome == "crash" else None,
        "success": outcome == "finished", "duration_s": float(tel["t_ns"][-1] / 1e9) if n else 0.0,
        "gates_passed": len(gate_events), "laps_completed": len(lap_events), "n_telemetry_rows": n,
        "metadata_json": json.dumps({k: v for k, v in meta.items() if k not in RUN_METADATA_KEYS}, sort_keys=True),
        "failsafe_reason": next((e["reason"] for e in events if e["kind"] == "failsafe"), None),
        **loop_figures(tel),
    }
    laps, passes = [], []
    lap_ids = {}
    if n:
        lap_index = tel["lap_index"]

        def stacked(signal: str) -> np.ndarray | None:  # [rows, width] of a signal the file has, else None
            columns = TELEMETRY[signal].columns
            return np.stack([tel[c] for c in columns], axis=1) if all(c in tel for c in columns) else None

        velocity, throttle = stacked("velocity_mps"), stacked("motor_throttle")
        speed = tel.get("speed_mps")
        accel_g = _filtered_accel_g(tel["t_ns"], velocity) if velocity is not None else None
        saturated = throttle.max(axis=1) >= SATURATED_THROTTLE if throttle is not None else None
        voltage = tel.get("voltage_v", np.full(n, np.nan, dtype=np.float32))
        if np.all(lap_index[1:] >= lap_index[:-1]):  # laps in time order: each lap is a slice of the rows
            starts = np.concatenate([[0], np.flatnonzero(np.diff(lap_index)) + 1, [n]])
            lap_rows = [(lap_index[a], slice(a, b)) for a, b in zip(starts[:-1].tolist(), starts[1:].tolist(), strict=True)]
        else:
            lap_rows = [(k, lap_index == k) for k in np.unique(lap_index)]
        for k, rows in lap_rows:
            if outcome == "finished" and k >= len(lap_events):
                continue  # the step that finished the race: no lap after the last one
            lap_id = f"{experiment_id}/{key['run_id']}/{key['rollout_id']}/{int(k)}"
            lap_ids[int(k)] = lap_id
            event = lap_events.get(int(k))
            lap_gates = [e for e in gate_events if e["lap_index"] == k]
            v = voltage[rows]
            finite_v = v[np.isfinite(v)]
            laps.append({
                **key, "drone": meta.get("drone", ""), "lap_id": lap_id, "lap_index": int(k),
                "complete": bool(event is not None and event["lap_timed"]),
                "lap_time_s": float(event["lap_time_s"]) if event is not None and event["lap_timed"] else None,
                "t_start_ns": int(tel["t_ns"][rows][0]), "t_end_ns": int(event["t_ns"]) if event else int(tel["t_ns"][rows][-1]),
                "gates_passed": len(lap_gates), "max_speed_kmh": _max_or_none(speed, rows, 3.6),
                "max_accel_g": _max_or_none(accel_g, rows), "throttle_saturation_frac": _mean_or_none(saturated, rows),
                "min_voltage_v": _nan_to_none(finite_v.min()) if finite_v.size else None,
                "voltage_drop_v": _nan_to_none(finite_v.max() - finite_v.min()) if finite_v.size else None,
                "min_gate_margin_m": min((e["margin_m"] for e in lap_gates), default=None),
                "n_telemetry_rows": len(lap_index[rows]),
            })
    for e in gate_events:
        passes.append({**key, "lap_id": lap_ids.get(e["lap_index"]), "lap_index": e["lap_index"], "gate_index": e["gate_index"],
                       "t_ns": e["t_ns"], "speed_mps": e["speed_mps"], "margin_m": e["margin_m"]})
    telemetry = (key, data.telemetry_names, tel["t_ns"], data.telemetry_matrix, data.signals) if n else None
    return {"rollouts": [rollout], "laps": laps, "gate_passes": passes, "telemetry": telemetry}


def telemetry_write_schema(signals: SignalSet = TELEMETRY) -> pa.Schema:
    """The telemetry schema of ``signals`` with its rollout-level strings dictionary-encoded in
    memory (stored as Parquet dictionaries either way, and read as VARCHAR by DuckDB), so no
    string is materialised."""
    fields = [pa.field(f.name, pa.dictionary(pa.int32(), pa.string()), metadata=f.metadata) if pa.types.is_string(f.type)
              else f for f in telemetry_schema(signals)]
    return pa.schema(fields)


TELEMETRY_WRITE_SCHEMA = telemetry_write_schema()


TelemetryPart = tuple[dict[str, str], list[str], np.ndarray, np.ndarray, SignalSet]
"""One rollout's telemetry: its key columns, the column names but t_ns, t_ns [rows], the float32
matrix and the file's signals."""


def run_signals(parts: list[TelemetryPart]) -> SignalSet:
    """Every standard signal, then the extra signals the files of a run declare (the same in each)."""
    extra = {}
    for part in parts:
        for signal in part[4]:
            if signal.name not in TELEMETRY:
                if extra.setdefault(signal.name, signal) != signal:
                    raise ValueError(f"files of one run declare signal {signal.name!r} differently")
    return TELEMETRY.extend(*extra.values())


def telemetry_table(parts: list[TelemetryPart], schema: pa.Schema | None = None) -> pa.Table:
    """One Arrow table from the telemetry matrices of many rollouts: one chunk per rollout and
    column, each a zero-copy view of the rollout's matrix row (no concatenated copy); a column a
    file lacks (a signal its source does not produce) is NULL."""
    schema = schema or telemetry_write_schema(run_signals(parts))
    wheres = [{name: k for k, name in enumerate(p[1])} for p in parts]
    columns = []
    for field in schema:
        if pa.types.is_dictionary(field.type):  # rollout-level columns: one dictionary entry per distinct value
            values, inverse = np.unique(np.array([p[0][field.name] for p in parts], dtype=object), return_inverse=True)
            dictionary = pa.array(values.tolist(), pa.string())
            chunks = [pa.DictionaryArray.from_arrays(pa.array(np.full(p[2].shape[0], code, dtype=np.int32)), dictionary)
                      for p, code in zip(parts, inverse.tolist(), strict=True)]
        elif field.name == "t_ns":
            chunks = [pa.array(p[2]) for p in parts]
        else:
            chunks = []
            for p, where in zip(parts, wheres, strict=True):
                k = where.get(field.name)
                if k is None:  # the file has no such signal
                    chunks.append(pa.nulls(p[2].shape[0], field.type))
                    continue
                row = p[3][k]
                nan = np.isnan(row)
                if pa.types.is_integer(field.type):
                    chunks.append(pa.array(np.where(nan, 0, row).astype(np.int64), mask=nan) if nan.any()
                                  else pa.array(row.astype(np.int64)))
                else:  # float32 already; NaN -> NULL (the slower conversion only where there are NaNs)
                    chunks.append(pa.array(row, from_pandas=True) if nan.any() else pa.array(row))
        columns.append(pa.chunked_array(chunks, type=field.type))
    return pa.Table.from_arrays(columns, schema=schema)


# training files written before the outcome followed the contract: "success" for a finished
# episode, and crash reason "none" when it did not crash
LEGACY_OUTCOMES = {"success": "finished"}


def training_tables(data: RolloutData, experiment_id: str) -> dict[str, list[dict] | pa.Table]:
    """A training file: a ``rollouts`` row per episode summary, ``laps`` rows for its lap times."""
    key = _rollout_key(data)
    meta = data.metadata
    rollouts, laps = [], []
    for episode in data.episodes:
        rollout_id = f"{key['rollout_id']}-ep{episode['episode_index']}"
        ep_key = {**key, "rollout_id": rollout_id}
        outcome = LEGACY_OUTCOMES.get(episode["outcome"], episode["outcome"])
        crash_reason = episode["crash_reason"] if outcome == "crash" and episode["crash_reason"] not in ("", "none") else None
        rollouts.append({
            **ep_key, "kind": meta.get("kind", "train"), "drone": meta.get("drone", ""),
            "seed": int(meta["seed"]) if meta.get("seed", "").lstrip("-").isdigit() else None,
            "git_sha": meta.get("git_sha", ""), "path": str(data.path), "complete_file": data.complete,
            "outcome": outcome, "crash_reason": crash_reason, "success": outcome == "finished",
            "duration_s": None, "gates_passed": episode["gates_passed"], "laps_completed": len(episode["lap_times_s"]),
            "n_telemetry_rows": 0,
            "metadata_json": json.dumps({"episode_return": episode["episode_return"], "length_steps": episode["length_steps"],
                                         "batch_step": episode["batch_step"], "env_index": episode["env_index"]}),
        })
        for k, lap_time in enumerate(episode["lap_times_s"]):
            laps.append({**ep_key, "drone": meta.get("drone", ""), "lap_id": f"{experiment_id}/{key['run_id']}/{rollout_id}/{k}",
                         "lap_index": k,
                         "complete": True, "lap_time_s": lap_time, "max_speed_kmh": episode["max_speed_mps"] * 3.6})
    return {"rollouts": rollouts, "laps": laps, "gate_passes": [], "telemetry": None}


def _write_fragment(path: Path, table: pa.Table | None) -> None:
    """Replace the fragment at ``path`` atomically (remove it when there are no rows)."""
    if table is None or table.num_rows == 0:
        path.unlink(missing_ok=True)
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    strings = [f.name for f in table.schema if pa.types.is_string(f.type)]
    pq.write_table(table, tmp, compression="zstd", use_dictionary=strings)  # dictionaries only pay for strings
    os.replace(tmp, path)


class _TelemetryFragment:
    """The telemetry fragment of one run, written while the run's files are still being read.

    Row groups of about TELEMETRY_GROUP_ROWS rows go to a Parquet writer on a background thread
    (pyarrow encodes and compresses without the GIL), so encoding overlaps with the parsing of
    the next files; the file is written under a temporary name and renamed into place by
    :meth:`close`, or removed by :meth:`abort`.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        self.rows_per_group = TELEMETRY_GROUP_ROWS
        self._parts: list[TelemetryPart] = []
        self._schema: pa.Schema | None = None
        self._rows = 0
        self._writer: pq.ParquetWriter | None = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="parquet")
        self._pending: list[Future] = []

    def add(self, part: TelemetryPart) -> None:
        self._parts.append(part)
        self._rows += part[2].shape[0]
        if self._rows >= self.rows_per_group:
            self._flush()

    def _flush(self) -> None:
        if not self._parts:
            return
        if self._schema is None:
            self._schema = telemetry_write_schema(run_signals(self._parts))
        elif not set(run_signals(self._parts).columns) <= set(self._schema.names):
            raise ValueError(f"{self.path}: the files of one run declare different extra signals")
        table = telemetry_table(self._parts, self._schema)
        self._parts, self._rows = [], 0
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            strings = [f.name for f in table.schema if pa.types.is_dictionary(f.type)]
            self._writer = pq.ParquetWriter(self.tmp, table.schema, compression="zstd", use_dictionary=strings)
        self._pending.append(self._pool.submit(self._writer.write_table, table))

    def close(self) -> None:
        """Write what is left, then rename into place (or remove the fragment if the run has no telemetry)."""
        try:
            self._flush()
            for future in self._pending:
                future.result()
        finally:
            self._pool.shutdown()
        if self._writer is None:
            self.path.unlink(missing_ok=True)
            return
        self._writer.close()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        self._pool.shutdown(wait=True)
        if self._writer is not None:
            self._writer.close()
        self.tmp.unlink(missing_ok=True)


def _to_table(name: str, rows: list[dict]) -> pa.Table:
    schema = SCHEMAS[name]
    return pa.Table.from_pylist(rows, schema=schema) if rows else schema.empty_table()


def fragment_path(index_dir: Path, table: str, experiment_id: str, run_id: str) -> Path:
    return index_dir / table / f"experiment_id={check_id(experiment_id)}" / f"run-{check_id(run_id, 'run id')}.parquet"


def publish_run(store: Storage, experiment_id: str, run_id: str) -> None:
    """Upload one run's logs, then its index fragments, to an object store (nothing for a local root);
    a table the run has no rows in loses any fragment an earlier attempt published."""
    if not store.remote:
        return
    store.push(f"logs/{experiment_id}/{run_id}")
    for table in TABLES:
        if table == "experiments":  # one file per experiment, written by the driver
            continue
        relative = fragment_path(Path("index"), table, experiment_id, run_id).as_posix()
        if (store.local / relative).is_file():
            store.push(relative)
        else:
            store.remove(relative)


def index_run(root: Path, experiment_id: str, run_id: str, *, index_dir: Path | None = None) -> IndexReport:
    """(Re)build every table's fragment of one run from its MCAP files."""
    root = Path(root)
    index_dir = index_dir or root / "index"
    run_dir = root / "logs" / experiment_id / run_id
    rows: dict[str, list] = {name: [] for name in ("rollouts", "laps", "gate_passes", "index_errors")}
    telemetry = _TelemetryFragment(fragment_path(index_dir, "telemetry", experiment_id, run_id))
    try:
        report = _read_run(run_dir, experiment_id, run_id, rows, telemetry)
        remove_compacted_run(index_dir, experiment_id, run_id)  # its rows come back below, from its files
        telemetry.close()
    except BaseException:
        telemetry.abort()
        raise
    for name, table_rows in rows.items():
        _write_fragment(fragment_path(index_dir, name, experiment_id, run_id), _to_table(name, table_rows))
    rollouts = rows["rollouts"]
    run_row = {"run_id": run_id, "kind": ",".join(sorted({r["kind"] for r in rollouts})), "n_rollouts": len(rollouts),
               "controllers": ",".join(sorted({r["controller"] for r in rollouts})),
               "tracks": ",".join(sorted({r["track"] for r in rollouts})), "models": ",".join(sorted({r["model"] for r in rollouts}))}
    _write_fragment(fragment_path(index_dir, "runs", experiment_id, run_id), _to_table("runs", [run_row]))
    return report


def log_files(run_dir: Path) -> list[Path]:
    """The finished rollout files of a run: ``*.mcap`` but no dot names (files being written are
    ``.<name>.mcap.<pid>-<rand>.part``, downloads ``.<name>.pull<pid>``; pathlib's glob matches dot names)."""
    return sorted(p for p in run_dir.glob("*.mcap") if not p.name.startswith(".") and p.is_file())


def _read_run(run_dir: Path, experiment_id: str, run_id: str, rows: dict[str, list],
              telemetry: _TelemetryFragment) -> IndexReport:
    """Every file of one run into ``rows`` and ``telemetry``; unreadable files into ``index_errors``."""
    report = IndexReport(runs=1)
    for path in log_files(run_dir):
        try:
            data = read_rollout(path)
            if not data.metadata:
                raise ValueError(f"no '{'run'}' metadata record ({data.error or 'file has none'})")
            is_training = data.metadata.get("kind") == "train" or TRAIN_TOPICS["episodes"] in data.topics
            tables = training_tables(data, experiment_id) if is_training else rollout_tables(data, experiment_id)
        except Exception as exc:  # noqa: BLE001 - record it and go on with the next file
            log.warning("cannot index %s: %s", path, exc)
            rows["index_errors"].append({"run_id": run_id, "path": str(path), "error": f"{type(exc).__name__}: {exc}"})
            report.errors += 1
            continue
        for name in ("rollouts", "laps", "gate_passes"):
            rows[name].extend(tables[name])
        if tables["telemetry"] is not None:
            telemetry.add(tables["telemetry"])
            report.telemetry_rows += tables["telemetry"][2].shape[0]
        report.rollouts += len(tables["rollouts"])
    return report


def _experiment_readable(index_dir: Path, experiment_id: str) -> bool:
    path = index_dir / "experiments" / f"experiment_id={experiment_id}" / "experiment.parquet"
    try:
        return pq.read_metadata(path).num_rows == 1
    except (OSError, pa.ArrowException):
        return False


def write_experiment(root: Path, index_dir: Path, experiment_id: str, log_times_s: list[float] | None = None) -> None:
    """The experiment's row from its runs' fragments; ``log_times_s``: its log files' modification
    times (by default those of the files under ``root/logs``)."""
    runs_dir = index_dir / "runs" / f"experiment_id={experiment_id}"
    runs = pq.read_table(sorted(runs_dir.glob("*.parquet"))) if runs_dir.exists() and any(runs_dir.glob("*.parquet")) else None
    times = log_times_s if log_times_s is not None else [
        p.stat().st_mtime for run_dir in sorted((root / "logs" / experiment_id).glob("*")) for p in log_files(run_dir)]
    row = {
        "n_runs": 0 if runs is None else runs.num_rows,
        "n_rollouts": 0 if runs is None else int(pc.sum(runs["n_rollouts"]).as_py() or 0),
        "kinds": "" if runs is None else ",".join(sorted({k for ks in runs["kind"].to_pylist() for k in ks.split(",") if k})),
        "first_log_time": np.datetime64(int(min(times) * 1e6), "us").astype(object) if times else None,
        "last_log_time": np.datetime64(int(max(times) * 1e6), "us").astype(object) if times else None,
    }
    _write_fragment(index_dir / "experiments" / f"experiment_id={experiment_id}" / "experiment.parquet", _to_table("experiments", [row]))


def _experiment_stale(index_dir: Path, experiment_id: str) -> bool:
    """Whether the experiment's row is missing or older than one of its runs' fragments (runs that
    workers indexed themselves: the driver's index() then finds no stale run, yet has no row)."""
    row = index_dir / "experiments" / f"experiment_id={experiment_id}" / "experiment.parquet"
    if not row.exists():
        return True
    built = row.stat().st_mtime
    return any(p.stat().st_mtime > built for p in (index_dir / "runs" / f"experiment_id={experiment_id}").glob("*.parquet"))


def _stale(root: Path, index_dir: Path, experiment_id: str, run_id: str, compacted: dict[str, float]) -> bool:
    """Whether a run's logs changed since it was indexed (``compacted``: the experiment's compacted runs)."""
    fragment = fragment_path(index_dir, "runs", experiment_id, run_id)
    if fragment.exists():
        built = fragment.stat().st_mtime
    elif run_id in compacted:
        built = compacted[run_id]
    else:
        return True
    run_dir = root / "logs" / experiment_id / run_id
    return run_dir.stat().st_mtime > built or any(p.stat().st_mtime > built for p in log_files(run_dir))


def _expected_rows(rollouts: pa.Table) -> dict[str, int]:
    """The rows the other tables must hold for these ``rollouts`` rows (at least, for laps)."""
    kinds = rollouts["kind"].to_pylist()
    telemetry = rollouts["n_telemetry_rows"].to_pylist()
    gates = rollouts["gates_passed"].to_pylist()
    laps = rollouts["laps_completed"].to_pylist()
    simulated = [k != "train" for k in kinds]
    return {"telemetry": sum(n or 0 for n in telemetry),
            "gate_passes": sum(g or 0 for g, s in zip(gates, simulated, strict=True) if s),
            "laps": sum(1 if s and (n or 0) > 0 else (0 if s else (lap or 0))
                        for n, lap, s in zip(telemetry, laps, simulated, strict=True))}


def _check_fragments(files: dict[str, Path], n_rollouts: int | None = None) -> str | None:
    """Why the index files of a run (or of an experiment's compacted partitions) do not match what
    their ``rollouts`` rows claim, or None: a missing or unreadable file, a table short of rows."""
    try:
        if "runs" in files:
            runs = pq.read_table(files["runs"], columns=["n_rollouts"])
            n_rollouts = int(pc.sum(runs["n_rollouts"]).as_py() or 0)
        if not n_rollouts:
            return None
        if not files["rollouts"].exists():
            return f"{files['rollouts'].name} of rollouts is missing while runs counts {n_rollouts} rollout(s)"
        rollouts = pq.read_table(files["rollouts"], columns=["kind", "n_telemetry_rows", "gates_passed", "laps_completed"])
        if rollouts.num_rows != n_rollouts:
            return f"rollouts holds {rollouts.num_rows} rows, runs counts {n_rollouts}"
        for table, expected in _expected_rows(rollouts).items():
            path = files[table]
            if not path.exists():
                if expected:
                    return f"{path.name} of {table} is missing while the rollouts claim {expected} row(s)"
                continue
            rows = pq.read_metadata(path).num_rows
            if rows < expected or (table != "laps" and rows != expected):
                return f"{table} holds {rows} rows, the rollouts claim {expected}"
        if files["index_errors"].exists():
            pq.read_metadata(files["index_errors"])
    except (OSError, pa.ArrowException, KeyError) as exc:  # ArrowInvalid: a damaged Parquet file
        return f"unreadable: {type(exc).__name__}: {str(exc)[:200]}"
    return None


def _damaged_run(index_dir: Path, experiment_id: str, run_id: str) -> str | None:
    """Why a run's fragments are damaged (its ``runs`` fragment exists), or None."""
    files = {table: fragment_path(index_dir, table, experiment_id, run_id) for table in TABLES if table != "experiments"}
    problem = _check_fragments(files)
    return None if problem is None else f"run {experiment_id}/{run_id}: {problem}"


def _checked_compaction(index_dir: Path, experiment_id: str, report: IndexReport) -> dict[str, float]:
    """The experiment's compacted runs, after checking the manifest and the compacted files; when
    either is damaged both are removed (the caller re-indexes those runs from their logs)."""
    problem = None
    try:
        runs = compacted_runs(index_dir, experiment_id)
    except BadInputError as exc:
        runs, problem = {}, str(exc)
    if runs:
        files = {table: index_dir / table / f"experiment_id={experiment_id}" / COMPACTED
                 for table in TABLES if table != "experiments"}
        reason = _check_fragments(files) if files["runs"].exists() else "the compacted runs file is missing"
        if reason is None and pq.read_metadata(files["runs"]).num_rows != len(runs):
            reason = f"the compacted runs file does not hold the {len(runs)} run(s) of the manifest"
        problem = None if reason is None else f"compacted files of {experiment_id}: {reason}"
    if problem is None:
        return runs
    for table in TABLES:
        (index_dir / table / f"experiment_id={experiment_id}" / COMPACTED).unlink(missing_ok=True)
    manifest_path(index_dir, experiment_id).unlink(missing_ok=True)
    report.repaired.append(problem)
    log.warning("rebuilding from the logs: %s", problem)
    return {}


def _prune(index_dir: Path, logs: Path, wanted: set[str] | None) -> None:
    """Remove the fragments of runs and experiments whose logs no longer exist."""
    for table in TABLES:
        for partition in sorted((index_dir / table).glob("experiment_id=*")):
            experiment = partition.name.split("=", 1)[1]
            if wanted is not None and experiment not in wanted:
                continue
            if not (logs / experiment).is_dir():
                shutil.rmtree(partition, ignore_errors=True)
                continue
            for fragment in partition.glob("run-*.parquet"):
                if not (logs / experiment / fragment.stem.removeprefix("run-")).is_dir():
                    fragment.unlink(missing_ok=True)
    for manifest in sorted((index_dir / "_manifests").glob("experiment_id=*.json")):
        experiment = manifest.stem.split("=", 1)[1]
        if wanted is not None and experiment not in wanted:
            continue
        if not (logs / experiment).is_dir():
            manifest.unlink()
            continue
        for run_id in list(compacted_runs(index_dir, experiment)):
            if not (logs / experiment / run_id).is_dir():
                remove_compacted_run(index_dir, experiment, run_id)


def index(root: str | Path, *, experiments: Iterable[str] | None = None, rebuild: bool = False) -> IndexReport:
    """Index every run under ``<root>/logs`` (only the changed ones unless ``rebuild``), the planned
    references under ``<root>/references`` (table ``reference_laps``), then the catalog.

    ``rebuild`` recreates the whole index from the logs into a new folder and swaps it in (with
    ``experiments``, only their partitions are recreated). Fragments of runs whose logs are gone
    are removed.
    """
    from datasets.catalog import build_catalog  # late: the catalog imports the table list

    root = Path(root)
    logs = root / "logs"
    index_dir = root / "index"
    wanted = set(experiments) if experiments is not None else None
    swap = rebuild and wanted is None
    target = root / f"index.new{os.getpid()}" if swap else index_dir
    total = IndexReport()
    for exp_dir in sorted(p for p in logs.glob("*") if p.is_dir()) if logs.exists() else []:
        if wanted is not None and exp_dir.name not in wanted:
            continue
        if rebuild and not swap:
            for table in TABLES:
                shutil.rmtree(index_dir / table / f"experiment_id={exp_dir.name}", ignore_errors=True)
            manifest_path(index_dir, exp_dir.name).unlink(missing_ok=True)
        repaired = len(total.repaired)
        compacted = {} if rebuild else _checked_compaction(index_dir, exp_dir.name, total)
        touched = len(total.repaired) > repaired
        for run_dir in sorted(p for p in exp_dir.glob("*") if p.is_dir()):
            if not rebuild:
                if _stale(root, index_dir, exp_dir.name, run_dir.name, compacted):
                    pass
                elif run_dir.name in compacted or (problem := _damaged_run(index_dir, exp_dir.name, run_dir.name)) is None:
                    continue
                else:
                    total.repaired.append(problem)
                    log.warning("re-indexing: %s", problem)
            report = index_run(root, exp_dir.name, run_dir.name, index_dir=target)
            touched = True
            for name in ("runs", "rollouts", "telemetry_rows", "errors"):
                setattr(total, name, getattr(total, name) + getattr(report, name))
        if touched or rebuild or _experiment_stale(target, exp_dir.name) or not _experiment_readable(target, exp_dir.name):
            write_experiment(root, target, exp_dir.name)
    total.references, total.reference_errors = index_references(root, index_dir=target, rebuild=rebuild)
    if swap:
        old = root / f"index.old{os.getpid()}"
        if index_dir.exists():
            os.replace(index_dir, old)
        if target.exists():
            os.replace(target, index_dir)
        shutil.rmtree(old, ignore_errors=True)
    else:
        _prune(index_dir, logs, wanted)
    build_catalog(root)
    return total


__all__ = ["TABLES", "IndexReport", "index", "index_run", "publish_run", "rollout_tables"]
