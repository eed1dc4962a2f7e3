"""Stream rollouts into MCAP files: one file per rollout, all rollouts of a batched source at once.

:class:`RolloutWriter` takes named signals (:mod:`sim.signals`) and race events, batched over the
rollouts it writes; it knows nothing of where they come from. The simulator
(:class:`datasets.sim_source.RolloutLogger`), the flight stack and importers all feed it, so every
file has the same form and the indexer computes laps, gate passes, saturation and voltage metrics
with the same code whatever the source. A source declares the signals it produces; a file carries
exactly those (its ``racing.Telemetry`` schema and its blocks) plus the ones the writer fills
itself (``t_ns``, ``step``, ``lap_index``, ``speed_mps``), and a metadata record ``signals`` with
their declarations.

Channels of every rollout file (docs/ARCHITECTURE.md, MCAP contract):

    /tf                      foxglove.FrameTransform (world -> base_link), every step (if the source has a pose)
    /drone/pose              foxglove.PoseInFrame, every step (if the source has a pose)
    /track/gates             foxglove.SceneUpdate, once (each gate frame as four bars)
    /drone/telemetry         racing.Telemetry, every control step
    /drone/telemetry_block   racing.TelemetryBlock: the same signals, columnar, one per second
    /race/events             racing.RaceEvent: gate passed, crash, lap completed, finished, timeout

plus the metadata records ``run`` and ``signals`` and attachments (the spec, the track file). A
channel whose metadata is :data:`LIVE_ONLY` is never written to the file: a live view's own channels
(workers.flight.session serves the gates again to each client that subscribes). Message times are
the rows' ``t_ns``: simulated time since the rollout began, measured time for flights and imports.
Every ``flush_every_s`` of the nominal period the writer closes the chunk of per-step messages, writes that second's events
and telemetry block and closes their chunk too: a killed process loses at most the last second,
and readers that want only blocks and events (the indexer) decompress only their small chunks. Writers cannot be pickled: create them in the
process that runs the rollouts.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import foxglove
import foxglove.messages as fm
import numpy as np
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from datasets import schemas
from datasets.contract import RUN_METADATA, SIGNALS_METADATA, TOPICS
from datasets.fixed_encoding import FRAME_TRANSFORM, POSE_IN_FRAME, Layout, telemetry_layout
from sim.signals import TELEMETRY, Signal, SignalSet
from sim.track import TrackSpec

EVENT_KINDS = ("gate_passed", "lap_completed", "crash", "finished", "timeout", "failsafe")
LIVE_ONLY = {"live_only": "true"}
"""Channel metadata: a channel of the file's context that goes to live servers only, never to the file."""


def _to_file(channel: foxglove.ChannelDescriptor) -> bool:
    return channel.metadata.get("live_only") != LIVE_ONLY["live_only"]


def file_signals(produces: Iterable[str | Signal]) -> SignalSet:
    """The signals of a file whose source produces ``produces`` (standard names, or a source's own
    :class:`Signal` declarations): those plus the writer's own (t_ns, step, lap_index, and
    speed_mps where there is a velocity), standard ones in their order."""
    names, extra = {"t_ns", "step", "lap_index"}, []
    for item in produces:
        if isinstance(item, Signal):
            extra.append(item)
        elif item in TELEMETRY:
            names.add(item)
        else:
            raise KeyError(f"unknown signal {item!r}: declare it in sim.signals.TELEMETRY or pass its Signal; "
                           f"known: {', '.join(TELEMETRY.by_name)}")
    if "velocity_mps" in names:
        names.add("speed_mps")  # derived by the writer unless the source gives it
    return TELEMETRY.select(names).extend(*extra)


class _StepEncoder:
    """The per-step messages of a file's signals (tf, pose when it has a pose, telemetry) side by
    side in one row: one vectorised encoding for a whole second of steps."""

    def __init__(self, signals: SignalSet) -> None:
        telemetry = telemetry_layout(signals)
        self.has_pose = "position_m" in signals and "orientation_xyzw" in signals
        parts = [FRAME_TRANSFORM.segments, POSE_IN_FRAME.segments] if self.has_pose else []
        self.tf_end = FRAME_TRANSFORM.length if self.has_pose else 0
        self.pose_end = self.tf_end + (POSE_IN_FRAME.length if self.has_pose else 0)
        self.encode = Layout(*parts, telemetry.segments).matrix_encoder([*signals.columns, "t_sec", "t_nsec"])


