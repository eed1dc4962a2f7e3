"""The pilot's view: the gates, the ground grid and the drone, projected from a chase or first-person
camera and drawn as a wireframe into a pygame window (software rendering, in-process).

    view = PilotView(corners_world_m, arena_min_m, arena_max_m, ViewParams(camera="chase"))
    view.show(p_world_m, world_from_body, v_world_mps, next_gate, hud="t 3.2 s  12 m/s")   # one frame
    view.close()

``show`` draws and presents one frame synchronously and returns the seconds it took, so the frame
a pilot sees is the state the last command was computed from, at most one control period old
(benchmarks/pilot_view.py measures frame time and state-to-presented latency). Headless (CI, the
benchmark) it runs with ``SDL_VIDEODRIVER=dummy``: every pixel is still drawn, nothing is shown.

Camera frames follow the body convention (x forward, y left, z up); the screen's u grows to the
right and v downwards. The chase camera sits ``chase_back_m`` behind and ``chase_up_m`` above the
drone along its heading (yaw only, so the horizon stays level); the first-person camera is the
body frame tilted up by ``camera_uptilt_deg``.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from controllers.human.config import ViewParams

SKY = (18, 22, 34)
GRID = (52, 64, 80)
GATE = (200, 200, 210)
NEXT_GATE = (255, 90, 40)
DRONE = (80, 200, 255)
HUD = (230, 230, 230)
NEAR_M = 0.05


def _grid(arena_min_m: np.ndarray, arena_max_m: np.ndarray, spacing_m: float = 2.0) -> np.ndarray:
    """[S, 2, 3] ground lines (z = arena floor) every ``spacing_m`` across the arena."""
    (x0, y0, z0), (x1, y1, _) = arena_min_m, arena_max_m
    lines = [((x, y0, z0), (x, y1, z0)) for x in np.arange(x0, x1 + 1e-9, spacing_m)]
    lines += [((x0, y, z0), (x1, y, z0)) for y in np.arange(y0, y1 + 1e-9, spacing_m)]
    return np.asarray(lines, dtype=np.float64)


def _gate_edges(corners_world_m: np.ndarray) -> np.ndarray:
    """[G, 4, 2, 3]: each gate's four edges."""
    return np.stack((corners_world_m, np.roll(corners_world_m, -1, axis=1)), axis=2)


