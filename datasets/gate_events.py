"""Race events of a logged flight, found from its positions with the simulator's own gate test.

    events = gate_events(track, t_ns, p_world_m, radius_m=drone.collision_radius_m)
    for row, kind, event_t_ns, fields in events:   # before logging row ``row``
        writer.event(i, kind, event_t_ns, **fields)

Real logs (PX4, mocap, datasets of piloted flights) carry positions but no gate passages. Each
pair of consecutive rows is a segment tested against every gate plane by
:func:`sim.task.gate_crossings`, the segment-plane test the batched race uses, so an imported lap
is timed exactly as a simulated one would be: gates in order, each passed forwards inside its
opening by at least ``radius_m``, a lap completed at the last gate.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from sim.task import gate_crossings
from sim.track import TrackGeometry, TrackSpec

GateEvent = tuple[int, str, int, dict[str, Any]]
"""(row whose step holds it, event kind, t_ns, the event's fields for RolloutWriter.event)."""


def gate_events(track: TrackSpec, t_ns: np.ndarray, p_world_m: np.ndarray, *, radius_m: float,
                v_world_mps: np.ndarray | None = None, first_gate: int = 0, timed_from_start: bool = True) -> list[GateEvent]:
    """The gate_passed and lap_completed events of one flight, in time order.

    ``t_ns`` [R] and ``p_world_m`` [R, 3] (world ENU, the track's frame); ``v_world_mps`` gives the
    pass speeds (else the segment's mean speed). The first lap is timed from the first row when
    ``timed_from_start`` (a flight that starts at the race start, as the simulator's races do),
    else it is flown untimed and timing starts at its end.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    p = np.asarray(p_world_m, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] != t_ns.shape[0]:
        raise ValueError(f"positions must be [rows, 3] beside t_ns [rows], got {p.shape} and {t_ns.shape}")
    if p.shape[0] < 2:
        return []
    geometry = TrackGeometry.from_spec(track, dtype=torch.float64)
    points = torch.from_numpy(p)
    cross = gate_crossings(geometry, points[:-1], points[1:], radius_m)  # segment k: row k -> row k + 1
    valid = (cross.forward & (cross.margin_m >= radius_m)).numpy()  # [R - 1, G]
    fraction, margin = cross.fraction.numpy(), cross.margin_m.numpy()
    segment_s = np.diff(t_ns) / 1e9
    events: list[GateEvent] = []
    target, lap_start_ns, lap_timed = first_gate, int(t_ns[0]), timed_from_start
    gates = geometry.num_gates
    for k in np.flatnonzero(valid.any(axis=1)).tolist():  # only segments through some gate's opening
        if not valid[k, target]:
            continue
        when = int(t_ns[k] + round(fraction[k, target] * segment_s[k] * 1e9))
        if v_world_mps is not None:
            speed = float(np.linalg.norm(v_world_mps[k + 1]))
        else:
            speed = float(np.linalg.norm(p[k + 1] - p[k]) / max(segment_s[k], 1e-9))
        events.append((k + 1, "gate_passed", when, {"gate_index": target, "speed_mps": speed,
                                                    "margin_m": float(margin[k, target])}))
        if target == gates - 1:
            events.append((k + 1, "lap_completed", when, {"lap_time_s": (when - lap_start_ns) / 1e9, "lap_timed": lap_timed}))
            lap_start_ns, lap_timed = when, True
        target = (target + 1) % gates
    return events
