"""``python -m platform.replay``: chosen laps in Rerun, overlaid on their lap start.

    python -m platform.replay --lap LAP_ID [--lap LAP_ID ...] --save laps.rrd
    python -m platform.replay --sql "SELECT lap_id FROM lap_times ORDER BY lap_time_s LIMIT 3" --web
    python -m platform.replay --lap LAP_ID --spawn                     # the desktop viewer, when a display exists

Laps are looked up in the index; only the chunks of each rollout's MCAP file that overlap the lap
are read. Logged to Rerun (world frame, Z up): the track's gates as boxes, then per lap under
``laps/<pilot>/<controller>/<lap>``: the drone's pose over time, its path coloured by speed, and
time series of speed, collective thrust command, per-motor throttle, battery voltage and body
rates. The timeline ``lap_time`` is the time since the lap's start, so laps line up.
Bad input (an unknown lap id, a query with no laps or no ``lap_id`` column, a missing MCAP file)
exits with 2.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.console import Console

from datasets.catalog import QueryRefusedError, connect, run_query
from datasets.contract import TOPICS
from datasets.reader import decode_block, iter_raw, read_track
from datasets.storage import Storage
from platform import cli
from platform.storage import indexed_root, log_file, open_storage
from sim.errors import BadInputError
from sim.signals import TELEMETRY
from sim.track import TrackSpec

SERIES = {  # entity under the lap -> the signal plotted there (sim.signals)
    "speed_mps": "speed_mps",
    "collective_cmd_mps2": "collective_thrust_cmd_mps2",
    "throttle": "motor_throttle",
    "voltage_v": "battery_voltage_v",
    "body_rates_radps": "body_rates_radps",
}


@dataclass
class Lap:
    lap_id: str
    rollout_id: str
    lap_index: int
    t_start_ns: int
    t_end_ns: int
    controller: str
    pilot: str
    lap_time_s: float | None
    path: Path
    track: str

    @property
    def entity(self) -> str:
        return f"laps/{entity_name(self.pilot)}/{entity_name(self.controller)}/{entity_name(self.lap_id)}"


def entity_name(text: str) -> str:
    """One entity-path part: characters other than letters, digits, _ . - become _ (lap ids hold /)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text or "unknown")


def find_laps(root: Path, lap_ids: list[str] | None, sql: str | None, store: Storage | None = None) -> list[Lap]:
    con = connect(root)
    if sql is not None:
        try:
            chosen = run_query(con, sql)
        except QueryRefusedError:
            raise
        except Exception as exc:
            raise BadInputError(f"the query failed: {exc}", where="--sql") from exc
        if "lap_id" not in chosen.column_names:
            raise BadInputError(f"the query must return a lap_id column (it returned {chosen.column_names})", where="--sql")
        lap_ids = [str(x) for x in chosen.column("lap_id").to_pylist()]
        if not lap_ids:
            raise BadInputError("the query returned no laps", where="--sql")
    assert lap_ids is not None
    quoted = ", ".join("'" + i.replace("'", "''") + "'" for i in lap_ids)
    rows = run_query(con, f"""
        SELECT l.lap_id, l.experiment_id, l.run_id, l.rollout_id, l.lap_index, l.t_start_ns, l.t_end_ns, l.controller, l.pilot, l.lap_time_s,
               r.path, l.track
        FROM laps l JOIN rollouts r USING (experiment_id, run_id, rollout_id)
        WHERE l.lap_id IN ({quoted})""").to_pylist()
    found = {r["lap_id"]: r for r in rows}
    missing = [i for i in lap_ids if i not in found]
    if missing:
        raise BadInputError(f"no lap with id {', '.join(missing[:5])} in the index", where="--lap")
    laps = []
    for lap_id in dict.fromkeys(lap_ids):
        r = found[lap_id]
        path = log_file(store or Storage.open(root), r["experiment_id"], r["run_id"], r["path"])
        if not path.is_file():
            raise BadInputError(f"the MCAP file of lap {lap_id} is missing: {path}", where=str(path))
        laps.append(Lap(lap_id, r["rollout_id"], int(r["lap_index"]), int(r["t_start_ns"]), int(r["t_end_ns"]),
                        r["controller"], r["pilot"], r["lap_time_s"], path, r["track"]))
    return laps


