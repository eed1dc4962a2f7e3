"""A cheap top-down picture of one race (``render_mode="rgb_array"``): numpy only, no plotting library.

The arena's x-y extent fills the image (x to the right, y up, as seen from above). Gates are
drawn as their opening (grey; the next gate red), the drone as a blue disc with a line along its
velocity, and its recent path as a light trail. Meant for videos and quick looks (SB3's
``VecVideoRecorder``, notebooks); the 3-D replay of logged races is Rerun's.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from sim.track import TrackGeometry

BACKGROUND = (255, 255, 255)
BORDER = (60, 60, 60)
GATE = (150, 150, 150)
NEXT_GATE = (220, 40, 40)
DRONE = (30, 90, 220)
TRAIL = (160, 190, 240)


class TopDownRenderer:
    def __init__(self, track: TrackGeometry, *, size_px: int = 256, trail: int = 200) -> None:
        self.size = size_px
        lo = track.arena_min_m[:2].cpu().numpy().astype(np.float64)
        hi = track.arena_max_m[:2].cpu().numpy().astype(np.float64)
        self.lo, self.scale = lo, (size_px - 9) / float(max(hi - lo))
        corners = track.corners_world_m.cpu().numpy()  # [G, 4, 3]: top-left, top-right, ...
        self.gates = [(self._px(c[0, :2]), self._px(c[1, :2])) for c in corners]
        self.trail: deque[np.ndarray] = deque(maxlen=trail)
        self.background = np.empty((size_px, size_px, 3), np.uint8)  # arena and gates, drawn once
        self.background[:] = BACKGROUND
        (c0, r1), (c1, r0) = self._px(lo), self._px(hi)
        for a, b in (((c0, r0), (c1, r0)), ((c1, r0), (c1, r1)), ((c1, r1), (c0, r1)), ((c0, r1), (c0, r0))):
            _line(self.background, np.array(a), np.array(b), BORDER)
        for a, b in self.gates:
            _line(self.background, a, b, GATE, width=2)

    def _px(self, xy: np.ndarray) -> np.ndarray:
        """World x-y (m) -> pixel (column, row), row 0 at the top."""
        col = 4 + (xy[0] - self.lo[0]) * self.scale
        row = self.size - 5 - (xy[1] - self.lo[1]) * self.scale
        return np.array([col, row])

    def reset(self) -> None:
        self.trail.clear()

    def frame(self, p_world_m: np.ndarray, v_world_mps: np.ndarray, next_gate: int) -> np.ndarray:
        """One [size, size, 3] uint8 image of the drone at ``p_world_m`` flying at ``v_world_mps``."""
        image = self.background.copy()
        here = self._px(p_world_m[:2])
        self.trail.append(here)
        trail = np.array(self.trail)
        _put(image, trail[:, 0], trail[:, 1], TRAIL)
        if 0 <= next_gate < len(self.gates):
            _line(image, *self.gates[next_gate], NEXT_GATE, width=2)
        _line(image, here, here + np.array([1.0, -1.0]) * v_world_mps[:2] * self.scale * 0.25, DRONE)
        _disc(image, here, 4, DRONE)
        return image


def _line(image: np.ndarray, a: np.ndarray, b: np.ndarray, color: tuple[int, int, int], *, width: int = 1) -> None:
    steps = int(np.ceil(np.abs(b - a).max())) + 1
    points = a[None, :] + np.linspace(0.0, 1.0, steps)[:, None] * (b - a)[None, :]
    for dc in range(width):
        for dr in range(width):
            _put(image, points[:, 0] + dc, points[:, 1] + dr, color)


def _disc(image: np.ndarray, center: np.ndarray, radius: int, color: tuple[int, int, int]) -> None:
    offsets = np.arange(-radius, radius + 1)
    dc, dr = np.meshgrid(offsets, offsets)
    inside = dc**2 + dr**2 <= radius**2
    _put(image, center[0] + dc[inside], center[1] + dr[inside], color)


def _put(image: np.ndarray, cols: np.ndarray, rows: np.ndarray, color: tuple[int, int, int]) -> None:
    cols = np.rint(np.asarray(cols)).astype(np.int64)
    rows = np.rint(np.asarray(rows)).astype(np.int64)
    keep = (cols >= 0) & (cols < image.shape[1]) & (rows >= 0) & (rows < image.shape[0])
    image[rows[keep], cols[keep]] = color
