"""The safety supervisor: independent of the controller, it decides when a session stops flying.

    supervisor = Supervisor(SafetyConfig(...), arena_min_m, arena_max_m)
    problems = supervisor.preflight(link_alive=..., battery_v=..., p_world_m=..., first_call_s=..., period_s=...)
    trigger = supervisor.check(now_s, state, last_rx_s=..., consecutive_misses=...)   # each cycle
    supervisor.trip("controller_error", "ValueError: ...", now_s)                       # from the loop
    supervisor.start_watchdog(lambda: loop_alive_s, on_trip)                            # its own thread

Triggers and the deadline each is held to (from its cause to the response being commanded; the
tests check them):

    geofence         outside the arena box less margin_m                 1 cycle after the state shows it
    speed_limit      |v| above max_speed_mps                              1 cycle
    stale_state      no new state for stale_state_s, other messages flowing  stale_state_s + 1 cycle
    link_loss        nothing received for link_timeout_s                  link_timeout_s + 1 cycle
    deadline_misses  max_consecutive_misses deadlines missed in a row     that many cycles
    controller_error the controller raised                                the same cycle
    controller_nan   non-finite command                                   the same cycle
    controller_stall one controller call longer than stall_s              stall_s + 10 ms (watchdog thread)
    low_battery      below land_battery_v for battery_debounce_s          debounce + the battery stream's period
    kill             Ctrl-C, job cancellation, or a kill command          1 cycle (a command file: 5 cycles)
    crash            the race saw a crash (gate frame, floor)             1 cycle

The first trigger wins; its response (hover_land, land, disarm) comes from ``responses``. Pure
Python and numpy: the supervisor knows nothing of controllers, torch or the link's protocol.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

TRIGGERS = ("geofence", "speed_limit", "stale_state", "link_loss", "deadline_misses", "controller_error",
            "controller_nan", "controller_stall", "stick_lost", "low_battery", "kill", "crash")
RESPONSES = ("hover_land", "land", "disarm")
DEFAULT_RESPONSES = {"geofence": "hover_land", "speed_limit": "hover_land", "stale_state": "land", "link_loss": "land",
                     "deadline_misses": "hover_land", "controller_error": "hover_land", "controller_nan": "hover_land",
                     "controller_stall": "hover_land", "stick_lost": "hover_land", "low_battery": "land", "kill": "disarm", "crash": "disarm"}


@dataclass(frozen=True)
class SafetyConfig:
    max_speed_mps: float = 30.0
    geofence_margin_m: float = 0.5
    min_battery_v: float = 14.0
    """Pre-flight: the pack must read at least this."""
    land_battery_v: float = 13.2
    """In flight: below this for battery_debounce_s, land."""
    battery_debounce_s: float = 0.3
    stale_state_s: float = 0.1
    link_timeout_s: float = 0.25
    max_consecutive_misses: int = 10
    stall_s: float = 0.1
    hover_s: float = 1.0
    """hover_land: hold this long, then land."""
    max_first_call_s: float | None = None
    """Pre-flight: the controller's first call after warm-up may take this long (None: half a period)."""
    responses: dict[str, str] = field(default_factory=dict)

    def response(self, trigger: str) -> str:
        return self.responses.get(trigger, DEFAULT_RESPONSES[trigger])


@dataclass(frozen=True)
class Trigger:
    reason: str
    detail: str
    t_monotonic_s: float
    response: str

    def as_dict(self, started_s: float) -> dict:
        return {"reason": self.reason, "detail": self.detail, "response": self.response,
                "t_s": self.t_monotonic_s - started_s, "t_monotonic_s": self.t_monotonic_s}


