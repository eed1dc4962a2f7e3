"""A generic motion-capture CSV: time, position and orientation, optionally throttle, voltage, current.

The column names and units come from a small YAML mapping (``--mapping FILE``), checked with
errors that name its line and field:

    time: {column: t, unit: s}                         # s | ms | us | ns
    position: {columns: [x, y, z], unit: m}            # m | cm | mm
    orientation: {columns: [qx, qy, qz, qw], order: xyzw}   # xyzw | wxyz
    frame: enu                                         # enu (world ENU, body FLU) | ned (world NED, body FRD)
    throttle: {columns: [m0, m1, m2, m3], unit: fraction}   # optional; fraction | percent | pwm_us (1000-2000)
    voltage: {column: vbat, unit: V}                   # optional; V | mV
    current: {column: ibat, unit: A}                   # optional; A | mA
    delimiter: ","                                     # optional

Velocity is not a mocap quantity: it is derived from the positions by central differences over
the logged times (``numpy.gradient``), so speeds and accelerations index as for other sources.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from datasets.importers.base import (
    ImportedLog,
    ImportOptions,
    canonical,
    check_nan_runs,
    check_time,
    ned_to_enu,
    quat_ned_frd_to_enu_flu,
    require_columns,
)
from datasets.importers.csv_table import read_csv
from sim.config_io import load_model
from sim.errors import BadInputError

FORMAT = "mocap"
TIME_NS = {"s": 1e9, "ms": 1e6, "us": 1e3, "ns": 1.0}
LENGTH_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}
VOLTS = {"V": 1.0, "mV": 1e-3}
AMPS = {"A": 1.0, "mA": 1e-3}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TimeColumn(_Strict):
    column: str
    unit: Literal["s", "ms", "us", "ns"]


class PositionColumns(_Strict):
    columns: Annotated[list[str], Field(min_length=3, max_length=3)]
    unit: Literal["m", "cm", "mm"]


class OrientationColumns(_Strict):
    columns: Annotated[list[str], Field(min_length=4, max_length=4)]
    order: Literal["xyzw", "wxyz"]


class ThrottleColumns(_Strict):
    columns: Annotated[list[str], Field(min_length=4, max_length=4)]
    unit: Literal["fraction", "percent", "pwm_us"]


class VoltageColumn(_Strict):
    column: str
    unit: Literal["V", "mV"]


class CurrentColumn(_Strict):
    column: str
    unit: Literal["A", "mA"]


class MocapMapping(_Strict):
    time: TimeColumn
    position: PositionColumns
    orientation: OrientationColumns
    frame: Literal["enu", "ned"]
    throttle: ThrottleColumns | None = None
    voltage: VoltageColumn | None = None
    current: CurrentColumn | None = None
    delimiter: Annotated[str, Field(min_length=1, max_length=1)] = ","

    def columns(self) -> list[str]:
        out = [self.time.column, *self.position.columns, *self.orientation.columns]
        if self.throttle:
            out += self.throttle.columns
        out += [c.column for c in (self.voltage, self.current) if c is not None]
        return out


def read(path: Path, options: ImportOptions) -> ImportedLog:
    path = Path(path)
    if options.mapping is None:
        raise BadInputError("a mocap CSV needs its column mapping: --mapping FILE.yaml", where="--mapping")
    mapping = load_model(MocapMapping, options.mapping)
    csv = read_csv(path, delimiter=mapping.delimiter)
    require_columns(csv.columns, mapping.columns(), str(path))
    stamps = csv.integers(mapping.time.column)
    raw_t = stamps if stamps is not None else csv.numbers(mapping.time.column)
    check_time(raw_t, csv.where, mapping.time.column)
    scale = TIME_NS[mapping.time.unit]
    if stamps is not None and scale >= 1:
        t_ns = (stamps - stamps[0]) * int(scale)
    else:
        t_ns = np.round((raw_t - raw_t[0]) * scale).astype(np.int64)
    if np.any(np.diff(t_ns) <= 0):  # distinct in the file, equal once in ns
        k = int(np.flatnonzero(np.diff(t_ns) <= 0)[0]) + 1
        raise BadInputError(f"{mapping.time.column}: time does not advance by at least 1 ns", where=csv.where(k))

    def block(columns: list[str]) -> np.ndarray:
        out = np.stack([csv.numbers(c) for c in columns], axis=1)
        check_nan_runs(",".join(columns), out, t_ns, csv.where_rows)
        return out

    position = block(mapping.position.columns) * LENGTH_M[mapping.position.unit]
    q = block(mapping.orientation.columns)
    q = q[:, [1, 2, 3, 0]] if mapping.orientation.order == "wxyz" else q
    norm = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.isfinite(norm) & (np.abs(norm - 1) > 0.05))
    if bad.size:
        raise BadInputError(f"orientation {mapping.orientation.columns} has norm {norm[bad[0]]:.3f}, not a unit quaternion "
                            f"(is the order {mapping.orientation.order} right?)", where=csv.where(int(bad[0])))
    if mapping.frame == "ned":
        position, q = ned_to_enu(position), quat_ned_frd_to_enu_flu(q)
    else:
        q = canonical(q)
    values: dict[str, np.ndarray] = {"position_m": position, "orientation_xyzw": q,
                                     "velocity_mps": velocity_from_positions(t_ns, position)}
    if mapping.throttle:
        throttle = block(mapping.throttle.columns)
        unit = mapping.throttle.unit
        throttle = throttle / 100.0 if unit == "percent" else (throttle - 1000.0) / 1000.0 if unit == "pwm_us" else throttle
        values["motor_throttle"] = np.clip(throttle, 0.0, 1.0)
    if mapping.voltage:
        values["battery_voltage_v"] = block([mapping.voltage.column])[:, 0] * VOLTS[mapping.voltage.unit]
    if mapping.current:
        values["battery_current_a"] = block([mapping.current.column])[:, 0] * AMPS[mapping.current.unit]
    return ImportedLog(FORMAT, path, t_ns, values, pilot_kind="human",
                       metadata={"source_rows": str(csv.rows), "mocap_frame": mapping.frame},
                       attachments={"mapping.yaml": ("text/yaml", Path(options.mapping).read_bytes())})


def velocity_from_positions(t_ns: np.ndarray, position_m: np.ndarray) -> np.ndarray:
    """Central differences (one-sided at the ends) of the positions over the logged times."""
    return np.gradient(position_m, t_ns / 1e9, axis=0)
