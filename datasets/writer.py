"""Stream rollouts into MCAP files: one file per rollout, all rollouts of a batched env at once.

Channels of every rollout file (DESIGN.md, MCAP contract):

    /tf                      foxglove.FrameTransform (world -> base_link), every control step
    /drone/pose              foxglove.PoseInFrame, every control step
    /track/gates             foxglove.SceneUpdate, once (each gate frame as four bars)
    /drone/telemetry         racing.Telemetry, every control step
    /drone/telemetry_block   racing.TelemetryBlock: the same signals, columnar, one per second
    /race/events             racing.RaceEvent: gate passed, crash, lap completed, finished, timeout

plus a metadata record ``run`` and attachments (the spec, the track file). Message times are
simulated time since the rollout began (``t_ns``; real time for flights). Every ``flush_every_s``
of simulated time the writer closes the chunk of per-step messages, writes that second's events
and telemetry block and closes their chunk too: a killed process loses at most the last second,
and readers that want only blocks and events (the indexer) decompress only their small chunks. Writers cannot be pickled: create them in the
process that runs the rollouts.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import foxglove
import foxglove.messages as fm
import numpy as np
import torch
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from datasets import schemas
from datasets.fixed_encoding import FRAME_TRANSFORM, POSE_IN_FRAME, TELEMETRY, Layout
from sim.quadrotor import QuadParams, QuadState
from sim.race import StepInfo
from sim.task import CrashReason
from sim.track import TrackSpec

from datasets.contract import BLOCK_COLUMNS, INTEGER_COLUMNS, RUN_METADATA, TOPICS  # noqa: E402, F401 - re-exported
# the three per-step messages side by side in one row: one vectorised encoding per step
_STEP_MESSAGES = Layout(FRAME_TRANSFORM.segments, POSE_IN_FRAME.segments, TELEMETRY.segments)
_TF_END = FRAME_TRANSFORM.length
_POSE_END = _TF_END + POSE_IN_FRAME.length
_ENCODE_STEP = _STEP_MESSAGES.matrix_encoder([*BLOCK_COLUMNS, "t_sec", "t_nsec"])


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
    def __init__(self, path: Path, info: RolloutInfo, track: TrackSpec, attachments: dict[str, tuple[str, bytes]],
                 options: MCAPWriteOptions) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.tmp = path.with_name(f".{path.name}.{os.getpid()}-{os.urandom(3).hex()}.part")  # not *.mcap: unseen until close renames it
        self.context = foxglove.Context()
        self.writer = foxglove.open_mcap(str(self.tmp), allow_overwrite=True, context=self.context, writer_options=options)
        self.writer.write_metadata(RUN_METADATA, info.record())
        for name, (media_type, data) in attachments.items():
            self.writer.attach(log_time=0, create_time=0, name=name, media_type=media_type, data=data)
        ctx = self.context
        self.tf = foxglove.Channel(TOPICS["tf"], schema=fm.FrameTransform.get_schema(), message_encoding="protobuf", context=ctx)
        self.pose = foxglove.Channel(TOPICS["pose"], schema=fm.PoseInFrame.get_schema(), message_encoding="protobuf", context=ctx)
        pb = foxglove.Schema(name="racing.Telemetry", encoding="protobuf", data=schemas.FILE_DESCRIPTOR_SET)
        self.telemetry = foxglove.Channel(TOPICS["telemetry"], schema=pb, message_encoding="protobuf", context=ctx)
        self.block = foxglove.Channel(
            TOPICS["block"], message_encoding="protobuf", context=ctx,
            schema=foxglove.Schema(name="racing.TelemetryBlock", encoding="protobuf", data=schemas.FILE_DESCRIPTOR_SET))
        self.events = foxglove.Channel(
            TOPICS["events"], message_encoding="protobuf", context=ctx,
            schema=foxglove.Schema(name="racing.RaceEvent", encoding="protobuf", data=schemas.FILE_DESCRIPTOR_SET))
        gates = foxglove.channels.SceneUpdateChannel(TOPICS["gates"], context=ctx)
        gates.log(gate_scene(track), log_time=0)
        self.pending_events: list[tuple[bytes, int]] = []
        self.open = True

    def close(self) -> None:
        if self.open:
            self.writer.close()
            os.replace(self.tmp, self.path)
            self.open = False


class _Sink:
    """The file side of a RolloutLogger: per-step matrices and events in, MCAP files out (numpy only)."""

    def __init__(self, paths: list[Path], infos: list[RolloutInfo], track: TrackSpec, *, control_dt_s: float,
                 attachments: dict[str, tuple[str, bytes]], flush_every_s: float, compression: str) -> None:
        options = write_options(compression=compression)
        self.files = [_RolloutFile(Path(p), info, track, attachments, options) for p, info in zip(paths, infos, strict=True)]
        self.n = len(self.files)
        self.block_steps = max(1, int(round(flush_every_s / control_dt_s)))
        # the current second of telemetry: [block_steps, n, columns], and which rollouts were live
        self._block = np.empty((self.block_steps, self.n, len(BLOCK_COLUMNS)))
        self._block_live = np.zeros((self.block_steps, self.n), dtype=bool)
        self._block_len = 0
        self.open = np.ones(self.n, dtype=bool)

    def next_row(self) -> np.ndarray:
        """The [n, len(BLOCK_COLUMNS)] matrix of the next step, to fill in place, then :meth:`commit`."""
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
        t_ns = values[:, 0, 0].astype(np.int64)
        stamped = np.empty((count, targets.size, values.shape[2] + 2))
        stamped[..., :-2] = values
        stamped[..., -2] = (t_ns // 1_000_000_000)[:, None]
        stamped[..., -1] = (t_ns % 1_000_000_000)[:, None]
        encoded = _ENCODE_STEP(stamped.reshape(-1, stamped.shape[2])).reshape(count, targets.size, -1)
        width = encoded.shape[2]
        live = self._block_live[:count][:, targets]
        times = t_ns.tolist()
        for k, i in enumerate(targets.tolist()):
            rollout = self.files[i]
            tf, pose, telemetry = rollout.tf.base.log, rollout.pose.base.log, rollout.telemetry.base.log
            data = encoded[:, k].tobytes()
            for step in np.flatnonzero(live[:, k]).tolist():
                at, time_ns = step * width, times[step]
                tf(data[at : at + _TF_END], time_ns, None)
                pose(data[at + _TF_END : at + _POSE_END], time_ns, None)
                telemetry(data[at + _POSE_END : at + width], time_ns, None)

    def _write_blocks(self, *, flush: bool, only: np.ndarray | None = None) -> None:
        """Per rollout: the stored steps' messages in one chunk, then pending events and the telemetry block."""
        live = self._block_live[: self._block_len]
        has_events = np.array([bool(f.pending_events) for f in self.files])
        targets = np.flatnonzero((live.any(0) | has_events) & self.open) if only is None else only
        self._write_steps(targets)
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
                                               column_names=BLOCK_COLUMNS[1:], t_ns=t_ns.tobytes(),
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


