"""The names of the MCAP contract (docs/ARCHITECTURE.md), in a module that imports nothing heavy.

Readers (replay, the indexer's reader) take them from here; the writers re-export them.
"""

from __future__ import annotations

TOPICS = {
    "tf": "/tf",
    "pose": "/drone/pose",
    "gates": "/track/gates",
    "telemetry": "/drone/telemetry",
    "block": "/drone/telemetry_block",
    "events": "/race/events",
}
TRAIN_TOPICS = {"block": "/train/block", "episodes": "/train/episodes"}
RUN_METADATA = "run"
SIGNALS_METADATA = "signals"
"""Metadata record of every rollout file since 2026-12-16: one entry per signal the file carries,
its declaration (sim.signals.Signal) as JSON; readers type a file's columns from it."""
# telemetry block columns of files written before 2026-12-16 -> today's column names
# (sim.signals.TELEMETRY); the other old names (t_ns, step, qx..qw, voltage_v, ...) are unchanged
LEGACY_BLOCK_COLUMNS = {
    "px": "px_m", "py": "py_m", "pz": "pz_m", "vx": "vx_mps", "vy": "vy_mps", "vz": "vz_mps",
    "wx": "wx_radps", "wy": "wy_radps", "wz": "wz_radps", "collective_cmd": "collective_cmd_mps2",
    "wcmdx": "wx_cmd_radps", "wcmdy": "wy_cmd_radps", "wcmdz": "wz_cmd_radps",
    "f0": "thrust0_n", "f1": "thrust1_n", "f2": "thrust2_n", "f3": "thrust3_n",
    "u0": "throttle0", "u1": "throttle1", "u2": "throttle2", "u3": "throttle3",
}  # fmt: skip
