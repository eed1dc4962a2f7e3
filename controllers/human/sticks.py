"""Where a pilot's sticks come from: one small protocol, a scripted replay, and a recorder.

    source.read(t_s) -> Sticks        # the latest stick positions (roll, pitch, yaw in [-1, 1], throttle in [0, 1])
    source.close()

``t_s`` is the race time (seconds since the session's race start): a live device ignores it and
returns what the pilot holds now; a scripted source returns the recorded sample in force at that time.

A source that can no longer say where the sticks are raises :class:`StickLostError` from ``read``
(device unplugged, no motion for its stale time, values not finite or out of range, a recording
that ran out). That is the failsafe trigger: the flight loop must stop flying the pilot's commands
and hand the drone to the safety supervisor (its ``stick_lost`` trigger: hover, then land).

The stick file format (what recording writes and replay reads) is CSV with the header
``t_s,roll,pitch,yaw,throttle`` (floats written with repr, so a replay is bit-exact), or NPZ with
those five arrays. Times are strictly increasing.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from sim.errors import BadInputError, LinkLostError

COLUMNS = ("t_s", "roll", "pitch", "yaw", "throttle")


class Sticks(NamedTuple):
    """Normalised stick positions at race time ``t_s``."""

    t_s: float
    roll: float
    pitch: float
    yaw: float
    throttle: float


class StickLostError(LinkLostError):
    """The pilot's sticks can no longer be read: the failsafe trigger of a human-flown session.

    ``reason`` says why (``"device removed"``, ``"no stick motion for 2.0 s"``, ``"axis 1 reads nan"``,
    ``"end of recording"``, ``"no joystick connected"``) and ``t_s`` the race time it was detected."""

    def __init__(self, reason: str, *, t_s: float | None = None) -> None:
        self.reason, self.t_s = reason, t_s
        super().__init__(f"stick lost: {reason}" + (f" at t = {t_s:.3f} s" if t_s is not None else ""))


@runtime_checkable
class StickSource(Protocol):
    def read(self, t_s: float) -> Sticks:
        """The sticks in force at race time ``t_s``; raises StickLostError when they cannot be known."""

    def close(self) -> None:
        """Release the device or file."""


def check_sticks(sticks: Sticks) -> Sticks:
    """Refuse non-finite or out-of-range sticks (a broken device or file) with StickLostError."""
    for name, value, low in (("roll", sticks.roll, -1.0), ("pitch", sticks.pitch, -1.0), ("yaw", sticks.yaw, -1.0),
                             ("throttle", sticks.throttle, 0.0)):
        if not math.isfinite(value) or not low - 1e-9 <= value <= 1.0 + 1e-9:
            raise StickLostError(f"{name} reads {value!r}", t_s=sticks.t_s)
    return sticks


def load_sticks(path: str | Path) -> np.ndarray:
    """A stick file as a [T, 5] float64 array (t_s, roll, pitch, yaw, throttle); bad files raise
    BadInputError naming the file and line (CSV) or array (NPZ)."""
    path = Path(path)
    if not path.is_file():
        raise BadInputError("no such stick file", where=str(path))
    if path.suffix == ".npz":
        with np.load(path) as data:
            missing = [c for c in COLUMNS if c not in data]
            if missing:
                raise BadInputError(f"missing arrays {missing} (a stick file holds {list(COLUMNS)})", where=str(path))
            lengths = {c: data[c].shape for c in COLUMNS}
            if len({shape for shape in lengths.values()}) != 1 or len(lengths["t_s"]) != 1:
                raise BadInputError(f"the arrays must be 1-D and of one length, got {lengths}", where=str(path))
            table = np.stack([data[c].astype(np.float64) for c in COLUMNS], -1)
        rows = [f"{path}: row {k}" for k in range(len(table))]
    else:
        with path.open(newline="") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if header is None or tuple(h.strip() for h in header) != COLUMNS:
                raise BadInputError(f"the header must be {','.join(COLUMNS)}, got {header}", where=f"{path}:1")
            values, rows = [], []
            for line, row in enumerate(reader, start=2):
                if len(row) != len(COLUMNS):
                    raise BadInputError(f"expected {len(COLUMNS)} values, got {len(row)}", where=f"{path}:{line}")
                try:
                    values.append([float(v) for v in row])
                except ValueError as exc:
                    raise BadInputError(f"not a number: {exc}", where=f"{path}:{line}") from None
                rows.append(f"{path}:{line}")
        table = np.asarray(values, dtype=np.float64).reshape(-1, len(COLUMNS))
    if len(table) == 0:
        raise BadInputError("no samples", where=str(path))
    bad = ~np.isfinite(table).all(axis=1)
    bad |= (np.abs(table[:, 1:4]) > 1).any(axis=1) | (table[:, 4] < 0) | (table[:, 4] > 1)
    if bad.any():
        raise BadInputError("sticks must be finite, roll/pitch/yaw in [-1, 1] and throttle in [0, 1]: "
                            f"{table[np.argmax(bad)].tolist()}", where=rows[int(np.argmax(bad))])
    steps = np.diff(table[:, 0])
    if (steps <= 0).any():
        k = int(np.argmax(steps <= 0)) + 1
        raise BadInputError(f"times must increase strictly (t_s {table[k, 0]!r} after {table[k - 1, 0]!r})", where=rows[k])
    return table


def save_sticks(path: str | Path, samples: list[Sticks] | np.ndarray) -> Path:
    """Write samples to a stick file (CSV or, by its suffix, NPZ)."""
    path = Path(path)
    table = np.asarray(samples, dtype=np.float64).reshape(-1, len(COLUMNS))
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".npz":
        np.savez(path, **{c: table[:, k] for k, c in enumerate(COLUMNS)})
    else:
        with path.open("w", newline="") as f:
            f.write(",".join(COLUMNS) + "\n")
            for row in table:
                f.write(",".join(repr(float(v)) for v in row) + "\n")
    return path


class ScriptedSticks:
    """Replays a stick file: ``read(t_s)`` is the last sample recorded at or before ``t_s`` (zero-order
    hold, as a receiver holds its last frame), so a replay at the recorded times is exact.

    Before the first sample it returns the first; after the last one (``end_s``, the recording's end
    plus ``hold_s``) it raises StickLostError("end of recording") unless ``on_end == "hold"``."""

    def __init__(self, path: str | Path, *, on_end: str = "lost", hold_s: float = 0.05) -> None:
        if on_end not in ("lost", "hold"):
            raise BadInputError(f"on_end must be lost or hold, got {on_end!r}")
        self.path = Path(path)
        self.table = load_sticks(self.path)
        self.on_end, self.end_s = on_end, float(self.table[-1, 0]) + hold_s

    def read(self, t_s: float) -> Sticks:
        if self.on_end == "lost" and t_s > self.end_s:
            raise StickLostError("end of recording", t_s=t_s)
        k = max(int(np.searchsorted(self.table[:, 0], t_s + 1e-12, side="right")) - 1, 0)
        row = self.table[k]
        return Sticks(float(t_s), float(row[1]), float(row[2]), float(row[3]), float(row[4]))

    def close(self) -> None:
        return None


class RecordingSticks:
    """Wraps a source and keeps every sample it reads (one per race time); ``save(path)`` writes them
    as a stick file."""

    def __init__(self, source: StickSource) -> None:
        self.source = source
        self.samples: list[Sticks] = []

    def read(self, t_s: float) -> Sticks:
        sticks = self.source.read(t_s)
        if not self.samples or sticks.t_s > self.samples[-1].t_s:
            self.samples.append(sticks)
        return sticks

    def save(self, path: str | Path) -> Path:
        return save_sticks(path, self.samples)

    def close(self) -> None:
        self.source.close()
