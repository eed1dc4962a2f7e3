"""The Parquet tables of the index: their schemas (the SQL contract of DESIGN.md).

The ``telemetry`` schema derives from the signal declarations (:mod:`sim.signals`). Telemetry
values are stored as float32 (micrometres at 100 m, well below any sensor's noise) to
halve what the indexer writes and DuckDB scans; times are int64 nanoseconds.
"""

from __future__ import annotations

import pyarrow as pa

from sim.signals import TELEMETRY, SignalSet

ROLLOUT_COLUMNS = [
    ("rollout_id", pa.string()), ("run_id", pa.string()), ("controller", pa.string()), ("pilot", pa.string()),
    ("pilot_kind", pa.string()), ("model", pa.string()), ("track", pa.string()),
]

_ARROW_TYPES = {"float32": pa.float32(), "int64": pa.int64()}


def telemetry_schema(signals: SignalSet) -> pa.Schema:
    """The ``telemetry`` table for ``signals``: the rollout key columns, then every signal's columns
    (with its unit, frame and description as field metadata, which pyarrow and polars show)."""
    fields = [pa.field(name, dtype) for name, dtype in ROLLOUT_COLUMNS]
    for signal in signals:
        meta = {"signal": signal.name, "unit": signal.unit, "frame": signal.frame, "description": signal.description}
        for column in signal.columns:
            fields.append(pa.field(column, _ARROW_TYPES[signal.dtype], nullable=signal.nullable, metadata=meta))
    return pa.schema(fields)


SCHEMAS: dict[str, pa.Schema] = {
    "experiments": pa.schema([("n_runs", pa.int64()), ("n_rollouts", pa.int64()), ("kinds", pa.string()),
                              ("first_log_time", pa.timestamp("us")), ("last_log_time", pa.timestamp("us"))]),
    "runs": pa.schema([("run_id", pa.string()), ("kind", pa.string()), ("n_rollouts", pa.int64()),
                       ("controllers", pa.string()), ("tracks", pa.string()), ("models", pa.string())]),
    "rollouts": pa.schema([
        *ROLLOUT_COLUMNS, ("kind", pa.string()), ("drone", pa.string()), ("seed", pa.int64()), ("git_sha", pa.string()),
        ("path", pa.string()), ("complete_file", pa.bool_()), ("outcome", pa.string()), ("crash_reason", pa.string()),
        ("success", pa.bool_()), ("duration_s", pa.float64()), ("gates_passed", pa.int64()), ("laps_completed", pa.int64()),
        ("n_telemetry_rows", pa.int64()), ("metadata_json", pa.string()),
    ]),
    "laps": pa.schema([
        *ROLLOUT_COLUMNS, ("lap_id", pa.string()), ("lap_index", pa.int64()), ("complete", pa.bool_()),
        ("lap_time_s", pa.float64()), ("t_start_ns", pa.int64()), ("t_end_ns", pa.int64()), ("gates_passed", pa.int64()),
        ("max_speed_kmh", pa.float64()), ("max_accel_g", pa.float64()), ("throttle_saturation_frac", pa.float64()),
        ("min_voltage_v", pa.float64()), ("voltage_drop_v", pa.float64()), ("min_gate_margin_m", pa.float64()),
        ("n_telemetry_rows", pa.int64()),
    ]),
    "gate_passes": pa.schema([
        *ROLLOUT_COLUMNS, ("lap_id", pa.string()), ("lap_index", pa.int64()), ("gate_index", pa.int64()),
        ("t_ns", pa.int64()), ("speed_mps", pa.float64()), ("margin_m", pa.float64()),
    ]),
    "telemetry": telemetry_schema(TELEMETRY),
    "index_errors": pa.schema([("run_id", pa.string()), ("path", pa.string()), ("error", pa.string())]),
}

TABLES = tuple(SCHEMAS)