def _yaw_frame(world_from_body: np.ndarray) -> np.ndarray:
    """world_from_heading: the body's yaw only (x along the body x projected on the ground)."""
    forward = world_from_body[:, 0].copy()
    forward[2] = 0.0
    norm = np.linalg.norm(forward)
    forward = forward / norm if norm > 1e-6 else np.array([1.0, 0.0, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    return np.stack((forward, np.cross(up, forward), up), axis=1)


def _tilt_up(angle_rad: float) -> np.ndarray:
    """body_from_camera for a camera pitched up by ``angle_rad`` (about the body y axis, FLU)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


class PilotView:
    def __init__(self, corners_world_m: np.ndarray, arena_min_m: np.ndarray, arena_max_m: np.ndarray,
                 params: ViewParams | None = None, *, title: str = "drone racing: pilot view",
                 chase_back_m: float = 2.5, chase_up_m: float = 1.0) -> None:
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        import pygame

        self.pygame = pygame
        self.params = params = params or ViewParams()
        if not pygame.display.get_init():
            pygame.display.init()
        if not pygame.font.get_init():
            pygame.font.init()
        self.screen = pygame.display.set_mode((params.width_px, params.height_px))
        pygame.display.set_caption(title)
        self.font = pygame.font.Font(None, 24)
        self.gates = _gate_edges(np.asarray(corners_world_m, dtype=np.float64))
        self.grid = _grid(np.asarray(arena_min_m, dtype=np.float64), np.asarray(arena_max_m, dtype=np.float64))
        self.focal_px = 0.5 * params.width_px / math.tan(math.radians(params.fov_deg) / 2)
        self.centre_px = np.array([params.width_px / 2, params.height_px / 2])
        self.body_from_camera = _tilt_up(math.radians(params.camera_uptilt_deg))
        self.chase_back_m, self.chase_up_m = chase_back_m, chase_up_m
        self.min_period_s = 1.0 / params.max_fps
        self.last_frame_s = -math.inf
        self.frames = 0
        self.closed = False
        self.quit_requested = False
        self._joystick_events = [pygame.JOYAXISMOTION, pygame.JOYBALLMOTION, pygame.JOYHATMOTION, pygame.JOYBUTTONDOWN,
                                 pygame.JOYBUTTONUP, pygame.JOYDEVICEADDED, pygame.JOYDEVICEREMOVED]

    def camera(self, p_world_m: np.ndarray, world_from_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(camera position in the world, world_from_camera)."""
        if self.params.camera == "fpv":
            return p_world_m, world_from_body @ self.body_from_camera
        heading = _yaw_frame(world_from_body)
        position = p_world_m - self.chase_back_m * heading[:, 0] + np.array([0.0, 0.0, self.chase_up_m])
        return position, heading @ _tilt_up(-math.atan2(self.chase_up_m, self.chase_back_m))

    def project(self, segments_world_m: np.ndarray, position: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
        """[S, 2, 3] world segments -> [S', 2, 2] screen segments (clipped at the near plane)."""
        cam = (segments_world_m - position) @ world_from_camera  # [S, 2, 3] in the camera frame
        depth = cam[..., 0]
        keep = (depth > NEAR_M).any(axis=1)
        cam, depth = cam[keep], depth[keep]
        a, b = cam[:, 0], cam[:, 1]
        # move the endpoint behind the near plane onto it
        t = np.clip((NEAR_M - depth[:, 0]) / np.where(depth[:, 1] != depth[:, 0], depth[:, 1] - depth[:, 0], 1.0), 0, 1)
        a = np.where((depth[:, 0] < NEAR_M)[:, None], a + t[:, None] * (b - a), a)
        t = np.clip((NEAR_M - depth[:, 1]) / np.where(depth[:, 0] != depth[:, 1], depth[:, 0] - depth[:, 1], 1.0), 0, 1)
        b = np.where((depth[:, 1] < NEAR_M)[:, None], b + t[:, None] * (a - b), b)
        ends = np.stack((a, b), axis=1)
        u = self.centre_px[0] - self.focal_px * ends[..., 1] / ends[..., 0]
        v = self.centre_px[1] - self.focal_px * ends[..., 2] / ends[..., 0]
        return np.clip(np.stack((u, v), axis=-1), -1e5, 1e5)

    def due(self, now_s: float | None = None) -> bool:
        """Whether a frame is due (max_fps)."""
        now_s = time.perf_counter() if now_s is None else now_s
        return now_s - self.last_frame_s >= self.min_period_s * 0.999

    def show(self, p_world_m: np.ndarray, world_from_body: np.ndarray, v_world_mps: np.ndarray | None = None,
             next_gate: int = -1, hud: str = "") -> float:
        """Draw and present one frame of this state; returns the seconds it took."""
        started = time.perf_counter()
        pygame = self.pygame
        # drain the window's events (a window that is not pumped is reported as hung); joystick events
        # stay queued for the joystick source
        for event in pygame.event.get(exclude=self._joystick_events):
            if event.type == pygame.QUIT:
                self.quit_requested = True
        p_world_m = np.asarray(p_world_m, dtype=np.float64)
        world_from_body = np.asarray(world_from_body, dtype=np.float64)
        position, world_from_camera = self.camera(p_world_m, world_from_body)
        screen = self.screen
        screen.fill(SKY)
        line = pygame.draw.line
        for a, b in self.project(self.grid, position, world_from_camera):
            line(screen, GRID, a, b, 1)
        for k, gate in enumerate(self.gates):
            colour, width = (NEXT_GATE, 3) if k == next_gate else (GATE, 2)
            for a, b in self.project(gate, position, world_from_camera):
                line(screen, colour, a, b, width)
        if self.params.camera == "chase":  # the drone: its two arms and a nose line
            arm = 0.25
            body = np.array([[[arm, arm, 0], [-arm, -arm, 0]], [[arm, -arm, 0], [-arm, arm, 0]], [[0, 0, 0], [0.35, 0, 0]]])
            for a, b in self.project(p_world_m + body @ world_from_body.T, position, world_from_camera):
                line(screen, DRONE, a, b, 3)
        if v_world_mps is not None:
            hud = f"{float(np.linalg.norm(v_world_mps)):5.1f} m/s  {hud}"
        if hud:
            screen.blit(self.font.render(hud, True, HUD), (10, 10))
        pygame.display.flip()
        self.frames += 1
        self.last_frame_s = time.perf_counter()
        return self.last_frame_s - started

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.pygame.display.quit()
