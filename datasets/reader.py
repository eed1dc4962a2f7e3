"""Read rollout MCAP files, whole or truncated, into metadata, telemetry columns and events.

A file with its summary is read through the chunk index, decompressing only the chunks of the
requested topics. A file without one (the writer was killed, or the file was cut) is read front to
back with the stream reader, keeping every complete record up to the first broken one; it is
marked ``complete = False``.
"""

from __future__ import annotations

import functools
import io
import json
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.records import Attachment, Channel, Chunk, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk

from datasets import schemas
from datasets.contract import LEGACY_BLOCK_COLUMNS, RUN_METADATA, SIGNALS_METADATA, TOPICS, TRAIN_TOPICS
from sim.signals import TELEMETRY, Signal, SignalSet


@dataclass
class RawMessage:
    topic: str
    log_time_ns: int
    data: bytes


@dataclass
class RolloutData:
    """What one rollout file holds."""

    path: Path
    complete: bool
    metadata: dict[str, str] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    telemetry: dict[str, np.ndarray] = field(default_factory=dict)  # by column name (sim.signals)
    telemetry_matrix: np.ndarray | None = None  # [columns, rows] float32, the columns of telemetry_names
    telemetry_names: list[str] = field(default_factory=list)  # every column but t_ns (in telemetry["t_ns"])
    signals: SignalSet | None = None  # the signals the file carries (declared in it, or the standard ones it has)
    events: list[dict] = field(default_factory=list)
    episodes: list[dict] = field(default_factory=list)  # training files: one summary per episode
    topics: set[str] = field(default_factory=set)
    error: str | None = None


_MESSAGE_OPCODE = 0x05
_ZSTD = zstandard.ZstdDecompressor()
_DECOMPRESS = {
    "": lambda data, size: data,
    "zstd": lambda data, size: _ZSTD.decompress(data, max_output_size=size),
    "lz4": lambda data, size: lz4.frame.decompress(data),
}


def _chunk_messages(handle: BinaryIO, offset: int, length: int, uncompressed: int,
                    channels: dict[int, str]) -> Iterator[RawMessage]:
    """The messages of one chunk, parsed with struct (the mcap package's record reader is pure Python)."""
    handle.seek(offset)
    record = handle.read(length)
    # opcode u8, length u64, start u64, end u64, uncompressed size u64, crc u32, compression string, records u64 + bytes
    (expected_crc, compression_len) = struct.unpack_from("<II", record, 1 + 8 + 8 + 8 + 8)
    at = 1 + 8 + 8 + 8 + 8 + 4 + 4
    compression = record[at : at + compression_len].decode()
    at += compression_len
    (records_len,) = struct.unpack_from("<Q", record, at)
    data = _DECOMPRESS[compression](record[at + 8 : at + 8 + records_len], uncompressed)
    # lz4 frames carry their own content checksum, which decompress verifies: the CRC would check twice
    if expected_crc and compression != "lz4" and zlib.crc32(data) != expected_crc:
        raise ValueError(f"chunk at byte {offset} fails its CRC")
    pos, end = 0, len(data)
    while pos < end:
        opcode, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        if opcode == _MESSAGE_OPCODE:
            channel_id, _, log_time = struct.unpack_from("<HIQ", data, pos + 9)
            topic = channels.get(channel_id)
            if topic is not None:
                yield RawMessage(topic, log_time, data[pos + 9 + 22 : pos + 9 + length])
        pos += 9 + length


@dataclass
class _Summary:
    channels: dict[int, str]
    chunks: list[tuple[int, int, int, frozenset[int], int, int]]  # offset, length, uncompressed size, channel ids,
    # first and last message log time (ns)
    metadata: list[tuple[int, int]]  # offset, length of each metadata record
    attachments: list[tuple[int, int]]


def _string(buf: bytes, at: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, at)
    return buf[at + 4 : at + 4 + n].decode(), at + 4 + n


@functools.cache
def _index_format(entries: int) -> str:
    return "<" + "HQ" * entries


