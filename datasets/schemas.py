"""The platform's own protobuf schemas (package ``racing``), built at run time — no protoc step.

``racing.Telemetry`` (one message per drone per control step, its fields derived from the file's
signals, :mod:`sim.signals`), ``racing.TelemetryBlock`` (the same
signals for a second of steps, columnar, for the indexer), ``racing.RaceEvent`` (gate passed,
crash, lap completed, finished) and ``racing.ArrayBlock`` (training batches: named arrays for all
envs of one batch step) and ``racing.EpisodeSummary`` (one per finished training episode). :data:`FILE_DESCRIPTOR_SET` is what MCAP Schema records carry, so any
protobuf reader (Foxglove, Rerun, ``mcap_protobuf``) decodes the files without our code.

Telemetry uses only fixed-width fields (double, sfixed64, sfixed32, packed repeated double) and
always writes every field, so its wire layout is fixed and :mod:`datasets.fixed_encoding` can
encode a whole batch of messages with numpy.
"""

from __future__ import annotations

import functools

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from sim.signals import TELEMETRY, SignalSet

PACKAGE = "racing"
FDP = descriptor_pb2.FieldDescriptorProto

# (name, type, label, type_name): type_name for messages and enums
_MESSAGES: dict[str, list[tuple[str, int, int, str]]] = {
    "Vector3": [("x", FDP.TYPE_DOUBLE, FDP.LABEL_OPTIONAL, ""), ("y", FDP.TYPE_DOUBLE, FDP.LABEL_OPTIONAL, ""),
                ("z", FDP.TYPE_DOUBLE, FDP.LABEL_OPTIONAL, "")],
    "Quaternion": [("x", FDP.TYPE_DOUBLE, FDP.LABEL_OPTIONAL, ""), ("y", FDP.TYPE_DOUBLE, FDP.LABEL_OPTIONAL, ""),
                   ("z", FDP.TYPE_DOUBLE, FDP.LABEL_OPTIONAL, ""), ("w", FDP.TYPE_DOUBLE, FDP.LABEL_OPTIONAL, "")],
    "Array": [
        ("name", FDP.TYPE_STRING, FDP.LABEL_OPTIONAL, ""),
        ("dtype", FDP.TYPE_STRING, FDP.LABEL_OPTIONAL, ""),
        ("shape", FDP.TYPE_INT64, FDP.LABEL_REPEATED, ""),
        ("data", FDP.TYPE_BYTES, FDP.LABEL_OPTIONAL, ""),
    ],
    "TelemetryBlock": [
        ("t_ns_first", FDP.TYPE_SFIXED64, FDP.LABEL_OPTIONAL, ""),
        ("t_ns_last", FDP.TYPE_SFIXED64, FDP.LABEL_OPTIONAL, ""),
        ("rows", FDP.TYPE_INT64, FDP.LABEL_OPTIONAL, ""),
        ("column_names", FDP.TYPE_STRING, FDP.LABEL_REPEATED, ""),
        # files before 2026-12-12 (session 4): float64 little-endian, column-major [len(column_names), rows]
        ("values", FDP.TYPE_BYTES, FDP.LABEL_OPTIONAL, ""),
        # since: t_ns (int64 little-endian, [rows]) and the other columns' values as float32
        # little-endian, column-major [len(column_names), rows]; column_names then omits t_ns
        ("t_ns", FDP.TYPE_BYTES, FDP.LABEL_OPTIONAL, ""),
        ("values_f4", FDP.TYPE_BYTES, FDP.LABEL_OPTIONAL, ""),
    ],
    "ArrayBlock": [
        ("step", FDP.TYPE_SFIXED64, FDP.LABEL_OPTIONAL, ""),
        ("t_ns", FDP.TYPE_SFIXED64, FDP.LABEL_OPTIONAL, ""),
        ("num_envs", FDP.TYPE_INT64, FDP.LABEL_OPTIONAL, ""),
        ("arrays", FDP.TYPE_MESSAGE, FDP.LABEL_REPEATED, ".racing.Array"),
    ],
    "EpisodeSummary": [
        ("t_ns", FDP.TYPE_SFIXED64, FDP.LABEL_OPTIONAL, ""),  # when the episode ended (training time)
        ("batch_step", FDP.TYPE_INT64, FDP.LABEL_OPTIONAL, ""),
        ("env_index", FDP.TYPE_INT64, FDP.LABEL_OPTIONAL, ""),
        ("episode_index", FDP.TYPE_INT64, FDP.LABEL_OPTIONAL, ""),
        ("episode_return", FDP.TYPE_DOUBLE, FDP.LABEL_OPTIONAL, ""),
        ("length_steps", FDP.TYPE_INT64, FDP.LABEL_OPTIONAL, ""),
        ("outcome", FDP.TYPE_STRING, FDP.LABEL_OPTIONAL, ""),  # finished | crash | timeout
        ("crash_reason", FDP.TYPE_STRING, FDP.LABEL_OPTIONAL, ""),
        ("gates_passed", FDP.TYPE_INT64, FDP.LABEL_OPTIONAL, ""),
        ("lap_times_s", FDP.TYPE_DOUBLE, FDP.LABEL_REPEATED, ""),
        ("max_speed_mps", FDP.TYPE_DOUBLE, FDP.LABEL_OPTIONAL, ""),
    ],
    "RaceEvent": [
        ("t_ns", FDP.TYPE_SFIXED64, FDP.LABEL_OPTIONAL, ""),
        ("step", FDP.TYPE_SFIXED64, FDP.LABEL_OPTIONAL, ""),
        ("kind", FDP.TYPE_STRING, FDP.LABEL_OPTIONAL, ""),  # gate_passed | crash | lap_completed | finished | timeout | failsafe
        ("gate_index", FDP.TYPE_INT32, FDP.LABEL_OPTIONAL, ""),
        ("speed_mps", FDP.TYPE_DOUBLE, FDP.LABEL_OPTIONAL, ""),
        ("margin_m", FDP.TYPE_DOUBLE, FDP.LABEL_OPTIONAL, ""),
        ("crash_reason", FDP.TYPE_STRING, FDP.LABEL_OPTIONAL, ""),
        ("lap_index", FDP.TYPE_INT32, FDP.LABEL_OPTIONAL, ""),
        ("lap_time_s", FDP.TYPE_DOUBLE, FDP.LABEL_OPTIONAL, ""),
        ("lap_timed", FDP.TYPE_BOOL, FDP.LABEL_OPTIONAL, ""),
        ("reason", FDP.TYPE_STRING, FDP.LABEL_OPTIONAL, ""),  # failsafe: its trigger (workers.flight.supervisor)
        ("response", FDP.TYPE_STRING, FDP.LABEL_OPTIONAL, ""),  # failsafe: hover_land | land | disarm
        ("detail", FDP.TYPE_STRING, FDP.LABEL_OPTIONAL, ""),
    ],
}


