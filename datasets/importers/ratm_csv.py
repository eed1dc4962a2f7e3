"""The synchronised CSV of the "Race Against the Machine" drone-racing dataset (TII, CC BY 4.0).

Schema (the dataset README's column table, ``tii-racing/drone-racing-dataset``, and its
``scripts/data_interpolation.py`` that writes the files): ``elapsed_time`` (s), ``timestamp`` (µs),
``img_filename``, ``accel_[x/y/z]`` (m/s²), ``gyro_[x/y/z]`` (rad/s), ``thrust[0-3]`` (normalised,
[0, 1]), ``channels_[roll/pitch/thrust/yaw]`` and ``aux[1-4]`` (RC, 1000-2000), ``vbat`` (V),
``drone_[x/y/z]`` (m), ``drone_[roll/pitch/yaw]`` (rad), ``drone_velocity_linear_[x/y/z]``,
``drone_velocity_angular_[x/y/z]``, ``drone_residual``, ``drone_rot[0-8]``, and per gate 1-4
``gate<k>_int_[x/y/z]``, ``_[roll/pitch/yaw]``, ``_residual``, ``_rot[0-8]`` and
``gate<k>_marker[1-4]_[x/y/z]``.

Mapping (world = the arena's motion-capture frame, z up, as the dataset's controller assumes with
gravity along -z; body x forward, z up):

    timestamp (µs)                      -> t_ns (since the first row)
    drone_x/y/z                         -> position_m
    drone_rot[0-8]                      -> orientation_xyzw; stored column-major (the dataset's scripts
                                           transpose it: R = reshape(3, 3).T), R = world_from_body
    drone_velocity_linear_x/y/z         -> velocity_mps (the README's unit "m/s^2" is a typo: it is the
                                           filtered difference of positions over time)
    drone_velocity_angular_x/y/z        -> body_rates_radps = R^T w: the dataset computes w from
                                           dR/dt R^T, the angular velocity in the world frame
    thrust[0-3]                         -> motor_throttle
    vbat                                -> battery_voltage_v
    channels_roll/pitch/thrust/yaw      -> rc_roll_us, rc_pitch_us, rc_thrust_us, rc_yaw_us (own signals)

IMU, Euler angles, residuals, image names and gate poses are not imported. Flights are named
``flight-<NN><p|a>-<trajectory>``: ``p`` piloted (``pilot_kind: human``), ``a`` autonomous (the
dataset's position controller, ``pilot_kind: scripted``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from datasets.importers.base import (
    ImportedLog,
    ImportOptions,
    check_nan_runs,
    check_time,
    quat_from_matrix,
    require_columns,
)
from datasets.importers.csv_table import read_csv
from sim.errors import BadInputError
from sim.signals import Signal

FORMAT = "ratm"
POSITION = ["drone_x", "drone_y", "drone_z"]
ROTATION = [f"drone_rot[{k}]" for k in range(9)]
REQUIRED = ["timestamp", *POSITION, *ROTATION]
GROUPS = {  # signal -> its columns (all or none of a group)
    "velocity_mps": ["drone_velocity_linear_x", "drone_velocity_linear_y", "drone_velocity_linear_z"],
    "angular_world": ["drone_velocity_angular_x", "drone_velocity_angular_y", "drone_velocity_angular_z"],
    "motor_throttle": [f"thrust[{k}]" for k in range(4)],
    "battery_voltage_v": ["vbat"],
    "rc": ["channels_roll", "channels_pitch", "channels_thrust", "channels_yaw"],
}
RC_SIGNALS = tuple(Signal(f"rc_{axis}_us", (f"rc_{axis}_us",), "us", description=f"RC {axis} channel (1000-2000 µs)")
                   for axis in ("roll", "pitch", "thrust", "yaw"))
ROTATION_TOLERANCE = 1e-2
FLIGHT_NAME = re.compile(r"flight-\d+([ap])-")


def pilot_kind_of(path: Path) -> str | None:
    match = FLIGHT_NAME.search(path.name)
    return None if match is None else {"p": "human", "a": "scripted"}[match.group(1)]


def read(path: Path, options: ImportOptions) -> ImportedLog:
    path = Path(path)
    kind = options.pilot_kind or pilot_kind_of(path)
    if kind is None:
        raise BadInputError("cannot tell a piloted flight from an autonomous one: the file name is not "
                            "flight-<NN><p|a>-..., so pass --pilot-kind", where=str(path))
    csv = read_csv(path)
    require_columns(csv.columns, REQUIRED, str(path))
    for name, columns in GROUPS.items():
        present = [c for c in columns if c in csv.columns]
        if present and len(present) < len(columns):
            raise BadInputError(f"has {', '.join(present)} but not {', '.join(c for c in columns if c not in present)} "
                                f"({name} needs all of them)", where=str(path))
    stamps = csv.integers("timestamp")
    t_us = stamps if stamps is not None else csv.numbers("timestamp")
    check_time(t_us, csv.where, "timestamp")
    t_ns = ((np.asarray(t_us, dtype=np.int64) if stamps is not None else np.round(t_us).astype(np.int64)) - int(t_us[0])) * 1000

    def block(columns: list[str]) -> np.ndarray:
        out = np.stack([csv.numbers(c) for c in columns], axis=1)
        check_nan_runs(",".join(columns) if len(columns) <= 4 else f"{columns[0]}..{columns[-1]}", out, t_ns, csv.where_rows)
        return out

    position = block(POSITION)
    rot = block(ROTATION).reshape(-1, 3, 3).transpose(0, 2, 1)  # column-major in the file: R = reshape(3, 3).T
    finite = np.isfinite(rot).all(axis=(1, 2))
    error = np.zeros(len(rot))
    error[finite] = np.abs(np.einsum("rji,rjk->rik", rot[finite], rot[finite]) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero(error > ROTATION_TOLERANCE)
    if bad.size:
        raise BadInputError(f"drone_rot[0-8] is not a rotation matrix (|R^T R - I| = {error[bad[0]]:.3g})",
                            where=csv.where(int(bad[0])))
    quaternion = np.full((len(rot), 4), np.nan)
    quaternion[finite] = quat_from_matrix(rot[finite])
    values: dict[str, np.ndarray] = {"position_m": position, "orientation_xyzw": quaternion}
    own: tuple[Signal, ...] = ()
    if "drone_velocity_linear_x" in csv.columns:
        values["velocity_mps"] = block(GROUPS["velocity_mps"])
    if "drone_velocity_angular_x" in csv.columns:
        w_world = block(GROUPS["angular_world"])
        values["body_rates_radps"] = np.einsum("rji,rj->ri", rot, w_world)  # R^T w
    if "thrust[0]" in csv.columns:
        throttle = block(GROUPS["motor_throttle"])
        _check_range(throttle, 0.0, 1.0, "thrust[0-3]", csv)
        values["motor_throttle"] = throttle
    if "vbat" in csv.columns:
        values["battery_voltage_v"] = block(["vbat"])[:, 0]
    if "channels_roll" in csv.columns:
        rc = block(GROUPS["rc"])
        for k, signal in enumerate(RC_SIGNALS):
            values[signal.name] = rc[:, k]
        own = RC_SIGNALS
    return ImportedLog(FORMAT, path, t_ns, values, own_signals=own, pilot_kind=kind,
                       metadata={"source_rows": str(csv.rows), "log_start_us": str(int(t_us[0]))})


def _check_range(values: np.ndarray, low: float, high: float, name: str, csv) -> None:
    finite = np.where(np.isfinite(values), values, low)
    bad = np.flatnonzero(((finite < low - 1e-6) | (finite > high + 1e-6)).any(axis=1))
    if bad.size:
        raise BadInputError(f"{name} outside [{low:g}, {high:g}] (normalised thrust): {values[bad[0]].tolist()}",
                            where=csv.where(int(bad[0])))
