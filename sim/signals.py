"""The telemetry signals, declared once: every schema of a rollout derives from :data:`TELEMETRY`.

A :class:`Signal` is one named quantity with its unit, frame, dtype and whether it may be NULL;
it is one field of the per-step protobuf message ``racing.Telemetry`` (a scalar, a vector, a
quaternion or one value per motor) and one or more columns of the columnar telemetry block and of
the Parquet ``telemetry`` table. ``datasets.schemas`` (protobuf), ``datasets.fixed_encoding``
(the vectorised encoder), ``datasets.tables`` (Parquet) and the indexer derive theirs from a
:class:`SignalSet`; nothing else lists signals.

A source (a dynamics model, the flight link, an importer) declares which signals it produces; a
rollout file carries exactly those (its own schema, and a ``signals`` metadata record with their
declarations), and every standard signal it lacks is NULL in the index. Adding a signal is one line
in :data:`TELEMETRY` plus the code that produces it; a source may also bring signals of its own
(:meth:`SignalSet.extend`), which the index then gains as columns.

Pure Python: sim imports nothing of ours, so every package can use these declarations.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from typing import Literal

Shape = Literal["scalar", "vector3", "quaternion", "per_motor"]
Dtype = Literal["float32", "int64"]
SHAPE_WIDTH = {"scalar": 1, "vector3": 3, "quaternion": 4, "per_motor": 4}
_IDENTIFIER = re.compile(r"^[a-z][a-z0-9_]*$")


@dataclass(frozen=True)
class Signal:
    """One logged quantity: a protobuf field of ``racing.Telemetry`` and its table columns."""

    name: str
    """Field name in ``racing.Telemetry`` (units in the name where not obvious: ``position_m``)."""
    columns: tuple[str, ...]
    """Its columns in telemetry blocks and in the Parquet ``telemetry`` table, in component order."""
    unit: str
    frame: str = ""
    """world (ENU, z up), body (FLU), world_from_body (a rotation), motor (one value per rotor), or ''."""
    dtype: Dtype = "float32"
    nullable: bool = True
    """Whether rows may lack it (a source that does not produce it leaves it NULL)."""
    shape: Shape = "scalar"
    description: str = ""

    def __post_init__(self) -> None:
        if not _IDENTIFIER.match(self.name):
            raise ValueError(f"signal name {self.name!r} is not a lower-case identifier")
        if self.shape not in SHAPE_WIDTH:
            raise ValueError(f"signal {self.name}: shape {self.shape!r} is not one of {sorted(SHAPE_WIDTH)}")
        if self.dtype not in ("float32", "int64"):
            raise ValueError(f"signal {self.name}: dtype {self.dtype!r} is not float32 or int64")
        if len(self.columns) != SHAPE_WIDTH[self.shape]:
            raise ValueError(f"signal {self.name}: a {self.shape} has {SHAPE_WIDTH[self.shape]} columns, got {len(self.columns)}")
        if self.dtype == "int64" and self.shape != "scalar":
            raise ValueError(f"signal {self.name}: integer signals are scalars")
        for column in self.columns:
            if not _IDENTIFIER.match(column):
                raise ValueError(f"signal {self.name}: column {column!r} is not a lower-case identifier")

    @property
    def width(self) -> int:
        return len(self.columns)

    def declaration(self) -> dict:
        """The declaration as JSON-able data (rollout files carry it)."""
        return {**asdict(self), "columns": list(self.columns)}

    @classmethod
    def from_declaration(cls, data: dict) -> Signal:
        return cls(**{**data, "columns": tuple(data["columns"])})


class SignalSet:
    """An ordered set of signals with unique names and columns."""

    def __init__(self, signals: Iterable[Signal]) -> None:
        self.signals: tuple[Signal, ...] = tuple(signals)
        self.by_name: dict[str, Signal] = {}
        self.by_column: dict[str, Signal] = {}
        for signal in self.signals:
            if signal.name in self.by_name:
                raise ValueError(f"signal {signal.name!r} is declared twice")
            self.by_name[signal.name] = signal
            for column in signal.columns:
                if column in self.by_column:
                    raise ValueError(f"column {column!r} of {signal.name} is already a column of {self.by_column[column].name}")
                self.by_column[column] = signal
        self.columns: tuple[str, ...] = tuple(c for s in self.signals for c in s.columns)
        offsets, at = {}, 0
        for signal in self.signals:
            offsets[signal.name] = slice(at, at + signal.width)
            at += signal.width
        self.slices: dict[str, slice] = offsets
        """Where each signal's columns lie in a row of :attr:`columns`."""

    def __iter__(self) -> Iterator[Signal]:
        return iter(self.signals)

    def __len__(self) -> int:
        return len(self.signals)

    def __contains__(self, name: object) -> bool:
        return name in self.by_name

    def __getitem__(self, name: str) -> Signal:
        try:
            return self.by_name[name]
        except KeyError:
            raise KeyError(f"no signal {name!r}; known: {', '.join(self.by_name)}") from None

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SignalSet) and self.signals == other.signals

    def __hash__(self) -> int:
        return hash(self.signals)

    def __repr__(self) -> str:
        return f"SignalSet({', '.join(self.by_name)})"

    def extend(self, *signals: Signal) -> SignalSet:
        """This set plus ``signals`` (a source's own signals), checked for clashes."""
        return SignalSet((*self.signals, *signals))

    def select(self, names: Iterable[str]) -> SignalSet:
        """The signals of ``names`` in this set's order (unknown names are an error)."""
        wanted = set(names)
        unknown = wanted - set(self.by_name)
        if unknown:
            raise KeyError(f"unknown signals {sorted(unknown)}; known: {', '.join(self.by_name)}")
        return SignalSet(s for s in self.signals if s.name in wanted)

    def to_json(self) -> str:
        return json.dumps([s.declaration() for s in self.signals])

    @classmethod
    def from_json(cls, text: str) -> SignalSet:
        return cls(Signal.from_declaration(d) for d in json.loads(text))


