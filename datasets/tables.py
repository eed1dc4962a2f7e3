"""The Parquet tables of the index: their schemas (the SQL contract of docs/ARCHITECTURE.md).

The ``telemetry`` schema derives from the signal declarations (:mod:`sim.signals`). Telemetry
values are stored as float32 (micrometres at 100 m, well below any sensor's noise) to
halve what the indexer writes and DuckDB scans; times are int64 nanoseconds.

The tables of :data:`SCHEMAS` hold what experiments logged, partitioned by experiment
(``index/<table>/experiment_id=<id>/``). :data:`GLOBAL_SCHEMAS` holds the tables of the storage
root as a whole, not of an experiment: ``reference_laps``, one row per planned time-optimal
reference (``<root>/references/<key>.npz``), one file per reference (``index/reference_laps/<key>.parquet``).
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
        # flights (NULL otherwise): the safety supervisor's trigger and the real-time loop's figures
        ("failsafe_reason", pa.string()), ("cycles", pa.int64()), ("loop_time_p50_ms", pa.float64()),
        ("loop_time_p99_ms", pa.float64()), ("loop_time_max_ms", pa.float64()), ("loop_jitter_p99_ms", pa.float64()),
        ("deadline_misses", pa.int64()), ("missed_per_1000", pa.float64()), ("link_latency_p50_ms", pa.float64()),
        ("link_latency_p99_ms", pa.float64()),
    ]),
    "laps": pa.schema([  # drone: since 2026-12 (issue 17); older fragments read it as NULL (catalog._table_view)
        *ROLLOUT_COLUMNS, ("drone", pa.string()), ("lap_id", pa.string()), ("lap_index", pa.int64()), ("complete", pa.bool_()),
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
"""The experiment-partitioned tables."""


def _field(name: str, dtype: pa.DataType, unit: str, description: str, nullable: bool = True) -> pa.Field:
    return pa.field(name, dtype, nullable=nullable, metadata={"unit": unit, "description": description})


REFERENCE_LAPS_SCHEMA = pa.schema([
    _field("track", pa.string(), "", "track name (the track file's name:)", nullable=False),
    _field("drone", pa.string(), "", "drone name", nullable=False),
    _field("model", pa.string(), "", "dynamics model the planner optimised on (nominal)"),
    _field("cache_key", pa.string(), "", "hash of every planner input; the file is references/<cache_key>.npz",
           nullable=False),
    _field("first_lap_s", pa.float64(), "s", "the race's first lap: from hover at the start to the first passage of "
           "the last gate (compare with lap_index 0)"),
    _field("lap_s", pa.float64(), "s", "the periodic (flying) lap, last gate to last gate; NULL when the reference "
           "was planned without a periodic lap (compare with lap_index >= 1)"),
    _field("num_gates", pa.int64(), "", "gates per lap"),
    _field("planner_config_json", pa.string(), "", "the planner's config (controllers.oc.config.PlannerConfig) as JSON"),
    _field("formulation", pa.string(), "", "the planner's formulation version"),
    _field("solver_status", pa.string(), "", "IPOPT's return status of the full-model solve"),
    _field("solver_iterations", pa.int64(), "", "IPOPT iterations of the full-model solve"),
    _field("wall_s", pa.float64(), "s", "wall-clock time of the whole plan (point-mass guess included)"),
    _field("cpu_s", pa.float64(), "s", "CPU time of the plan (process time; NULL for files planned before it was recorded)"),
    _field("git_sha", pa.string(), "", "commit of the code that planned it (\"\" when unknown)"),
    _field("code_version_json", pa.string(), "", "datasets.provenance.CodeVersion of the planning code as JSON"),
    _field("created_time", pa.timestamp("us"), "", "when it was planned, UTC (the file's time when not recorded)"),
    _field("path", pa.string(), "", "the reference file"),
])

GLOBAL_SCHEMAS: dict[str, pa.Schema] = {"reference_laps": REFERENCE_LAPS_SCHEMA}
"""Tables of the whole storage root (no experiment partition)."""