def _read_summary(handle: BinaryIO) -> _Summary | None:
    """The summary section parsed with struct (chunk indexes, channels, metadata and attachment indexes)."""
    handle.seek(0, 2)
    size = handle.tell()
    if size < 8 + 29 + 8:
        return None
    handle.seek(size - 8 - 29)
    footer = handle.read(29 + 8)
    if footer[0] != 0x02 or footer[29:] != b"\x89MCAP0\r\n":
        return None
    summary_start, _ = struct.unpack_from("<QQ", footer, 9)
    if summary_start == 0:
        return None
    handle.seek(summary_start)
    buf = handle.read(size - 8 - 29 - summary_start)
    out = _Summary({}, [], [], [])
    pos = 0
    while pos + 9 <= len(buf):
        opcode, length = buf[pos], struct.unpack_from("<Q", buf, pos + 1)[0]
        body = pos + 9
        if opcode == 0x04:  # Channel: id u16, schema id u16, topic
            (channel_id,) = struct.unpack_from("<H", buf, body)
            out.channels[channel_id], _ = _string(buf, body + 4)
        elif opcode == 0x08:  # ChunkIndex
            start_ns, end_ns, offset, chunk_length, map_len = struct.unpack_from("<QQQQI", buf, body)
            # message_index_offsets: map_len / 10 pairs of channel id u16, offset u64
            ids = frozenset(struct.unpack_from(_index_format(map_len // 10), buf, body + 36)[::2])
            at = body + 36 + map_len + 8  # skip message_index_length
            _, at = _string(buf, at)  # compression
            _, uncompressed = struct.unpack_from("<QQ", buf, at)
            out.chunks.append((offset, chunk_length, uncompressed, ids, start_ns, end_ns))
        elif opcode == 0x0D:  # MetadataIndex: offset, length, name
            out.metadata.append(struct.unpack_from("<QQ", buf, body))
        elif opcode == 0x0A:  # AttachmentIndex: offset, length, ...
            out.attachments.append(struct.unpack_from("<QQ", buf, body))
        pos = body + length
    return out


def _records_at(handle: BinaryIO, places: list[tuple[int, int]], kind: type) -> Iterator[object]:
    """Metadata or attachment records at the offsets their summary indexes give."""
    for offset, length in places:
        handle.seek(offset)
        record = handle.read(length)
        yield kind.read(ReadDataStream(io.BytesIO(record[9:])))


def iter_raw(path: Path, topics: Iterable[str] | None = None, *, time_range_ns: tuple[int, int] | None = None,
             ) -> tuple[Iterator[RawMessage], dict, dict, dict]:
    """Messages of ``topics`` (all when None) plus metadata, attachments and channels of a whole file.

    ``time_range_ns``: only the chunks whose messages overlap [start, end] are read and decompressed
    (messages outside the range may still come with them). Raises on a file without a valid
    summary; use :func:`salvage` for those.
    """
    handle = path.open("rb")
    summary = _read_summary(handle)
    if summary is None or not summary.chunks:
        handle.close()
        raise ValueError("no summary (not closed cleanly)")
    metadata = {m.name: dict(m.metadata) for m in _records_at(handle, summary.metadata, Metadata)}
    attachments = {a.name: a.data for a in _records_at(handle, summary.attachments, Attachment)}
    channels = summary.channels
    wanted = {cid: topic for cid, topic in channels.items() if topics is None or topic in set(topics)}

    def messages() -> Iterator[RawMessage]:
        try:
            for offset, length, uncompressed, ids, start_ns, end_ns in summary.chunks:
                if time_range_ns is not None and (end_ns < time_range_ns[0] or start_ns > time_range_ns[1]):
                    continue
                if not ids.isdisjoint(wanted):  # only the chunks that hold a wanted channel
                    yield from _chunk_messages(handle, offset, length, uncompressed, wanted)
        finally:
            handle.close()

    return messages(), metadata, attachments, channels


def salvage(path: Path, topics: Iterable[str] | None = None) -> tuple[list[RawMessage], dict, dict, set[str], str | None]:
    """Every complete record of a damaged file, front to back, stopping at the first broken one."""
    wanted = set(topics) if topics else None
    channels: dict[int, str] = {}
    messages: list[RawMessage] = []
    metadata: dict[str, dict] = {}
    attachments: dict[str, bytes] = {}
    error = None

    def take(record: object) -> None:
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message):
            topic = channels.get(record.channel_id)
            if topic is not None and (wanted is None or topic in wanted):
                messages.append(RawMessage(topic, record.log_time, record.data))
        elif isinstance(record, Metadata):
            metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Attachment):
            attachments[record.name] = record.data

    with path.open("rb") as handle:
        try:
            for record in StreamReader(handle, skip_magic=False, emit_chunks=True).records:
                if isinstance(record, Chunk):
                    for inner in breakup_chunk(record, validate_crc=True):
                        take(inner)
                else:
                    take(record)
        except Exception as exc:  # noqa: BLE001 - any broken record ends the salvage (EndOfFile, struct.error, ...)
            error = f"{type(exc).__name__}: {exc}"
    return messages, metadata, attachments, set(channels.values()), error


def decode_block(data: bytes) -> tuple[list[str], np.ndarray, np.ndarray]:
    """One telemetry block: the column names other than t_ns, t_ns (int64, [rows]) and the
    [columns, rows] float32 matrix of those columns (float64 blocks of older files are converted,
    their column names mapped to today's)."""
    block = schemas.TelemetryBlock.FromString(data)
    names = [LEGACY_BLOCK_COLUMNS.get(name, name) for name in block.column_names]
    if block.values_f4 or not block.values:
        return names, np.frombuffer(block.t_ns, dtype="<i8"), np.frombuffer(block.values_f4, dtype="<f4").reshape(len(names), block.rows)
    matrix = np.frombuffer(block.values, dtype="<f8").reshape(len(names), block.rows)
    at = names.index("t_ns")
    return names[:at] + names[at + 1:], matrix[at].astype(np.int64), np.delete(matrix, at, axis=0).astype(np.float32)


def _as_dict(message: object) -> dict:
    out = {}
    for f in message.DESCRIPTOR.fields:
        value = getattr(message, f.name)
        out[f.name] = list(value) if f.is_repeated else value
    return out


def decode_event(data: bytes) -> dict:
    return _as_dict(schemas.RaceEvent.FromString(data))


def decode_episode(data: bytes) -> dict:
    return _as_dict(schemas.EpisodeSummary.FromString(data))


def read_rollout(path: str | Path, *, telemetry: bool = True) -> RolloutData:
    """Metadata, attachments, telemetry columns (from the blocks) and events of one rollout file."""
    path = Path(path)
    topics = [TOPICS["events"], TRAIN_TOPICS["episodes"]] + ([TOPICS["block"]] if telemetry else [])
    try:
        messages, metadata, attachments, channels = iter_raw(path, topics)
        messages = list(messages)
        complete, error, present = True, None, set(channels.values())
    except Exception:  # noqa: BLE001 - fall back to salvaging what is there
        messages, metadata, attachments, present, error = salvage(path, topics)
        complete = False
    data = RolloutData(path=path, complete=complete, metadata=metadata.get(RUN_METADATA, {}), attachments=attachments,
                       topics=present, error=error)
    blocks = [decode_block(m.data) for m in messages if m.topic == TOPICS["block"]]
    if blocks:
        names = blocks[0][0]
        if any(b[0] != names for b in blocks):
            raise ValueError(f"{path}: telemetry blocks with different columns")
        t_ns = np.concatenate([t for _, t, _ in blocks]) if len(blocks) > 1 else blocks[0][1]
        matrix = np.concatenate([values for _, _, values in blocks], axis=1) if len(blocks) > 1 else blocks[0][2]
        if np.any(t_ns[1:] < t_ns[:-1]):
            order = np.argsort(t_ns, kind="stable")
            t_ns, matrix = t_ns[order], matrix[:, order]
        data.telemetry_matrix, data.telemetry_names = matrix, names
        data.signals = file_signals(metadata.get(SIGNALS_METADATA), ["t_ns", *names], path)
        integers = {c for s in data.signals if s.dtype == "int64" for c in s.columns}
        data.telemetry = {"t_ns": t_ns}
        for k, name in enumerate(names):
            column = matrix[k]
            # integers as int64 where every row has one (a NULL integer stays a NaN float)
            data.telemetry[name] = column.astype(np.int64) if name in integers and not np.isnan(column).any() else column
    data.episodes = [decode_episode(m.data) for m in messages if m.topic == TRAIN_TOPICS["episodes"]]
    data.events = sorted((decode_event(m.data) for m in messages if m.topic == TOPICS["events"]), key=lambda e: (e["t_ns"], e["step"]))
    return data


def file_signals(record: dict[str, str] | None, columns: list[str], path: Path) -> SignalSet:
    """The signals of a file: its ``signals`` record, or (files before 2026-12-16) the standard
    signals whose columns its blocks carry."""
    if record:
        try:
            signals = SignalSet(Signal.from_declaration(json.loads(text)) for text in record.values())
        except (ValueError, TypeError, KeyError) as exc:
            raise ValueError(f"{path}: bad '{SIGNALS_METADATA}' record: {exc}") from exc
        if set(signals.columns) != set(columns):
            raise ValueError(f"{path}: telemetry blocks carry columns {sorted(set(columns) ^ set(signals.columns))} "
                             f"that the '{SIGNALS_METADATA}' record does not declare, or lack declared ones")
        return signals
    unknown = [c for c in columns if c not in TELEMETRY.by_column]
    if unknown:
        raise ValueError(f"{path}: telemetry columns {unknown} are neither standard nor declared")
    return TELEMETRY.select({TELEMETRY.by_column[c].name for c in columns})


def read_track(path: str | Path, name: str = ""):
    """The track attached to a rollout file (``track.yaml``), else the registered track ``name``, else None."""
    import tempfile

    from sim.errors import BadInputError
    from sim.track import load_track

    _, _, attachments, _ = iter_raw(Path(path), [])
    data = attachments.get("track.yaml")
    if data is not None:
        with tempfile.TemporaryDirectory() as tmp:
            file = Path(tmp) / "track.yaml"
            file.write_bytes(data)
            return load_track(str(file))
    try:
        return load_track(name)
    except BadInputError:
        return None