@dataclass
class RolloutInfo:
    """Who flew what: the metadata record ``run`` of one rollout file (all values become strings)."""

    experiment_id: str
    run_id: str
    rollout_id: str
    kind: str = "evaluate"  # train | evaluate | flight | import
    controller: str = ""
    pilot: str = ""
    pilot_kind: str = "policy"  # policy | mpc | human | scripted
    model: str = "nominal"  # nominal | realistic | real
    track: str = ""
    drone: str = ""
    seed: int | None = None
    git_sha: str = ""
    extra: dict[str, str] = field(default_factory=dict)

    def record(self) -> dict[str, str]:
        values = {k: v for k, v in self.__dict__.items() if k != "extra"}
        return {k: "" if v is None else str(v) for k, v in values.items()} | {k: str(v) for k, v in self.extra.items()}


def write_options(*, compression: str = "zstd", chunk_size: int = 1 << 20) -> MCAPWriteOptions:
    codec = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}[compression]
    # compression_threads=0: no zstd thread pool (workers share the cores with the simulation)
    return MCAPWriteOptions(compression=codec, chunk_size=chunk_size, compression_threads=0)


def gate_scene(track: TrackSpec) -> fm.SceneUpdate:
    """Every gate as four bars (its frame) around the opening, in the world frame."""
    half, bar = track.gate.opening_m / 2, track.gate.frame_width_m
    entities = []
    for gate in track.gates:
        yaw = math.radians(gate.heading_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        rotation = fm.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
        cubes = []
        # bars in the gate frame (x = passing direction, y = left, z = up): offset (y, z), size (y, z)
        for dy, dz, sy, sz in ((0, half + bar / 2, 2 * (half + bar), bar), (0, -half - bar / 2, 2 * (half + bar), bar),
                               (half + bar / 2, 0, bar, 2 * half), (-half - bar / 2, 0, bar, 2 * half)):
            x, y, z = gate.center_m[0] - s * dy, gate.center_m[1] + c * dy, gate.center_m[2] + dz
            cubes.append(fm.CubePrimitive(
                pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=rotation),
                size=fm.Vector3(x=0.05, y=sy, z=sz), color=fm.Color(r=1.0, g=0.45, b=0.0, a=1.0)))
        entities.append(fm.SceneEntity(frame_id="world", id=gate.name, cubes=cubes))
    return fm.SceneUpdate(entities=entities)


class _RolloutFile:
    def __init__(self, path: Path, info: RolloutInfo, track: TrackSpec | None, signals: SignalSet,
                 attachments: dict[str, tuple[str, bytes]], options: MCAPWriteOptions, has_pose: bool) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.tmp = path.with_name(f".{path.name}.{os.getpid()}-{os.urandom(3).hex()}.part")  # not *.mcap: unseen until close renames it
        self.context = foxglove.Context()
        self.writer = foxglove.open_mcap(str(self.tmp), allow_overwrite=True, context=self.context, writer_options=options,
                                         channel_filter=_to_file)
        self.writer.write_metadata(RUN_METADATA, info.record())
        self.writer.write_metadata(SIGNALS_METADATA, {s.name: json.dumps(s.declaration()) for s in signals})
        for name, (media_type, data) in attachments.items():
            self.writer.attach(log_time=0, create_time=0, name=name, media_type=media_type, data=data)
        ctx = self.context
        if has_pose:
            self.tf = foxglove.Channel(TOPICS["tf"], schema=fm.FrameTransform.get_schema(), message_encoding="protobuf", context=ctx)
            self.pose = foxglove.Channel(TOPICS["pose"], schema=fm.PoseInFrame.get_schema(), message_encoding="protobuf", context=ctx)
        fds = schemas.file_descriptor_set(signals)

        def channel(topic: str, message: str) -> foxglove.Channel:
            schema = foxglove.Schema(name=f"racing.{message}", encoding="protobuf", data=fds)
            return foxglove.Channel(topic, schema=schema, message_encoding="protobuf", context=ctx)

        self.telemetry = channel(TOPICS["telemetry"], "Telemetry")
        self.block = channel(TOPICS["block"], "TelemetryBlock")
        self.events = channel(TOPICS["events"], "RaceEvent")
        if track is not None:  # an imported log flown without a track has no gates
            gates = foxglove.channels.SceneUpdateChannel(TOPICS["gates"], context=ctx)
            gates.log(gate_scene(track), log_time=0)
            gates.close()  # logged once; its topic is free for a live view's channel, which replays it to late clients
        self.pending_events: list[tuple[bytes, int]] = []
        self.open = True

    def close(self) -> None:
        if self.open:
            self.writer.close()
            os.replace(self.tmp, self.path)
            self.open = False

    def abort(self) -> None:
        """Close without publishing: the partial file is removed, ``path`` is left as it was."""
        if self.open:
            self.open = False
            try:
                self.writer.close()
            finally:
                self.tmp.unlink(missing_ok=True)