class Supervisor:
    def __init__(self, config: SafetyConfig, arena_min_m: np.ndarray, arena_max_m: np.ndarray) -> None:
        self.config = config
        margin = config.geofence_margin_m
        self.fence_min_m = np.asarray(arena_min_m, dtype=float) + margin
        self.fence_max_m = np.asarray(arena_max_m, dtype=float) - margin
        self.fence_min_m[2] = -math.inf  # the floor is the race's crash check, and where a drone lands
        self.tripped: Trigger | None = None
        self._lock = threading.Lock()
        self._low_battery_since: float | None = None
        self._watchdog: threading.Thread | None = None
        self._stop = threading.Event()

    # -- before the flight ----------------------------------------------------------------------------

    def preflight(self, *, link_alive: bool, battery_v: float, p_world_m: np.ndarray, first_call_s: float,
                  period_s: float) -> list[str]:
        """Every failed pre-flight check (empty: fly). ``first_call_s``: the controller's calls after
        warm-up (the session passes the median of its first five on the measured state), which must
        fit in half a period (a compiled policy compiles in warm-up, not in the first cycle)."""
        problems = []
        if not link_alive:
            problems.append("link: no heartbeat and state from the vehicle")
        if not battery_v >= self.config.min_battery_v:
            problems.append(f"battery: {battery_v:.2f} V below the minimum {self.config.min_battery_v:.2f} V")
        if not self.inside(p_world_m):
            problems.append(f"position {np.round(p_world_m, 2).tolist()} is outside the geofence "
                            f"{self.fence_min_m.round(2).tolist()} .. {self.fence_max_m.round(2).tolist()}")
        limit_s = period_s / 2 if self.config.max_first_call_s is None else self.config.max_first_call_s
        if not first_call_s <= limit_s:
            problems.append(f"controller: its calls after warm-up take {first_call_s * 1e3:.1f} ms, "
                            f"more than {limit_s * 1e3:.1f} ms (half the period unless safety.max_first_call_s)")
        return problems

    def inside(self, p_world_m: np.ndarray) -> bool:
        p = np.asarray(p_world_m, dtype=float)
        return bool(np.isfinite(p).all() and (p >= self.fence_min_m).all() and (p <= self.fence_max_m).all())

    # -- in flight ------------------------------------------------------------------------------------

    def trip(self, reason: str, detail: str, now_s: float | None = None) -> Trigger:
        """Record a trigger (the first one wins and stays); returns the one in force."""
        with self._lock:
            if self.tripped is None:
                self.tripped = Trigger(reason, detail, time.monotonic() if now_s is None else now_s,
                                       self.config.response(reason))
            return self.tripped

    def check(self, now_s: float, *, p_world_m: np.ndarray, v_world_mps: np.ndarray, state_rx_s: float,
              last_rx_s: float, battery_v: float, consecutive_misses: int) -> Trigger | None:
        """The per-cycle checks on the measured state; returns the trigger in force, if any."""
        c = self.config
        silent_s = now_s - last_rx_s
        if silent_s > c.link_timeout_s:
            return self.trip("link_loss", f"nothing received for {silent_s * 1e3:.0f} ms", now_s)
        if now_s - state_rx_s > c.stale_state_s and silent_s <= c.stale_state_s:  # the link talks, the state is old
            return self.trip("stale_state", f"no new state for {(now_s - state_rx_s) * 1e3:.0f} ms", now_s)
        if not self.inside(p_world_m):
            return self.trip("geofence", f"at {np.round(p_world_m, 2).tolist()}", now_s)
        speed = float(np.linalg.norm(v_world_mps))
        if speed > c.max_speed_mps:
            return self.trip("speed_limit", f"{speed:.1f} m/s above {c.max_speed_mps:g} m/s", now_s)
        if consecutive_misses >= c.max_consecutive_misses:
            return self.trip("deadline_misses", f"{consecutive_misses} deadlines missed in a row", now_s)
        if battery_v < c.land_battery_v:
            self._low_battery_since = now_s if self._low_battery_since is None else self._low_battery_since
            if now_s - self._low_battery_since >= c.battery_debounce_s:
                return self.trip("low_battery", f"{battery_v:.2f} V below {c.land_battery_v:g} V", now_s)
        else:
            self._low_battery_since = None
        return self.tripped

    def check_command(self, command: np.ndarray, now_s: float) -> Trigger | None:
        if not np.isfinite(command).all():
            return self.trip("controller_nan", f"command {np.asarray(command).tolist()}", now_s)
        return self.tripped

    # -- the watchdog ---------------------------------------------------------------------------------

    def start_watchdog(self, busy_since: Callable[[], float | None], on_trip: Callable[[Trigger], None],
                       *, poll_s: float = 0.01) -> None:
        """A thread that trips ``controller_stall`` when the controller's current call (``busy_since``:
        when it began, None between calls) has lasted longer than stall_s, and calls ``on_trip`` (which
        commands the response) from that thread: the loop itself is stuck in the call."""
        def watch() -> None:
            while not self._stop.wait(poll_s):
                began = busy_since()
                if began is not None and self.tripped is None and time.monotonic() - began > self.config.stall_s:
                    trigger = self.trip("controller_stall", f"a controller call running for more than "
                                                            f"{self.config.stall_s * 1e3:.0f} ms")
                    on_trip(trigger)
                    return

        self._watchdog = threading.Thread(target=watch, name="flight-watchdog", daemon=True)
        self._watchdog.start()

    def stop_watchdog(self) -> None:
        self._stop.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=1.0)
