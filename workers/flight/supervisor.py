"""The safety supervisor: independent of the controller, it decides when a session stops flying.

    supervisor = Supervisor(SafetyConfig(...), arena_min_m, arena_max_m)
    problems = supervisor.preflight(link_alive=..., battery_v=..., p_world_m=..., first_call_s=..., period_s=...)
    trigger = supervisor.check(now_s, p_world_m=..., v_world_mps=..., state_rx_s=..., state_time_s=...,
                               last_rx_s=..., battery_v=..., consecutive_misses=..., omega_body_radps=...,
                               rates_cmd_radps=...)
    supervisor.trip("controller_error", "ValueError: ...", now_s)                       # from the loop
    supervisor.start_watchdog(lambda: loop_alive_s, on_trip)                            # its own thread

Triggers and the deadline each is held to (from its cause to the response being commanded; the
tests check them):

    geofence         outside the arena box less margin_m                 1 cycle after the state shows it
    speed_limit      |v| above max_speed_mps                              1 cycle
    stale_state      no new state for stale_state_s, other messages       stale_state_s + 1 cycle (other
                     flowing; or a state that arrived more than           messages at least every
                     stale_state_s after the vehicle measured it          stale_state_s / 2);
                                                                          a delay spike of d: d + 1 cycle
    link_loss        nothing received for link_timeout_s                  link_timeout_s + 1 cycle
    deadline_misses  max_consecutive_misses deadlines missed in a row     that many cycles
    loss_of_control  a body rate off its command by max_rate_error_radps  rate_error_s + 1 cycle after the
                     for rate_error_s (a motor failure, a tumble)         error first shows
    controller_error the controller raised                                the same cycle
    controller_nan   non-finite command                                   the same cycle
    controller_stall one controller call longer than stall_s              stall_s + 10 ms (watchdog thread)
    stick_lost       a human pilot's sticks cannot be known               the same cycle
    low_battery      below land_battery_v for battery_debounce_s          debounce + the battery stream's period
    kill             Ctrl-C, job cancellation, or a kill command          1 cycle (a command file: 5 cycles)
    crash            the race saw a crash (gate frame, floor)             1 cycle

A state's delay comes from the vehicle's own timestamps (workers.flight.driver.VehicleClock), not
from when it arrived: a link that delays every message (a radio's buffer, a congested Wi-Fi; the
virtual drone's delay_spike) delivers states regularly that are old, which arrival times hide. The
delay is measured when the loop reads the state, so it includes up to one loop period spent in the
socket: keep stale_state_s above three periods. "Other messages flowing" means one read more than
stale_state_s / 2 after the last state: a message sent just before the link went quiet (a drop, a
spike) is read in the poll after the last state's, a period later, and is no sign of a link that
talks without states (pre-flight refuses a stale_state_s under three periods, so that half of it
is a period and a half: the next poll and its jitter). With the other streams slower than
stale_state_s / 2 (a 1 Hz heartbeat alone) missing states trip link_loss instead, at
link_timeout_s after the last message, and a link that goes quiet 50-100 ms after a state reads as
stale_state. While everything is
silent the trigger is link_loss, at link_timeout_s: a delay spike of d between stale_state_s and
link_timeout_s is first d of silence, then states d old, stale_state when the first late one is
read (d + 1 cycle); a longer one is link_loss.

loss_of_control is the racing form of PX4's failure detector: an attitude limit (FD_FAIL_R/P) or
an altitude-loss limit would trip on every split-S, so the supervisor asks whether the vehicle
still does what it is told, like Betaflight's crash detection (its gyro-error threshold is
400 deg/s = 7 rad/s): a body rate off the one commanded the cycle before by more than
max_rate_error_radps (7 rad/s), on any axis, for rate_error_s (0.2 s) in a row. In flight the
error of a rate step lasts only the rate loop's and motors' response (the kept PPO policy's
bang-bang commands: above 7 rad/s for 60 ms at most on split_s; the baseline pilot never), while a
failed motor keeps it above for good: on race_4s at hover the error passes 7 rad/s about 0.1 s
after the motor stops, so the trigger comes about 0.3 s after, while the vehicle has fallen
0.3 m (the floor would have been a crash 0.6 s after, from 1.5 m; from higher up a tumbling
vehicle may leave the geofence at speed first). Its response is disarm: a quadrotor that lost a
motor can neither hold nor land, so its motors are cut and it drops into the net (PX4's flight
termination); ``responses: {loss_of_control: ...}`` changes that.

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

TRIGGERS = ("geofence", "speed_limit", "stale_state", "link_loss", "deadline_misses", "loss_of_control", "controller_error",
            "controller_nan", "controller_stall", "stick_lost", "low_battery", "kill", "crash")
RESPONSES = ("hover_land", "land", "disarm")
DEFAULT_RESPONSES = {"geofence": "hover_land", "speed_limit": "hover_land", "stale_state": "land", "link_loss": "land",
                     "deadline_misses": "hover_land", "loss_of_control": "disarm", "controller_error": "hover_land", "controller_nan": "hover_land",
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
    max_consecutive_misses: int = 25  # as a flight spec's default (platform.spec)
    max_rate_error_radps: float = 7.0
    """loss_of_control: a measured body rate this far from the commanded one (any axis) ..."""
    rate_error_s: float = 0.2
    """... for this long in a row."""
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
        self._rate_error_since: float | None = None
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
        if not self.config.stale_state_s >= 3 * period_s:
            problems.append(f"safety.stale_state_s: {self.config.stale_state_s * 1e3:.0f} ms is under three loop periods "
                            f"({3 * period_s * 1e3:.0f} ms): a message read a poll late would read as a link without states")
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
              state_time_s: float, last_rx_s: float, battery_v: float, consecutive_misses: int,
              omega_body_radps: np.ndarray | None = None, rates_cmd_radps: np.ndarray | None = None) -> Trigger | None:
        """The per-cycle checks on the measured state; returns the trigger in force, if any.
        ``state_rx_s``: when the last state arrived, ``state_time_s``: when the vehicle measured it
        (our clock; driver.VehicleClock), ``last_rx_s``: when anything last arrived; ``rates_cmd_radps``: the body rates the vehicle was last commanded (None: not checked)."""
        c = self.config
        silent_s = now_s - last_rx_s
        if silent_s > c.link_timeout_s:
            return self.trip("link_loss", f"nothing received for {silent_s * 1e3:.0f} ms", now_s)
        # the link talks, no new state: a message read over stale_state_s / 2 after the last state (not
        # one sent just before the link went quiet and read in the next poll: that is link_loss)
        if now_s - state_rx_s > c.stale_state_s and last_rx_s - state_rx_s > c.stale_state_s / 2:
            return self.trip("stale_state", f"no new state for {(now_s - state_rx_s) * 1e3:.0f} ms", now_s)
        if state_rx_s - state_time_s > c.stale_state_s:  # a new state, but an old one: the link delays
            return self.trip("stale_state", f"the state arrived {(state_rx_s - state_time_s) * 1e3:.0f} ms old", now_s)
        if not self.inside(p_world_m):
            return self.trip("geofence", f"at {np.round(p_world_m, 2).tolist()}", now_s)
        speed = float(np.linalg.norm(v_world_mps))
        if speed > c.max_speed_mps:
            return self.trip("speed_limit", f"{speed:.1f} m/s above {c.max_speed_mps:g} m/s", now_s)
        if consecutive_misses >= c.max_consecutive_misses:
            return self.trip("deadline_misses", f"{consecutive_misses} deadlines missed in a row", now_s)
        if rates_cmd_radps is not None and omega_body_radps is not None:
            error = np.abs(np.asarray(rates_cmd_radps, dtype=float) - np.asarray(omega_body_radps, dtype=float))
            if not np.isfinite(error).all() or error.max() > c.max_rate_error_radps:
                self._rate_error_since = now_s if self._rate_error_since is None else self._rate_error_since
                if now_s - self._rate_error_since >= c.rate_error_s:
                    return self.trip("loss_of_control", f"body rates {np.round(omega_body_radps, 1).tolist()} rad/s "
                                                        f"against {np.round(rates_cmd_radps, 1).tolist()} commanded, "
                                                        f"for {(now_s - self._rate_error_since) * 1e3:.0f} ms", now_s)
            else:
                self._rate_error_since = None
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