def _damaged(lap: Lap, exc: Exception) -> BadInputError:
    return BadInputError(f"the MCAP file of lap {lap.lap_id} cannot be read ({type(exc).__name__}: {exc}); it is "
                         "truncated or damaged: python -m platform.index records it in index_errors", where=str(lap.path))


def lap_telemetry(lap: Lap) -> dict[str, np.ndarray]:
    """The telemetry columns of one lap, read from the chunks that overlap it."""
    parts, times, names = [], [], None
    try:
        messages, _, attachments, _ = iter_raw(lap.path, [TOPICS["block"]], time_range_ns=(lap.t_start_ns, lap.t_end_ns))
        for message in messages:
            names, t_ns, matrix = decode_block(message.data)
            parts.append(matrix)
            times.append(t_ns)
        if parts and any(m.shape[0] != len(names) or m.shape[1] != len(t) for m, t in zip(parts, times, strict=True)):
            raise ValueError("a telemetry block whose columns and rows disagree")
    except Exception as exc:  # noqa: BLE001 - a truncated or bit-flipped file: whatever the decoder raised
        raise _damaged(lap, exc) from None
    if not parts or names is None:
        raise BadInputError(f"lap {lap.lap_id} has no telemetry in {lap.path}", where=str(lap.path))
    columns = dict(zip(names, np.concatenate(parts, axis=1).astype(np.float64), strict=True))
    t = columns["t_ns"] = np.concatenate(times)
    keep = (t >= lap.t_start_ns) & (t <= lap.t_end_ns)
    return {k: v[keep] for k, v in columns.items()}


def track_of(laps: list[Lap]) -> TrackSpec | None:
    try:
        return read_track(laps[0].path, laps[0].track)
    except BadInputError:
        raise
    except Exception as exc:  # noqa: BLE001 - a truncated or bit-flipped file
        raise _damaged(laps[0], exc) from None


def speed_colours(speed: np.ndarray) -> np.ndarray:
    """Blue (slow) to red (fast), uint8 RGB."""
    top = max(float(speed.max()) if speed.size else 1.0, 1e-6)
    x = np.clip(speed / top, 0.0, 1.0)
    return np.stack([255 * x, 64 * (1 - np.abs(2 * x - 1)), 255 * (1 - x)], axis=-1).astype(np.uint8)