_SHAPE_TYPES = {"vector3": ".racing.Vector3", "quaternion": ".racing.Quaternion"}


def telemetry_fields(signals: SignalSet) -> list[tuple[str, int, int, str]]:
    """``racing.Telemetry``'s fields for ``signals``, one per signal, numbered in the set's order."""
    fields = []
    for signal in signals:
        if signal.shape in _SHAPE_TYPES:
            fields.append((signal.name, FDP.TYPE_MESSAGE, FDP.LABEL_OPTIONAL, _SHAPE_TYPES[signal.shape]))
        elif signal.shape == "per_motor":
            fields.append((signal.name, FDP.TYPE_DOUBLE, FDP.LABEL_REPEATED, ""))
        else:
            ftype = FDP.TYPE_SFIXED64 if signal.dtype == "int64" else FDP.TYPE_DOUBLE
            fields.append((signal.name, ftype, FDP.LABEL_OPTIONAL, ""))
    return fields


def _file_descriptor(signals: SignalSet) -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(name="racing/racing.proto", package=PACKAGE, syntax="proto3")
    for message_name, fields in {**_MESSAGES, "Telemetry": telemetry_fields(signals)}.items():
        message = fd.message_type.add(name=message_name)
        for number, (name, ftype, label, type_name) in enumerate(fields, start=1):
            field = message.field.add(name=name, number=number, type=ftype, label=label, json_name=name)
            if type_name:
                field.type_name = type_name
            if label == FDP.LABEL_REPEATED and ftype in (FDP.TYPE_DOUBLE, FDP.TYPE_INT64):
                field.options.packed = True
    return fd


@functools.lru_cache(maxsize=32)
def _pool(signals: SignalSet) -> tuple[descriptor_pool.DescriptorPool, bytes]:
    fd = _file_descriptor(signals)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    return pool, descriptor_pb2.FileDescriptorSet(file=[fd]).SerializeToString()


def file_descriptor_set(signals: SignalSet = TELEMETRY) -> bytes:
    """What the MCAP Schema records of a file with ``signals`` carry (every ``racing`` message)."""
    return _pool(signals)[1]


def message_class(name: str, signals: SignalSet = TELEMETRY) -> type:
    """The generated protobuf class of ``racing.<name>`` (Telemetry: for ``signals``)."""
    return message_factory.GetMessageClass(_pool(signals)[0].FindMessageTypeByName(f"{PACKAGE}.{name}"))


FILE_DESCRIPTOR_SET: bytes = file_descriptor_set()
Telemetry = message_class("Telemetry")  # with every standard signal
TelemetryBlock = message_class("TelemetryBlock")
ArrayBlock = message_class("ArrayBlock")
RaceEvent = message_class("RaceEvent")
EpisodeSummary = message_class("EpisodeSummary")
Array = message_class("Array")
