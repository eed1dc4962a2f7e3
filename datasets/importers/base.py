"""What every importer shares: the imported log, the checks of bad input, frames, and the write.

    log = ulog.read(path, options)              # refuses a malformed file (BadInputError): nothing written
    result = write_import(root, log, options)   # one MCAP file, its run indexed

A log becomes one rollout named by the sha256 of the file's bytes (``<format>-<16 hex digits>``),
in the run of the same name under the experiment ``options.experiment`` (``imports`` by default):
importing the same file again rewrites that file and that run's index fragments, so its rows are
replaced, never duplicated. The MCAP file is written under a temporary name and renamed into place
when complete (the writer's ``.part`` files), then the run is indexed (fragments renamed into place),
while an exclusive ``flock`` on the run's ``.ingest.lock`` keeps two imports of one file apart.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim.errors import BadInputError
from sim.signals import TELEMETRY, Signal

MAX_NAN_RUN_S = 0.1
"""The longest run of missing values (NaN or empty) a column may have; shorter runs are NULL in the index."""
PILOT_KINDS = ("human", "policy", "mpc", "scripted")
EXPERIMENT = "imports"


@dataclass(frozen=True)
class Transform:
    """Where the log's frame lies in the track's frame: ``p_track = Rz(yaw) p_log + (x, y, z)``."""

    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    yaw_deg: float = 0.0

    @classmethod
    def parse(cls, text: str) -> Transform:
        parts = text.split(",")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            values = []
        if len(values) != 4 or not all(math.isfinite(v) for v in values):
            raise BadInputError(f"{text!r} is not x,y,z,yaw (metres and degrees, four finite numbers)", where="--transform")
        return cls(*values)

    def __str__(self) -> str:
        return f"{self.x_m:g},{self.y_m:g},{self.z_m:g},{self.yaw_deg:g}"


@dataclass
class ImportOptions:
    pilot: str
    pilot_kind: str | None = None
    """None: the format's own view (RAtM autonomous flights are ``scripted``, everything else ``human``)."""
    track: str | None = None
    """A registered track name or a track YAML file; None: no gates, no laps (statistics only)."""
    transform: Transform | None = None
    drone: str = "race_4s"
    """The drone whose collision radius is the margin a gate pass needs (as in the simulator)."""
    experiment: str = EXPERIMENT
    controller: str | None = None
    """The rollout's ``controller`` column (default: the pilot kind, e.g. ``human``)."""
    timed_from_start: bool = False
    """Time the first lap from the log's first row (a log that starts at the race start); else it is
    flown untimed and laps are timed last gate to last gate."""
    mapping: Path | None = None
    """The column mapping YAML of a mocap CSV."""