def log_laps(rec, laps: list[Lap], track: TrackSpec | None) -> dict[str, int]:
    import rerun as rr

    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if track is not None:
        half = track.gate.opening_m / 2 + track.gate.frame_width_m
        yaws = [math.radians(g.heading_deg) for g in track.gates]
        rec.log("world/gates", rr.Boxes3D(
            centers=np.array([g.center_m for g in track.gates]),
            half_sizes=[[0.05, half, half]] * len(track.gates),
            quaternions=[rr.Quaternion(xyzw=[0.0, 0.0, math.sin(y / 2), math.cos(y / 2)]) for y in yaws],
            labels=[g.name for g in track.gates]), static=True)
    rows = {}
    for lap in laps:
        data = lap_telemetry(lap)
        t_s = (data["t_ns"] - lap.t_start_ns) * 1e-9
        base = lap.entity
        if not all(c in data for c in (*TELEMETRY["position_m"].columns, *TELEMETRY["orientation_xyzw"].columns)):
            raise BadInputError(f"lap {lap.lap_id} has no position and orientation to replay (a log without a pose)",
                                where=str(lap.path))
        position = np.stack([data[c] for c in TELEMETRY["position_m"].columns], axis=-1)
        quaternion = np.stack([data[c] for c in TELEMETRY["orientation_xyzw"].columns], axis=-1)
        time = [rr.TimeColumn("lap_time", duration=t_s)]
        rec.send_columns(f"world/{base}/drone", indexes=time,
                         columns=rr.Transform3D.columns(translation=position, quaternion=quaternion))
        rec.log(f"world/{base}/drone/body", rr.Boxes3D(half_sizes=[[0.1, 0.1, 0.03]]), static=True)
        segments = np.stack([position[:-1], position[1:]], axis=1)
        speed = data["speed_mps"] if "speed_mps" in data else np.zeros(len(t_s))
        rec.log(f"world/{base}/path", rr.LineStrips3D(segments, colors=speed_colours(np.nan_to_num(speed[1:]))), static=True)
        for name, signal in SERIES.items():
            cols = TELEMETRY[signal].columns
            if not all(c in data for c in cols):
                continue  # a signal the source does not produce (the nominal model has no battery)
            values = np.stack([data[c] for c in cols], axis=-1).astype(np.float64)
            if np.isnan(values).all():
                continue  # e.g. no battery in the nominal model
            rec.send_columns(f"{base}/{name}", indexes=time, columns=rr.Scalars.columns(scalars=values))
        rows[base] = len(t_s)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m platform.replay", description=__doc__.splitlines()[0])
    parser.add_argument("--storage", help="storage root (default $RACING_STORAGE or ./runs)")
    choose = parser.add_mutually_exclusive_group(required=True)
    choose.add_argument("--lap", action="append", dest="laps", metavar="LAP_ID", help="a lap id (repeatable)")
    choose.add_argument("--sql", help="a query returning a lap_id column")
    out = parser.add_mutually_exclusive_group()
    out.add_argument("--save", type=Path, metavar="FILE.rrd", help="write a Rerun recording (the default: laps.rrd)")
    out.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL")
    parser.add_argument("--web-port", type=int, default=9090, help="port of the web viewer (default 9090)")
    out.add_argument("--spawn", action="store_true", help="open the desktop viewer (needs a display)")
    args = parser.parse_args(argv)
    console = cli.console()
    return cli.run(lambda: _main(args, console), console)


def _main(args: argparse.Namespace, console: Console) -> int:
    root = indexed_root(args.storage)
    if args.spawn and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise BadInputError("--spawn needs a display (neither DISPLAY nor WAYLAND_DISPLAY is set); use --save or --web")
    laps = find_laps(root, args.laps, args.sql, open_storage(args.storage))
    track = track_of(laps)
    import rerun as rr

    rec = rr.RecordingStream("drone_racing_replay", recording_id="-".join(lap.lap_id for lap in laps)[:200])
    save = args.save or (None if args.spawn else Path("laps.rrd"))
    if args.web:  # a recording for the web viewer to serve
        import tempfile

        save = Path(tempfile.mkdtemp(prefix="replay-")) / "laps.rrd"
    if save is not None:
        save.parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(save))
    elif args.spawn:
        rec.spawn()
    rows = log_laps(rec, laps, track)
    for entity, n in rows.items():
        console.print(f"{entity}: {n} samples")
    rec.flush()
    if args.web:
        return _serve_web(console, save, args.web_port)
    if save is not None:
        console.print(f"wrote {save}")
    return 0


def _serve_web(console: Console, recording: Path, web_port: int) -> int:
    """The rerun CLI's web viewer bound to 127.0.0.1 (the Python helper binds every interface)."""
    import subprocess

    exe = Path(sys.executable).with_name("rerun")
    command = [str(exe) if exe.exists() else "rerun", "--web-viewer", "--bind", "127.0.0.1",
               "--web-viewer-port", str(web_port), "--port", str(web_port + 1), str(recording)]
    console.print(f"web viewer: http://127.0.0.1:{web_port} (Ctrl-C to stop)")
    try:
        return subprocess.run(command, check=False).returncode
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
