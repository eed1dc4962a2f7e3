"""The names of the MCAP contract (DESIGN.md), in a module that imports nothing heavy.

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
# one matrix row per rollout and step holds every telemetry value, in this order (the writer keeps
# float64; telemetry blocks store t_ns as int64 and the other columns as float32)
BLOCK_COLUMNS = (
    "t_ns", "step", "px", "py", "pz", "vx", "vy", "vz", "qx", "qy", "qz", "qw", "wx", "wy", "wz",
    "collective_cmd", "wcmdx", "wcmdy", "wcmdz", "f0", "f1", "f2", "f3", "u0", "u1", "u2", "u3",
    "voltage_v", "current_a", "reward", "target_gate", "lap_index", "speed_mps",
)  # fmt: skip
INTEGER_COLUMNS = frozenset({"t_ns", "step", "target_gate", "lap_index"})
