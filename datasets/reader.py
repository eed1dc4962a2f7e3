"""Read rollout MCAP files, whole or truncated, into metadata, telemetry columns and events.

A file with its summary is read through the chunk index, decompressing only the chunks of the
requested topics. A file without one (the writer was killed, or the file was cut) is read front to
back with the stream reader, keeping every complete record up to the first broken one; it is
marked ``complete = False``.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk

from datasets import schemas
from datasets.training_log import TRAIN_TOPICS
from datasets.writer import RUN_METADATA, TOPICS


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
    telemetry: dict[str, np.ndarray] = field(default_factory=dict)
    events: list[dict] = field(default_factory=list)
    episodes: list[dict] = field(default_factory=list)  # training files: one summary per episode
    topics: set[str] = field(default_factory=set)
    error: str | None = None


def iter_raw(path: Path, topics: Iterable[str] | None = None) -> tuple[Iterator[RawMessage], dict, dict, dict]:
    """Messages of ``topics`` (all when None) plus metadata, attachments and channels of a whole file.

    Raises on a file without a valid summary; use :func:`salvage` for those.
    """
    handle = path.open("rb")
    reader = make_reader(handle)
    summary = reader.get_summary()
    if summary is None or not summary.chunk_indexes:
        handle.close()
        raise ValueError("no summary (not closed cleanly)")
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    attachments = {a.name: a.data for a in reader.iter_attachments()}
    channels = {c.id: c.topic for c in summary.channels.values()}

    def messages() -> Iterator[RawMessage]:
        try:
            for _, channel, message in reader.iter_messages(topics=list(topics) if topics else None, log_time_order=False):
                yield RawMessage(channel.topic, message.log_time, message.data)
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


def decode_block(data: bytes) -> dict[str, np.ndarray]:
    block = schemas.TelemetryBlock.FromString(data)
    return {column.name: np.frombuffer(column.data, dtype=column.dtype) for column in block.columns}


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
        names = blocks[0].keys()
        columns = {name: np.concatenate([b[name] for b in blocks]) for name in names}
        order = np.argsort(columns["t_ns"], kind="stable")
        data.telemetry = {name: values[order] for name, values in columns.items()}
    data.episodes = [decode_episode(m.data) for m in messages if m.topic == TRAIN_TOPICS["episodes"]]
    data.events = sorted((decode_event(m.data) for m in messages if m.topic == TOPICS["events"]), key=lambda e: (e["t_ns"], e["step"]))
    return data