class _Sink:
    """The file side of a RolloutWriter: per-step matrices and events in, MCAP files out (numpy only)."""

    def __init__(self, paths: list[Path], infos: list[RolloutInfo], track: TrackSpec | None, signals: SignalSet, *,
                 period_s: float, attachments: dict[str, tuple[str, bytes]], flush_every_s: float, compression: str) -> None:
        options = write_options(compression=compression)
        self.signals = signals
        self.step_encoder = _StepEncoder(signals)
        self.files = [_RolloutFile(Path(p), info, track, signals, attachments, options, self.step_encoder.has_pose)
                      for p, info in zip(paths, infos, strict=True)]
        self.n = len(self.files)
        self.block_steps = max(1, int(round(flush_every_s / period_s)))
        # the current second of telemetry: [block_steps, n, columns], and which rollouts were live
        self._block = np.empty((self.block_steps, self.n, len(signals.columns)))
        self._block_live = np.zeros((self.block_steps, self.n), dtype=bool)
        self._block_len = 0
        self.open = np.ones(self.n, dtype=bool)

    def next_row(self) -> np.ndarray:
        """The [n, columns] matrix of the next step, to fill in place, then :meth:`commit`."""
        return self._block[self._block_len]

    def commit(self, active: np.ndarray, events: list[tuple[int, bytes, int]]) -> None:
        """Store the step filled in :meth:`next_row` (written for the ``active`` rollouts) and its events.

        The step is only stored; its messages are encoded (one vectorised pass over the whole
        second) and written when the second's chunk is closed, which is also when they would
        first reach the disk: the per-step cost in the rollout loop is a copy.
        """
        for i, data, t_ns in events:
            self.files[i].pending_events.append((data, t_ns))
        self._block_live[self._block_len] = active
        self._block_len += 1
        if self._block_len >= self.block_steps:
            self._write_blocks(flush=True)

    def _write_steps(self, targets: np.ndarray) -> None:
        """The per-step messages (tf, pose, telemetry) of the stored steps of ``targets``."""
        count = self._block_len
        if count == 0 or targets.size == 0:
            return
        values = self._block[:count][:, targets]  # [steps, k, columns]
        t_ns = values[..., 0].astype(np.int64)  # [steps, k]: per rollout (measured times may differ)
        stamped = np.empty((count, targets.size, values.shape[2] + 2))
        stamped[..., :-2] = values
        stamped[..., -2] = t_ns // 1_000_000_000
        stamped[..., -1] = t_ns % 1_000_000_000
        encoder = self.step_encoder
        encoded = encoder.encode(stamped.reshape(-1, stamped.shape[2])).reshape(count, targets.size, -1)
        width, tf_end, pose_end = encoded.shape[2], encoder.tf_end, encoder.pose_end
        live = self._block_live[:count][:, targets]
        for k, i in enumerate(targets.tolist()):
            rollout = self.files[i]
            telemetry = rollout.telemetry.base.log
            data = encoded[:, k].tobytes()
            times = t_ns[:, k].tolist()
            if encoder.has_pose:
                tf, pose = rollout.tf.base.log, rollout.pose.base.log
                for step in np.flatnonzero(live[:, k]).tolist():
                    at, time_ns = step * width, times[step]
                    tf(data[at : at + tf_end], time_ns, None)
                    pose(data[at + tf_end : at + pose_end], time_ns, None)
                    telemetry(data[at + pose_end : at + width], time_ns, None)
            else:
                for step in np.flatnonzero(live[:, k]).tolist():
                    at = step * width
                    telemetry(data[at : at + width], times[step], None)

    def _write_blocks(self, *, flush: bool, only: np.ndarray | None = None) -> None:
        """Per rollout: the stored steps' messages in one chunk, then pending events and the telemetry block."""
        live = self._block_live[: self._block_len]
        has_events = np.array([bool(f.pending_events) for f in self.files])
        targets = np.flatnonzero((live.any(0) | has_events) & self.open) if only is None else only
        self._write_steps(targets)
        names = list(self.signals.columns[1:])
        for i in targets:
            rollout = self.files[i]
            rollout.writer.flush()  # close the chunk of per-step messages
            for data, t_ns in rollout.pending_events:
                rollout.events.log(data, log_time=t_ns)
            rollout.pending_events.clear()
            rows = live[:, i]
            if rows.any():
                values = self._block[: self._block_len][rows, i]
                t_ns = values[:, 0].astype("<i8")  # exact; every other signal as float32 (far below any noise)
                block = schemas.TelemetryBlock(t_ns_first=int(t_ns[0]), t_ns_last=int(t_ns[-1]), rows=values.shape[0],
                                               column_names=names, t_ns=t_ns.tobytes(),
                                               values_f4=np.ascontiguousarray(values[:, 1:].T, dtype="<f4").tobytes())
                rollout.block.log(block.SerializeToString(), log_time=block.t_ns_last)
            if flush:
                rollout.writer.flush()  # events and block in a chunk of their own
        if only is None:
            self._block_len = 0
        else:
            self._block_live[:, only] = False

    def end(self, indices: np.ndarray, events: list[tuple[int, bytes, int]]) -> None:
        for i, data, t_ns in events:
            self.files[i].pending_events.append((data, t_ns))
        self._write_blocks(flush=False, only=indices)
        for i in indices:
            self.files[i].close()
        self.open[indices] = False

    def close(self) -> None:
        self.end(np.flatnonzero(self.open), [])


