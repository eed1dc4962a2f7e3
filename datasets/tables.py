"""The Parquet tables of the index: their schemas (the SQL contract of DESIGN.md).

Telemetry values are stored as float32 (micrometres at 100 m, well below any sensor's noise) to
halve what the indexer writes and DuckDB scans; times are int64 nanoseconds.
"""

from __future__ import annotations

import pyarrow as pa

ROLLOUT_COLUMNS = [
    ("rollout_id", pa.string()), ("run_id", pa.string()), ("controller", pa.string()), ("pilot", pa.string()),
    ("pilot_kind", pa.string()), ("model", pa.string()), ("track", pa.string()),
]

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
    "telemetry": pa.schema([
        *ROLLOUT_COLUMNS, ("lap_index", pa.int64()), ("t_ns", pa.int64()), ("step", pa.int64()),
        ("px_m", pa.float32()), ("py_m", pa.float32()), ("pz_m", pa.float32()),
        ("vx_mps", pa.float32()), ("vy_mps", pa.float32()), ("vz_mps", pa.float32()), ("speed_mps", pa.float32()),
        ("qx", pa.float32()), ("qy", pa.float32()), ("qz", pa.float32()), ("qw", pa.float32()),
        ("wx_radps", pa.float32()), ("wy_radps", pa.float32()), ("wz_radps", pa.float32()),
        ("collective_cmd_mps2", pa.float32()), ("wx_cmd_radps", pa.float32()), ("wy_cmd_radps", pa.float32()),
        ("wz_cmd_radps", pa.float32()),
        ("thrust0_n", pa.float32()), ("thrust1_n", pa.float32()), ("thrust2_n", pa.float32()), ("thrust3_n", pa.float32()),
        ("throttle0", pa.float32()), ("throttle1", pa.float32()), ("throttle2", pa.float32()), ("throttle3", pa.float32()),
        ("voltage_v", pa.float32()), ("current_a", pa.float32()), ("reward", pa.float32()), ("target_gate", pa.int64()),
    ]),
    "index_errors": pa.schema([("run_id", pa.string()), ("path", pa.string()), ("error", pa.string())]),
}

TABLES = tuple(SCHEMAS)

# telemetry block column -> telemetry table column
TELEMETRY_RENAMES = {
    "px": "px_m", "py": "py_m", "pz": "pz_m", "vx": "vx_mps", "vy": "vy_mps", "vz": "vz_mps",
    "wx": "wx_radps", "wy": "wy_radps", "wz": "wz_radps", "collective_cmd": "collective_cmd_mps2",
    "wcmdx": "wx_cmd_radps", "wcmdy": "wy_cmd_radps", "wcmdz": "wz_cmd_radps",
    "f0": "thrust0_n", "f1": "thrust1_n", "f2": "thrust2_n", "f3": "thrust3_n",
    "u0": "throttle0", "u1": "throttle1", "u2": "throttle2", "u3": "throttle3",
}