class RolloutLogger:
    """Streams N rollouts (one per env of a batched env) into N MCAP files.

    Call :meth:`log_reset` once with the initial state, :meth:`log_step` after every env step,
    and :meth:`end` for each rollout that has finished (or :meth:`close` for all).

    The front turns tensors into one float64 matrix per step and event records; the :class:`_Sink`
    encodes and writes them (a separate object, so it can move to a writer process later).

    Chunks are lz4 by default: closing a second's chunk costs a third of zstd's time inside the
    rollout loop, for files about 1.5x larger (``compression="zstd"`` for archives).
    """

    def __init__(
        self,
        paths: list[Path],
        infos: list[RolloutInfo],
        track: TrackSpec,
        *,
        control_dt_s: float,
        attachments: dict[str, tuple[str, bytes]] | None = None,
        flush_every_s: float = 1.0,
        compression: str = "lz4",
    ) -> None:
        if len(paths) != len(infos):
            raise ValueError("one RolloutInfo per path")
        self.n = len(paths)
        self.dt_ns = int(round(control_dt_s * 1e9))
        self.step = 0
        self.active = np.ones(self.n, dtype=bool)
        self.laps = np.zeros(self.n, dtype=np.int64)
        self._events_out: list[tuple[int, bytes, int]] = []
        self._f_max: torch.Tensor | None = None
        self._sink = _Sink([Path(p) for p in paths], list(infos), track, control_dt_s=control_dt_s,
                           attachments=attachments or {}, flush_every_s=flush_every_s, compression=compression)

    # -- per step ------------------------------------------------------------------------------

    def log_reset(self, state: QuadState, params: QuadParams) -> None:
        zero = torch.zeros(self.n, 1, dtype=params.mass_kg.dtype)
        self._log(state, params, state.command_history[:, 0], zero, None, self.active.copy())

    def log_step(self, state: QuadState, params: QuadParams, command: torch.Tensor, reward: torch.Tensor, info: StepInfo) -> None:
        """Log the state after a step for every active rollout, and its race events."""
        self.step += 1
        self._log(state, params, command, reward[:, None], info, self.active.copy())

    def _log(self, state: QuadState, params: QuadParams, command: torch.Tensor, reward: torch.Tensor,
             info: StepInfo | None, active: np.ndarray) -> None:
        t_ns = self.step * self.dt_ns
        if self._f_max is None:  # per rollout and fixed while it runs: taken once
            self._f_max = (params.thrust_max_n * params.thrust_scale)[:, None]
        motors = state.motor_thrust_n
        if info is None:
            flags = (torch.full((self.n, 4), -1.0, dtype=motors.dtype),)  # target gate -1, no events
        else:  # cat promotes the integer and boolean columns
            flags = (info.next_gate[:, None], info.gate_passed[:, None], info.success[:, None], info.crash_reason[:, None])
        # one tensor, one copy out of torch per step: the simulator's loop pays for little else
        xn = torch.cat((*state[:4], command, motors, motors / self._f_max, reward, *flags), -1).detach().cpu().numpy()
        if info is not None and xn[:, 27:30].any():  # gate passed, finished, crash reason
            self._events(info, active)
        m = self._sink.next_row()  # written in place, into the second's block
        m[:, 0], m[:, 1] = t_ns, self.step
        m[:, 2:27] = xn[:, :25]  # p v q w (13), command (4), motor thrust (4), throttle (4)
        m[:, 27:29] = np.nan  # nominal model: no battery
        m[:, 29:31] = xn[:, 25:27]  # reward, target gate
        m[:, 31] = self.laps
        m[:, 32] = np.sqrt((xn[:, 3:6] ** 2).sum(1))
        events, self._events_out = self._events_out, []
        self._sink.commit(active, events)

    def _events(self, info: StepInfo, active: np.ndarray) -> None:
        """The race events of a step in which something happened (the caller checked)."""
        passed = info.gate_passed.cpu().numpy() & active
        crash = info.crash_reason.cpu().numpy()
        lap = info.lap_completed.cpu().numpy() & active
        success = info.success.cpu().numpy() & active
        t_ns = self.step * self.dt_ns
        pass_t = info.pass_time_s.cpu().double().numpy()
        for i in np.flatnonzero(passed):
            event_t = int(round(pass_t[i] * 1e9))
            self._event(i, schemas.RaceEvent(t_ns=event_t, step=self.step, kind="gate_passed",
                        gate_index=int(info.passed_gate[i]), speed_mps=float(info.pass_speed_mps[i]),
                        margin_m=float(info.pass_margin_m[i]), lap_index=int(self.laps[i])), event_t)
            if lap[i]:
                self._event(i, schemas.RaceEvent(t_ns=event_t, step=self.step, kind="lap_completed",
                            lap_index=int(self.laps[i]), lap_time_s=float(info.lap_time_s[i]),
                            lap_timed=bool(info.lap_timed[i])), event_t)
                self.laps[i] += 1
        for i in np.flatnonzero((crash != 0) & active):
            self._event(i, schemas.RaceEvent(t_ns=t_ns, step=self.step, kind="crash",
                        crash_reason=CrashReason(int(crash[i])).label, lap_index=int(self.laps[i])), t_ns)
        for i in np.flatnonzero(success):
            self._event(i, schemas.RaceEvent(t_ns=t_ns, step=self.step, kind="finished", lap_index=int(self.laps[i])), t_ns)

    def _event(self, i: int, event: object, t_ns: int) -> None:
        self._events_out.append((int(i), event.SerializeToString(), t_ns))

    # -- ending --------------------------------------------------------------------------------

    def end(self, indices: list[int] | np.ndarray, *, outcome: list[str] | None = None) -> None:
        """Finish the rollouts in ``indices``: write their last block and a timeout event if asked, close."""
        indices = np.asarray(indices, dtype=np.int64)
        indices = indices[self.active[indices]]
        if indices.size == 0:
            return
        if outcome is not None:
            t_ns = self.step * self.dt_ns
            for i, kind in zip(indices, outcome, strict=True):
                if kind == "timeout":
                    self._event(int(i), schemas.RaceEvent(t_ns=t_ns, step=self.step, kind="timeout", lap_index=int(self.laps[i])), t_ns)
        events, self._events_out = self._events_out, []
        self._sink.end(indices, events)
        self.active[indices] = False

    def close(self) -> None:
        """Finish every rollout still open and close the files."""
        self.end(np.flatnonzero(self.active))
        self._sink.close()

    def __enter__(self) -> RolloutLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def rollout_path(root: Path, experiment_id: str, run_id: str, rollout_id: str) -> Path:
    """``<root>/logs/<experiment_id>/<run_id>/<rollout_id>.mcap`` (DESIGN.md storage layout)."""
    for name, value in (("experiment_id", experiment_id), ("run_id", run_id), ("rollout_id", rollout_id)):
        if not value or os.sep in value or value.startswith("."):
            raise ValueError(f"{name} {value!r} cannot be a path component")
    return Path(root) / "logs" / experiment_id / run_id / f"{rollout_id}.mcap"