def _xyz(prefix: str, suffix: str) -> tuple[str, str, str]:
    return (f"{prefix}x{suffix}", f"{prefix}y{suffix}", f"{prefix}z{suffix}")


TELEMETRY = SignalSet([
    Signal("t_ns", ("t_ns",), "ns", dtype="int64", nullable=False,
           description="time since the rollout began (simulated), or measured time for flights and imports"),
    Signal("step", ("step",), "", dtype="int64", nullable=False, description="control steps (or log rows) since the start"),
    Signal("position_m", _xyz("p", "_m"), "m", "world", shape="vector3"),
    Signal("velocity_mps", _xyz("v", "_mps"), "m/s", "world", shape="vector3"),
    Signal("orientation_xyzw", ("qx", "qy", "qz", "qw"), "", "world_from_body", shape="quaternion"),
    Signal("body_rates_radps", _xyz("w", "_radps"), "rad/s", "body", shape="vector3"),
    Signal("collective_thrust_cmd_mps2", ("collective_cmd_mps2",), "m/s^2", "body",
           description="commanded mass-normalised collective thrust"),
    Signal("body_rates_cmd_radps", _xyz("w", "_cmd_radps"), "rad/s", "body", shape="vector3", description="commanded body rates"),
    Signal("motor_thrust_n", tuple(f"thrust{k}_n" for k in range(4)), "N", "motor", shape="per_motor"),
    Signal("motor_throttle", tuple(f"throttle{k}" for k in range(4)), "", "motor", shape="per_motor",
           description="per-motor throttle in [0, 1] (1 = saturated)"),
    Signal("battery_voltage_v", ("voltage_v",), "V", description="battery pack voltage under load"),
    Signal("battery_current_a", ("current_a",), "A", description="battery current"),
    Signal("reward", ("reward",), "", description="the task's reward of the step (simulation only)"),
    Signal("target_gate", ("target_gate",), "", dtype="int64", description="index of the gate to pass next"),
    Signal("lap_index", ("lap_index",), "", dtype="int64", nullable=False,
           description="laps completed before this row (the writer counts lap_completed events)"),
    Signal("speed_mps", ("speed_mps",), "m/s", "world", description="|velocity| (the writer derives it from velocity_mps)"),
    # controller diagnostics (model-based controllers report them; NULL for the others)
    Signal("solve_time_ms", ("solve_time_ms",), "ms", description="wall time of the controller's solve in this step"),
    Signal("solver_iterations", ("solver_iterations",), "", dtype="int64", description="iterations of that solve"),
    Signal("tracking_error_m", ("tracking_error_m",), "m", "world", description="distance to the tracked reference point"),
    Signal("contouring_error_m", ("contouring_error_m",), "m", "world", description="MPCC: distance normal to the path"),
    Signal("lag_error_m", ("lag_error_m",), "m", "world", description="MPCC: distance along the path behind the progress"),
    # the real-time loop of flights (workers.flight.session; NULL for simulated rollouts)
    Signal("loop_time_ms", ("loop_time_ms",), "ms", description="flight: wall time of the cycle (read state, compute, send)"),
    Signal("loop_jitter_ms", ("loop_jitter_ms",), "ms", description="flight: how late the cycle began after its deadline"),
    Signal("link_latency_ms", ("link_latency_ms",), "ms", description="flight: half the last TIMESYNC round trip"),
    Signal("state_age_ms", ("state_age_ms",), "ms", description="flight: age of the vehicle state the cycle used"),
    Signal("deadline_missed", ("deadline_missed",), "", dtype="int64", description="flight: 1 if the cycle overran its period"),
    Signal("controller_evaluated", ("controller_evaluated",), "", dtype="int64",
           description="flight: 1 if the controller was called in the cycle (a policy slower than the loop: every k-th, "
                       "its command held in between)"),
    Signal("log_time_ms", ("log_time_ms",), "ms",
           description="flight: wall time of logging the previous cycle's row (after its loop time; the cycle's whole work "
                       "is its loop_time_ms plus the next row's log_time_ms)"),
    # a human pilot's sticks (controllers/human), normalised after the profile's calibration and deadband
    Signal("stick_roll", ("stick_roll",), "", description="roll stick in [-1, 1] (+1: roll right)"),
    Signal("stick_pitch", ("stick_pitch",), "", description="pitch stick in [-1, 1] (+1: forward, nose down)"),
    Signal("stick_yaw", ("stick_yaw",), "", description="yaw stick in [-1, 1] (+1: yaw right, clockwise from above)"),
    Signal("stick_throttle", ("stick_throttle",), "", description="throttle stick in [0, 1], before the throttle curve"),
])  # fmt: skip
"""The standard telemetry signals (the ``telemetry`` table's columns, in this order)."""

WRITER_SIGNALS = ("t_ns", "step", "lap_index", "speed_mps")
"""Signals the writer fills itself (time, row count, lap count; speed from the velocity)."""