@dataclass
class ImportedLog:
    """One log as named signals: float64 arrays ``[rows]`` or ``[rows, width]`` in SI units, world
    ENU and body FLU, quaternions xyzw (world_from_body), NaN where a row lacks a value."""

    format: str
    path: Path
    t_ns: np.ndarray
    """int64 [rows], measured time since the log's first row, strictly increasing."""
    values: dict[str, np.ndarray]
    own_signals: tuple[Signal, ...] = ()
    """Signals of the format's own (their names are keys of ``values`` too)."""
    pilot_kind: str = "human"
    metadata: dict[str, str] = field(default_factory=dict)
    attachments: dict[str, tuple[str, bytes]] = field(default_factory=dict)

    @property
    def rows(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass
class ImportResult:
    path: Path
    """The MCAP file written."""
    experiment_id: str
    rollout_id: str
    rows: int
    laps_completed: int
    gates_passed: int
    replaced: bool
    """Whether a file of the same content had been imported before (its rows were replaced)."""


# -- checks -----------------------------------------------------------------------------------------


def content_id(path: Path, format_name: str) -> tuple[str, str]:
    """(rollout id, full sha256) of a file's bytes."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    full = digest.hexdigest()
    return f"{format_name}-{full[:16]}", full


def check_time(t: np.ndarray, where: Callable[[int], str], name: str = "time") -> None:
    """Refuse time that is missing, not finite, duplicated or going back, naming the first bad row."""
    t = np.asarray(t)
    if t.shape[0] < 2:
        raise BadInputError(f"{t.shape[0]} row(s): a log needs at least two", where=where(0))
    if t.dtype.kind == "f":
        bad = np.flatnonzero(~np.isfinite(t))
        if bad.size:
            raise BadInputError(f"{name} is missing or not a number", where=where(int(bad[0])))
    step = np.diff(t)
    bad = np.flatnonzero(step <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        what = "duplicated" if step[k - 1] == 0 else "going back"
        raise BadInputError(f"{name} {t[k]} is not after the previous row's {t[k - 1]} ({what} time)", where=where(k))


def nan_runs(missing: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) rows of each run of True."""
    if not missing.any():
        return []
    edges = np.diff(np.concatenate([[0], missing.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), (np.flatnonzero(edges == -1) - 1).tolist(), strict=True))


def check_nan_runs(name: str, values: np.ndarray, t_ns: np.ndarray, where: Callable[[int, int], str],
                   max_run_s: float = MAX_NAN_RUN_S) -> None:
    """Refuse a column whose values are missing for longer than ``max_run_s`` (or everywhere)."""
    missing = ~np.isfinite(values)
    if missing.ndim == 2:
        missing = missing.any(axis=1)
    for first, last in nan_runs(missing):
        before = t_ns[first - 1] if first > 0 else t_ns[first]
        after = t_ns[last + 1] if last + 1 < len(t_ns) else t_ns[last]
        span_s = (after - before) / 1e9
        if span_s > max_run_s or (first == 0 and last == len(t_ns) - 1):
            raise BadInputError(f"{name} is missing (NaN or empty) in {last - first + 1} consecutive rows ({span_s:.3f} s; "
                                f"at most {max_run_s:g} s is taken as NULL)", where=where(first, last))


def require_columns(available: list[str], wanted: list[str], where: str, what: str = "column") -> None:
    missing = [c for c in wanted if c not in available]
    if missing:
        raise BadInputError(f"missing {what}(s) {', '.join(missing)}", where=where)


# -- frames -------------------------------------------------------------------------------------------

_NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""v_enu = _NED_TO_ENU @ v_ned (east = y_ned, north = x_ned, up = -down)."""
Q_ENU_FROM_NED = np.array([math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0])
"""xyzw: a half turn about (1, 1, 0)/sqrt(2), the rotation of _NED_TO_ENU."""
Q_FRD_FROM_FLU = np.array([1.0, 0.0, 0.0, 0.0])
"""xyzw: a half turn about x (forward-right-down from forward-left-up)."""


def ned_to_enu(v_ned: np.ndarray) -> np.ndarray:
    """[rows, 3] world NED -> world ENU (also velocities)."""
    return np.stack([v_ned[:, 1], v_ned[:, 0], -v_ned[:, 2]], axis=1)


def frd_to_flu(v_frd: np.ndarray) -> np.ndarray:
    """[rows, 3] body FRD -> body FLU (rates, accelerations)."""
    return np.stack([v_frd[:, 0], -v_frd[:, 1], -v_frd[:, 2]], axis=1)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of xyzw quaternions (broadcast over rows): the rotation a after b."""
    ax, ay, az, aw = np.moveaxis(np.broadcast_to(a, np.broadcast_shapes(a.shape, b.shape)), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.broadcast_to(b, np.broadcast_shapes(a.shape, b.shape)), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def quat_ned_frd_to_enu_flu(q_xyzw: np.ndarray) -> np.ndarray:
    """world_from_body NED/FRD -> ENU/FLU: q_enu_flu = q_enu_ned * q_ned_frd * q_frd_flu."""
    return canonical(quat_multiply(quat_multiply(Q_ENU_FROM_NED, q_xyzw), Q_FRD_FROM_FLU))


def canonical(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternions with w >= 0 (q and -q are the same rotation)."""
    q = q_xyzw / np.linalg.norm(q_xyzw, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """[rows, 3, 3] rotation matrices -> [rows, 4] xyzw (Shepperd's method, branch per row)."""
    m00, m11, m22 = r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]
    trace = m00 + m11 + m22
    q = np.empty((r.shape[0], 4))
    with np.errstate(invalid="ignore", divide="ignore"):
        cases = [
            (trace, lambda s: [(r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 1, 0] - r[:, 0, 1]) / s, s / 4],
             lambda: 2 * np.sqrt(1 + trace)),
            (m00, lambda s: [s / 4, (r[:, 0, 1] + r[:, 1, 0]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s, (r[:, 2, 1] - r[:, 1, 2]) / s],
             lambda: 2 * np.sqrt(1 + m00 - m11 - m22)),
            (m11, lambda s: [(r[:, 0, 1] + r[:, 1, 0]) / s, s / 4, (r[:, 1, 2] + r[:, 2, 1]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s],
             lambda: 2 * np.sqrt(1 - m00 + m11 - m22)),
            (m22, lambda s: [(r[:, 0, 2] + r[:, 2, 0]) / s, (r[:, 1, 2] + r[:, 2, 1]) / s, s / 4, (r[:, 1, 0] - r[:, 0, 1]) / s],
             lambda: 2 * np.sqrt(1 - m00 - m11 + m22)),
        ]
        choice = np.argmax(np.stack([trace, m00, m11, m22], axis=1), axis=1)
        for k, (_, formula, scale) in enumerate(cases):
            rows = choice == k
            if rows.any():
                q[rows] = np.stack(formula(scale()), axis=1)[rows]
    return canonical(q)


def quat_yaw(yaw_rad: float) -> np.ndarray:
    return np.array([0.0, 0.0, math.sin(yaw_rad / 2), math.cos(yaw_rad / 2)])


def apply_transform(values: dict[str, np.ndarray], transform: Transform) -> dict[str, np.ndarray]:
    """World quantities moved into the track's frame (body quantities are unchanged)."""
    yaw = math.radians(transform.yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = dict(values)
    if "position_m" in out:
        out["position_m"] = out["position_m"] @ rz.T + np.array([transform.x_m, transform.y_m, transform.z_m])
    if "velocity_mps" in out:
        out["velocity_mps"] = out["velocity_mps"] @ rz.T
    if "orientation_xyzw" in out:
        out["orientation_xyzw"] = canonical(quat_multiply(quat_yaw(yaw), out["orientation_xyzw"]))
    return out


# -- resampling (ULog topics onto one clock) ------------------------------------------------------------


def interpolate(t_src: np.ndarray, v_src: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Linear interpolation of [n] or [n, k] samples at ``t_dst``; NaN outside the samples' span."""
    v = v_src.reshape(len(t_src), -1).astype(np.float64)
    ts, td = t_src.astype(np.float64), t_dst.astype(np.float64)
    out = np.stack([np.interp(td, ts, v[:, k]) for k in range(v.shape[1])], axis=1)
    out[(td < ts[0]) | (td > ts[-1])] = np.nan
    return out.reshape((len(t_dst), *v_src.shape[1:]))


def hold(t_src: np.ndarray, v_src: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """The latest sample at or before each ``t_dst`` (zero-order hold); NaN before the first sample."""
    k = np.searchsorted(t_src, t_dst, side="right") - 1
    out = v_src[np.maximum(k, 0)].astype(np.float64)
    out[k < 0] = np.nan
    return out


# -- writing ----------------------------------------------------------------------------------------------


def track_file(name_or_path: str) -> Path:
    from sim.track import TRACKS

    path = Path(name_or_path)
    return path if name_or_path.endswith((".yaml", ".yml")) else TRACKS.directory / f"{name_or_path}.yaml"


def write_import(root: str | Path, log: ImportedLog, options: ImportOptions) -> ImportResult:
    """Write one imported log as a rollout file (``kind: import``) and index its run."""
    from datasets.gate_events import gate_events
    from datasets.indexer import index_run
    from datasets.provenance import code_version
    from datasets.storage import check_id
    from datasets.writer import RolloutInfo, RolloutWriter, rollout_path
    from sim.drone import load_drone
    from sim.track import load_track

    root = Path(root)
    check_id(options.experiment, "--experiment")
    pilot_kind = options.pilot_kind or log.pilot_kind
    if pilot_kind not in PILOT_KINDS:
        raise BadInputError(f"{pilot_kind!r} is not one of {', '.join(PILOT_KINDS)}", where="--pilot-kind")
    drone = load_drone(options.drone)
    track = load_track(options.track) if options.track else None
    rollout_id, sha256 = content_id(log.path, log.format)
    values = apply_transform(log.values, options.transform) if options.transform else log.values
    events = []
    if track is not None and "position_m" in values:
        events = gate_events(track, log.t_ns, values["position_m"], radius_m=drone.collision_radius_m,
                             v_world_mps=values.get("velocity_mps"), timed_from_start=options.timed_from_start)
    code = code_version()
    info = RolloutInfo(options.experiment, rollout_id, rollout_id, kind="import", controller=options.controller or pilot_kind,
                       pilot=options.pilot, pilot_kind=pilot_kind, model="real", track=track.name if track else "",
                       drone=drone.name, git_sha=code.git_sha,
                       extra={**code.metadata(), "format": log.format, "source_file": log.path.name, "source_sha256": sha256,
                              "transform": str(options.transform) if options.transform else "",
                              "timed_from_start": str(options.timed_from_start).lower(), **log.metadata})
    attachments = dict(log.attachments)
    attachments["import.json"] = ("application/json", json.dumps(
        {"format": log.format, "source_file": str(log.path), "source_sha256": sha256, "pilot": options.pilot,
         "pilot_kind": pilot_kind, "track": options.track, "transform": str(options.transform) if options.transform else None,
         "drone": drone.name, "timed_from_start": options.timed_from_start}, indent=1).encode())
    if options.track:
        attachments["track.yaml"] = ("text/yaml", track_file(options.track).read_bytes())
    path = rollout_path(root, options.experiment, rollout_id, rollout_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    produces = [name for name in log.values if name in TELEMETRY] + list(log.own_signals)
    period_s = float(np.median(np.diff(log.t_ns))) / 1e9
    with (path.parent / ".ingest.lock").open("a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        replaced = path.exists()
        writer = RolloutWriter([path], [info], track, produces=produces, period_s=period_s, attachments=attachments,
                               compression="zstd")
        try:
            _feed(writer, log.t_ns, values, events)
        except BaseException:
            writer.abort()
            raise
        writer.close()
        index_run(root, options.experiment, rollout_id)
    laps = sum(1 for _, kind, _, _ in events if kind == "lap_completed")
    gates = sum(1 for _, kind, _, _ in events if kind == "gate_passed")
    return ImportResult(path, options.experiment, rollout_id, log.rows, laps, gates, replaced)


def _feed(writer, t_ns: np.ndarray, values: dict[str, np.ndarray], events: list) -> None:
    """Every row through the writer, with its race events before it (as the simulator's logger does)."""
    arrays = {name: np.ascontiguousarray(v, dtype=np.float64) for name, v in values.items()}
    at = 0
    for row in range(t_ns.shape[0]):
        while at < len(events) and events[at][0] == row:
            _, kind, event_t_ns, fields = events[at]
            writer.event(0, kind, event_t_ns, **fields)
            at += 1
        writer.log(int(t_ns[row]), {name: v[row : row + 1] for name, v in arrays.items()})