class RolloutWriter:
    """Writes N rollouts (one MCAP file each) from named signals and race events.

    Per row (one step of every live rollout): call :meth:`event` for what happened in it, then
    :meth:`log` with its signal values; :meth:`end` finishes rollouts, :meth:`close` all.

        writer = RolloutWriter(paths, infos, track, produces=["position_m", "velocity_mps"], period_s=0.01)
        writer.log(t_ns, {"position_m": p, "velocity_mps": v})    # [N, 3] arrays; [N] for scalars

    ``track``: the track whose gates go to ``/track/gates`` (None: a log flown without one, no gates).
    ``produces``: the signals the source has, by their names in :data:`sim.signals.TELEMETRY` or as
    the source's own :class:`~sim.signals.Signal` declarations; every other standard signal is
    NULL in the index. The writer fills ``t_ns`` (given to :meth:`log`), ``step`` (rows logged
    before), ``lap_index`` (``lap_completed`` events so far) and ``speed_mps`` (from velocity,
    unless the source gives it). ``period_s`` is the nominal time between rows: a block is written
    every ``flush_every_s / period_s`` rows, so a killed process loses at most that much.

    Chunks are lz4 by default: closing a second's chunk costs a third of zstd's time inside the
    rollout loop, for files about 1.5x larger (``compression="zstd"`` for archives). Writers
    cannot be pickled: create them in the process that writes.
    """

    def __init__(self, paths: list[Path], infos: list[RolloutInfo], track: TrackSpec | None, *,
                 produces: Iterable[str | Signal], period_s: float, attachments: dict[str, tuple[str, bytes]] | None = None,
                 flush_every_s: float = 1.0, compression: str = "lz4") -> None:
        if len(paths) != len(infos):
            raise ValueError("one RolloutInfo per path")
        self.n = len(paths)
        produces = list(produces)
        produced = {p.name if isinstance(p, Signal) else p for p in produces}
        owned = produced & {"t_ns", "step", "lap_index"}
        if owned:
            raise ValueError(f"{sorted(owned)}: the writer fills these itself; a source does not produce them")
        self.signals = file_signals(produces)
        self.inputs = tuple(s.name for s in self.signals if s.name in produced)
        self._derive_speed = "speed_mps" not in self.inputs and "velocity_mps" in self.signals
        self._slots = [(name, self.signals.slices[name]) for name in self.inputs]
        self._lap_column = self.signals.slices["lap_index"].start
        if self._derive_speed:
            self._speed_column = self.signals.slices["speed_mps"].start
            self._velocity = self.signals.slices["velocity_mps"]
        self.rows = 0  # rows logged (the next row's step)
        self.active = np.ones(self.n, dtype=bool)
        self.laps = np.zeros(self.n, dtype=np.int64)
        self.last_t_ns = np.zeros(self.n, dtype=np.int64)
        self._events_out: list[tuple[int, bytes, int]] = []
        self._sink = _Sink([Path(p) for p in paths], list(infos), track, self.signals, period_s=period_s,
                           attachments=attachments or {}, flush_every_s=flush_every_s, compression=compression)

    def log(self, t_ns: int | np.ndarray, values: Mapping[str, np.ndarray], *, active: np.ndarray | None = None) -> None:
        """One row for every active rollout (``active``: [N] bool, default all not ended).

        ``values``: every produced signal by name, [N] for a scalar, [N, width] otherwise; NaN
        marks a value missing in a row (NULL in the index).
        """
        if values.keys() != set(self.inputs):
            missing, unknown = set(self.inputs) - values.keys(), values.keys() - set(self.inputs)
            raise KeyError(f"signals: missing {sorted(missing)}, not declared {sorted(unknown)} (declared: {list(self.inputs)})")
        live = self.active.copy() if active is None else np.asarray(active, dtype=bool) & self.active
        m = self._sink.next_row()  # written in place, into the second's block
        m[:, 0] = t_ns
        m[:, 1] = self.rows
        for name, where in self._slots:
            value = values[name]
            m[:, where] = value if value.ndim == 2 else value[:, None]
        m[:, self._lap_column] = self.laps
        if self._derive_speed:
            v = m[:, self._velocity]
            m[:, self._speed_column] = np.sqrt((v * v).sum(1))
        self.last_t_ns = np.where(live, m[:, 0].astype(np.int64), self.last_t_ns)
        self.rows += 1
        events, self._events_out = self._events_out, []
        self._sink.commit(live, events)

    def event(self, i: int, kind: str, t_ns: int, **fields: object) -> None:
        """A race event of rollout ``i`` in the row about to be logged: ``gate_passed`` (gate_index,
        speed_mps, margin_m), ``lap_completed`` (lap_time_s, lap_timed), ``crash`` (crash_reason),
        ``finished``, ``timeout``, ``failsafe`` (reason, response: a flight's safety supervisor stepped in).
        The writer adds the step and the lap index."""
        if kind not in EVENT_KINDS:
            raise ValueError(f"unknown event kind {kind!r}; known: {', '.join(EVENT_KINDS)}")
        i = int(i)
        event = schemas.RaceEvent(t_ns=int(t_ns), step=self.rows, kind=kind, lap_index=int(self.laps[i]), **fields)
        self._events_out.append((i, event.SerializeToString(), int(t_ns)))
        if kind == "lap_completed":
            self.laps[i] += 1

    def context(self, i: int = 0) -> foxglove.Context:
        """The foxglove context of rollout ``i``'s file: a live server started on it
        (``foxglove.start_server(context=...)``) serves the same channels and messages as the file,
        from when it starts (the gate scene, logged before, it must log again: workers.flight.session)."""
        return self._sink.files[i].context

    def end(self, indices: Iterable[int] | np.ndarray, *, outcome: list[str] | None = None) -> None:
        """Finish the rollouts in ``indices``: write their last block (and a ``timeout`` event where
        ``outcome`` says so), close their files."""
        indices = np.asarray(list(indices) if not isinstance(indices, np.ndarray) else indices, dtype=np.int64)
        keep = self.active[indices]
        outcome = [o for o, k in zip(outcome, keep, strict=True) if k] if outcome is not None else None
        indices = indices[keep]
        if indices.size == 0:
            return
        if outcome is not None:
            for i, kind in zip(indices, outcome, strict=True):
                if kind == "timeout":
                    event = schemas.RaceEvent(t_ns=int(self.last_t_ns[i]), step=max(self.rows - 1, 0), kind="timeout",
                                              lap_index=int(self.laps[i]))
                    self._events_out.append((int(i), event.SerializeToString(), int(self.last_t_ns[i])))
        events, self._events_out = self._events_out, []
        self._sink.end(indices, events)  # the other rollouts' events wait in their files for the next block
        self.active[indices] = False

    def close(self) -> None:
        """Finish every rollout still open and close the files."""
        self.end(np.flatnonzero(self.active))
        self._sink.close()

    def abort(self) -> None:
        """Give up every rollout still open: their partial files are removed, never renamed into
        place (an importer that fails half-way leaves the previous file of that name, if any)."""
        for i in np.flatnonzero(self.active):
            self._sink.files[i].abort()
        self.active[:] = False
        self._sink.open[:] = False

    def __enter__(self) -> RolloutWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def rollout_path(root: Path, experiment_id: str, run_id: str, rollout_id: str) -> Path:
    """``<root>/logs/<experiment_id>/<run_id>/<rollout_id>.mcap`` (docs/ARCHITECTURE.md storage layout)."""
    for name, value in (("experiment_id", experiment_id), ("run_id", run_id), ("rollout_id", rollout_id)):
        if not value or os.sep in value or value.startswith("."):
            raise ValueError(f"{name} {value!r} cannot be a path component")
    return Path(root) / "logs" / experiment_id / run_id / f"{rollout_id}.mcap"
