"""Vectorised protobuf encoding of fixed-layout messages: a batch of N messages in a few numpy ops.

A message whose fields are all fixed-width (double, sfixed64, sfixed32, packed repeated doubles
of fixed count, constant strings, nested messages of such fields) and which always writes every
field has the same bytes layout for every value. Varint fields (``google.protobuf.Timestamp`` in
Foxglove's schemas) are written as 5-byte varints (the over-long form protobuf parsers accept), so
they are fixed-width too. Field numbers must be < 16 and lengths < 128 (one-byte tags and
lengths). :class:`Layout` turns a description into byte offsets, and ``encode`` fills an
``[N, length]`` uint8 array, one message per row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.signals import TELEMETRY, SignalSet

WIRE_VARINT, WIRE_I64, WIRE_LEN, WIRE_I32 = 0, 1, 2, 5


@dataclass(frozen=True)
class Segment:
    kind: str  # const | f8 | i8 | i4 | v5
    value: bytes | str  # constant bytes, or the column name
    size: int


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte = n & 0x7F
        n >>= 7
        if n:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _tag(number: int, wire: int) -> bytes:
    return _varint((number << 3) | wire)


def _const(data: bytes) -> Segment:
    return Segment("const", data, len(data))


def double(number: int, column: str) -> list[Segment]:
    return [_const(_tag(number, WIRE_I64)), Segment("f8", column, 8)]


def sfixed64(number: int, column: str) -> list[Segment]:
    return [_const(_tag(number, WIRE_I64)), Segment("i8", column, 8)]


def sfixed32(number: int, column: str) -> list[Segment]:
    return [_const(_tag(number, WIRE_I32)), Segment("i4", column, 4)]


def varint5(number: int, column: str) -> list[Segment]:
    """A non-negative integer below 2**35 as a 5-byte varint."""
    return [_const(_tag(number, WIRE_VARINT)), Segment("v5", column, 5)]


def string(number: int, text: str) -> list[Segment]:
    data = text.encode()
    return [_const(_tag(number, WIRE_LEN) + _length(len(data)) + data)]


def packed_doubles(number: int, columns: list[str]) -> list[Segment]:
    return [_const(_tag(number, WIRE_LEN) + _length(8 * len(columns)))] + [
        Segment("f8", column, 8) for column in columns
    ]


def message(number: int, *fields: list[Segment]) -> list[Segment]:
    body = [segment for field in fields for segment in field]
    size = sum(segment.size for segment in body)
    return [_const(_tag(number, WIRE_LEN) + _length(size)), *body]


def _length(n: int) -> bytes:
    return _varint(n)


class Layout:
    """The byte layout of one fixed-layout message type."""

    def __init__(self, *fields: list[Segment]) -> None:
        self.segments = [segment for field in fields for segment in field]
        self.length = sum(segment.size for segment in self.segments)
        self.columns = [s.value for s in self.segments if s.kind != "const"]
        offsets = np.cumsum([0] + [s.size for s in self.segments])
        self._template = np.zeros(self.length, dtype=np.uint8)
        slots: dict[str, list[tuple[str, int]]] = {"f8": [], "i8": [], "i4": [], "v5": []}
        for segment, offset in zip(self.segments, offsets[:-1], strict=True):
            if segment.kind == "const":
                self._template[offset : offset + segment.size] = np.frombuffer(segment.value, dtype=np.uint8)
            else:
                slots[segment.kind].append((segment.value, int(offset)))
        # per kind: the column names and the byte positions of their values, for one fancy-indexed copy
        self._kinds = []
        for kind, entries in slots.items():
            if not entries:
                continue
            width = {"f8": 8, "i8": 8, "i4": 4, "v5": 5}[kind]
            names = [name for name, _ in entries]
            positions = np.concatenate([np.arange(offset, offset + width) for _, offset in entries])
            self._kinds.append((kind, names, positions))

    def encode(self, columns: dict[str, np.ndarray], n: int) -> np.ndarray:
        """``n`` messages as an ``[n, length]`` uint8 array (row i = message i)."""
        return self._encode(lambda kind, names, dtype: _cast(np.stack(
            [np.broadcast_to(np.asarray(columns[name]), (n,)) for name in names], axis=1), dtype), n)

    def matrix_encoder(self, column_order: list[str]):
        """``encode(matrix)`` for float64 matrices whose columns follow ``column_order`` (one gather per kind)."""
        where = {name: k for k, name in enumerate(column_order)}
        picks = {kind: np.array([where[name] for name in names]) for kind, names, _ in self._kinds}
        return lambda matrix: self._encode(lambda kind, names, dtype: _cast(matrix[:, picks[kind]], dtype), matrix.shape[0])

    def _encode(self, values_of, n: int) -> np.ndarray:
        out = np.empty((n, self.length), dtype=np.uint8)
        out[:] = self._template
        for kind, names, positions in self._kinds:
            dtype = {"f8": "<f8", "i8": "<i8", "i4": "<i4", "v5": np.uint64}[kind]
            values = np.ascontiguousarray(values_of(kind, names, dtype))
            if kind == "v5":
                shifts = np.arange(5, dtype=np.uint64) * np.uint64(7)
                groups = (values[:, :, None] >> shifts) & np.uint64(0x7F)  # [n, k, 5]
                groups[:, :, :4] |= np.uint64(0x80)
                out[:, positions] = groups.astype(np.uint8).reshape(n, -1)
            else:
                out[:, positions] = values.view(np.uint8).reshape(n, -1)
        return out


def _cast(values: np.ndarray, dtype: str | type) -> np.ndarray:
    """Floats as they are; integers from float columns with NaN (a NULL) written as -1."""
    if dtype == "<f8" or values.dtype.kind in "iu":
        return values.astype(dtype)
    return np.where(np.isnan(values), -1, values).astype(dtype)


def _timestamp(number: int, prefix: str) -> list[Segment]:
    # google.protobuf.Timestamp {int64 seconds = 1; int32 nanos = 2;}
    return message(number, varint5(1, f"{prefix}sec"), varint5(2, f"{prefix}nsec"))


def _vector3(number: int, columns: tuple[str, ...]) -> list[Segment]:
    return message(number, *(double(k, column) for k, column in enumerate(columns, start=1)))


_quaternion = _vector3  # x, y, z, w: the same layout with a fourth double

_POSITION, _ORIENTATION = TELEMETRY["position_m"].columns, TELEMETRY["orientation_xyzw"].columns
# foxglove.FrameTransform {timestamp=1, parent_frame_id=2, child_frame_id=3, translation=4, rotation=5}
FRAME_TRANSFORM = Layout(_timestamp(1, "t_"), string(2, "world"), string(3, "base_link"), _vector3(4, _POSITION),
                         _quaternion(5, _ORIENTATION))
# foxglove.PoseInFrame {timestamp=1, frame_id=2, pose=3 {position=1, orientation=2}}
POSE_IN_FRAME = Layout(_timestamp(1, "t_"), string(2, "world"), message(3, _vector3(1, _POSITION), _quaternion(2, _ORIENTATION)))


def telemetry_layout(signals: SignalSet) -> Layout:
    """The wire layout of ``racing.Telemetry`` for ``signals`` (datasets.schemas.telemetry_fields:
    field numbers in the set's order; integers as sfixed64, NaN written as -1)."""
    fields = []
    for number, signal in enumerate(signals, start=1):
        if signal.shape in ("vector3", "quaternion"):
            fields.append(_vector3(number, signal.columns))
        elif signal.shape == "per_motor":
            fields.append(packed_doubles(number, list(signal.columns)))
        elif signal.dtype == "int64":
            fields.append(sfixed64(number, signal.columns[0]))
        else:
            fields.append(double(number, signal.columns[0]))
    return Layout(*fields)


TELEMETRY_LAYOUT = telemetry_layout(TELEMETRY)
"""racing.Telemetry with every standard signal."""
