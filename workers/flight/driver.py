"""Drone drivers behind one protocol; the MAVLink one (PX4 / ArduPilot offboard body rates + thrust).

    driver = MavlinkDriver("udpin:0.0.0.0:14540", autopilot="px4", collective_max_mps2=...)
    driver.wait_heartbeat(timeout_s=10)
    state = driver.poll()                          # drain the link: the latest VehicleState (ENU/FLU)
    driver.send_rates(collective_mps2, omega_flu)  # SET_ATTITUDE_TARGET (rates FRD, thrust 0..1)
    driver.start_offboard(...)                     # setpoints flowing, OFFBOARD acknowledged, armed
    driver.set_mode("hold" | "land"); driver.disarm()

State comes from ODOMETRY, or LOCAL_POSITION_NED + ATTITUDE_QUATERNION; battery from
BATTERY_STATUS or SYS_STATUS; frames are converted here, once (workers.flight.frames). The state's
timestamp (ODOMETRY.time_usec, LOCAL_POSITION_NED.time_boot_ms) is mapped to our clock
(VehicleClock), so the supervisor sees how old the state is, not only when it arrived. Heartbeats
go out at 1 Hz and TIMESYNC requests at 10 Hz (their round trip is the link latency). The
``virtual`` driver is this one, connected to a virtual drone process (workers.flight.virtual_drone).
Sends are locked: the supervisor's watchdog thread may command a failsafe while the loop is stuck.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from sim.errors import LinkLostError
from workers.flight import frames
from workers.flight.mavlink_io import (
    ATTITUDE_IGNORE,
    FORCE_DISARM_MAGIC,
    GCS_SYSTEM_ID,
    OFFBOARD_COMPONENT_ID,
    mavlink,
    mode_name,
    mode_params,
    open_connection,
)

UNKNOWN_CELL_MV = 65535


@dataclass
class VehicleState:
    """The latest measured state, platform frames (world ENU, body FLU, quaternion xyzw)."""

    p_world_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    v_world_mps: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    q_world_from_body_xyzw: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    omega_body_radps: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    battery_voltage_v: float = math.nan
    battery_current_a: float = math.nan
    armed: bool = False
    mode: str = ""
    state_rx_s: float = -math.inf
    """When the last state message arrived (monotonic seconds)."""
    battery_rx_s: float = -math.inf
    state_time_s: float = -math.inf
    """When the vehicle measured that state, on our clock (monotonic seconds): its timestamp mapped
    through the least-delayed message seen (VehicleClock); its arrival where the vehicle gives none.
    ``now - state_time_s`` is the state's age, which a delayed link makes large and arrival times hide."""

    @property
    def complete(self) -> bool:
        return bool(np.isfinite(self.p_world_m).all() and np.isfinite(self.v_world_mps).all()
                    and np.isfinite(self.omega_body_radps).all())

    def copy(self) -> VehicleState:
        return VehicleState(self.p_world_m.copy(), self.v_world_mps.copy(), self.q_world_from_body_xyzw.copy(),
                            self.omega_body_radps.copy(), self.battery_voltage_v, self.battery_current_a, self.armed,
                            self.mode, self.state_rx_s, self.battery_rx_s, self.state_time_s)


class VehicleClock:
    """The vehicle's timestamps (time since its boot) on our monotonic clock.

    The offset is the least (arrival - timestamp) seen: the least-delayed message is taken as
    delayed by nothing, so a message's age is how much later it came than the best one did (a
    constant delay present from the first message on is not seen; a spike is). The offset may grow
    by ``drift_per_s`` a second (clocks drift: 100 ppm is ten times a crystal's), and starts again
    when the vehicle's clock goes back (a reboot).
    """

    def __init__(self, drift_per_s: float = 1e-4) -> None:
        self.drift_per_s = drift_per_s
        self.offset_s = math.inf
        self._last_vehicle_s = -math.inf
        self._last_rx_s = -math.inf

    def to_local(self, vehicle_s: float, rx_s: float) -> float:
        """When a message stamped ``vehicle_s`` (vehicle seconds) that arrived at ``rx_s`` was sent, on our clock."""
        if vehicle_s <= 0:  # not stamped
            return rx_s
        if vehicle_s < self._last_vehicle_s - 1.0:  # the vehicle rebooted
            self.offset_s = math.inf
        if math.isfinite(self.offset_s):
            self.offset_s += self.drift_per_s * max(0.0, rx_s - self._last_rx_s)
        self.offset_s = min(self.offset_s, rx_s - vehicle_s)
        self._last_vehicle_s, self._last_rx_s = vehicle_s, rx_s
        return vehicle_s + self.offset_s


class Driver(Protocol):
    """What the flight loop needs from a vehicle link."""

    state: VehicleState
    last_rx_s: float
    latency_s: float

    def poll(self) -> VehicleState: ...
    def send_rates(self, collective_mps2: float, omega_body_flu_radps: np.ndarray) -> None: ...
    def start_offboard(self, hover_collective_mps2: float, *, stream_s: float, timeout_s: float) -> None: ...
    def set_mode(self, mode: str, *, wait: bool = True) -> bool: ...
    def disarm(self, *, force: bool = True, wait: bool = True) -> bool: ...
    def close(self) -> None: ...


class CommandFailed(LinkLostError):
    """A COMMAND_LONG was refused or never acknowledged."""


class MavlinkDriver:
    """Offboard control of a PX4 or ArduPilot vehicle (or the virtual drone) over pymavlink."""

    def __init__(self, connection: str, *, autopilot: str = "px4", collective_max_mps2: float,
                 hover_thrust: float | None = None, ack_timeout_s: float = 1.0, retries: int = 3) -> None:
        self.conn = open_connection(connection, source_system=GCS_SYSTEM_ID, source_component=OFFBOARD_COMPONENT_ID)
        self.autopilot = autopilot
        self.collective_max_mps2 = collective_max_mps2
        self.hover_thrust = hover_thrust
        """Normalised thrust that hovers (PX4's MPC_THR_HOVER); None: thrust = collective / collective max."""
        self.ack_timeout_s, self.retries = ack_timeout_s, retries
        self.state = VehicleState()
        self.last_rx_s = -math.inf
        self.last_heartbeat_rx_s = -math.inf
        self.latency_s = math.nan
        """Half the last TIMESYNC round trip."""
        self.acks: dict[int, tuple[int, float]] = {}  # command -> (result, when)
        self.texts: list[str] = []
        self.target_system, self.target_component = 1, 1
        self._lock = threading.Lock()
        self._next_heartbeat_s = 0.0
        self._next_timesync_s = 0.0
        self._have_odometry_s = -math.inf
        self.clock = VehicleClock()

    # -- receiving ------------------------------------------------------------------------------------

    def poll(self) -> VehicleState:
        """Read every message waiting, update the state; send our heartbeat and TIMESYNC when due."""
        now = time.monotonic()
        while True:
            msg = self.conn.recv_msg()
            if msg is None:
                break
            self._handle(msg, time.monotonic())
        self._periodic(now)
        return self.state

    def _handle(self, msg: object, now: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        if msg.get_srcSystem() == GCS_SYSTEM_ID:
            return  # another ground station's traffic
        self.last_rx_s = now
        s = self.state
        if kind == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS:
                return
            self.last_heartbeat_rx_s = now
            self.target_system, self.target_component = msg.get_srcSystem(), msg.get_srcComponent()
            s.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            s.mode = mode_name(self.autopilot, msg.custom_mode)
        elif kind == "ODOMETRY":
            self._have_odometry_s = now
            q_ned = frames.wxyz_to_xyzw(msg.q)
            v = np.array([msg.vx, msg.vy, msg.vz])
            if msg.child_frame_id in (mavlink.MAV_FRAME_BODY_FRD, mavlink.MAV_FRAME_BODY_NED):
                v = frames.rotate_xyzw(q_ned, v)  # twist in the body frame (PX4) -> NED
            s.p_world_m = frames.ned_to_enu([msg.x, msg.y, msg.z])
            s.v_world_mps = frames.ned_to_enu(v)
            s.q_world_from_body_xyzw = frames.q_enu_flu_from_ned_frd(q_ned)
            s.omega_body_radps = frames.frd_to_flu([msg.rollspeed, msg.pitchspeed, msg.yawspeed])
            s.state_rx_s = now
            s.state_time_s = self.clock.to_local(msg.time_usec / 1e6, now)
        elif kind == "LOCAL_POSITION_NED" and now - self._have_odometry_s > 0.2:
            s.p_world_m = frames.ned_to_enu([msg.x, msg.y, msg.z])
            s.v_world_mps = frames.ned_to_enu([msg.vx, msg.vy, msg.vz])
            s.state_rx_s = now
            s.state_time_s = self.clock.to_local(msg.time_boot_ms / 1e3, now)
        elif kind == "ATTITUDE_QUATERNION" and now - self._have_odometry_s > 0.2:
            s.q_world_from_body_xyzw = frames.q_enu_flu_from_ned_frd(frames.wxyz_to_xyzw([msg.q1, msg.q2, msg.q3, msg.q4]))
            s.omega_body_radps = frames.frd_to_flu([msg.rollspeed, msg.pitchspeed, msg.yawspeed])
        elif kind == "BATTERY_STATUS":
            cells = [c for c in msg.voltages if c != UNKNOWN_CELL_MV]
            if cells:
                s.battery_voltage_v = sum(cells) / 1000.0
                s.battery_current_a = msg.current_battery / 100.0 if msg.current_battery >= 0 else math.nan
                s.battery_rx_s = now
        elif kind == "SYS_STATUS" and now - s.battery_rx_s > 1.0 and msg.voltage_battery not in (0, UNKNOWN_CELL_MV):
            s.battery_voltage_v = msg.voltage_battery / 1000.0
            s.battery_current_a = msg.current_battery / 100.0 if msg.current_battery >= 0 else math.nan
        elif kind == "COMMAND_ACK":
            self.acks[msg.command] = (msg.result, now)
        elif kind == "TIMESYNC" and msg.tc1 != 0:
            round_trip_s = (time.monotonic_ns() - msg.ts1) / 1e9
            if 0 <= round_trip_s < 10:
                self.latency_s = round_trip_s / 2
        elif kind == "STATUSTEXT":
            self.texts.append(msg.text)

    def _periodic(self, now: float) -> None:
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + 1.0
            with self._lock:
                self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE)
        if now >= self._next_timesync_s:
            self._next_timesync_s = now + 0.1
            with self._lock:
                self.conn.mav.timesync_send(0, time.monotonic_ns())

    STREAMS_HZ = {"ODOMETRY": 100.0, "ATTITUDE_QUATERNION": 100.0, "LOCAL_POSITION_NED": 100.0, "BATTERY_STATUS": 10.0}
    """What the driver asks the vehicle to stream once it is seen (MAV_CMD_SET_MESSAGE_INTERVAL, not
    waited for: PX4's onboard link streams most of them already, ArduPilot needs asking)."""

    def request_streams(self) -> None:
        for name, hz in self.STREAMS_HZ.items():
            self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, getattr(mavlink, f"MAVLINK_MSG_ID_{name}"), 1e6 / hz,
                         wait=False)

    def wait_heartbeat(self, timeout_s: float) -> None:
        """Until the vehicle's heartbeat and a complete state arrive; LinkLostError after ``timeout_s``."""
        end = time.monotonic() + timeout_s
        requested = False
        while time.monotonic() < end:
            self.poll()
            if self.last_heartbeat_rx_s > -math.inf and not requested:
                self.request_streams()
                requested = True
            if self.last_heartbeat_rx_s > -math.inf and self.state.complete:
                # and a battery reading (1 s more at most: without one the pre-flight check says so)
                battery_end = time.monotonic() + 1.0
                while math.isnan(self.state.battery_voltage_v) and time.monotonic() < battery_end:
                    time.sleep(0.01)
                    self.poll()
                return
            time.sleep(0.01)
        raise LinkLostError(f"no heartbeat and state from the vehicle within {timeout_s:g} s on {self.conn.address}")

    # -- sending --------------------------------------------------------------------------------------

    def thrust(self, collective_mps2: float) -> float:
        if self.hover_thrust is not None:
            return float(np.clip(collective_mps2 / 9.81 * self.hover_thrust, 0.0, 1.0))
        return float(np.clip(collective_mps2 / self.collective_max_mps2, 0.0, 1.0))

    def send_rates(self, collective_mps2: float, omega_body_flu_radps: np.ndarray) -> None:
        """SET_ATTITUDE_TARGET: body rates (FRD) and normalised thrust, the attitude ignored."""
        p, q, r = frames.flu_to_frd(omega_body_flu_radps)
        with self._lock:
            self.conn.mav.set_attitude_target_send(int(time.monotonic() * 1000) & 0xFFFFFFFF, self.target_system,
                                                   self.target_component, ATTITUDE_IGNORE, [1.0, 0.0, 0.0, 0.0],
                                                   float(p), float(q), float(r), self.thrust(collective_mps2))

    def command(self, command: int, *params: float, wait: bool = True,
                keep_alive: Callable[[], None] | None = None) -> int | None:
        """COMMAND_LONG, resent up to ``retries`` times until its COMMAND_ACK; returns the result
        (None when not waiting). Raises CommandFailed when no acknowledgement comes. ``keep_alive``
        is called every 20 ms while the acknowledgement is awaited (the offboard sequence's setpoint
        stream: a vehicle in OFFBOARD leaves it when setpoints stop for COM_OF_LOSS_T, 0.5 s here,
        and a lost acknowledgement waits ``ack_timeout_s``, 1 s)."""
        padded = [float(p) for p in params] + [0.0] * (7 - len(params))
        for confirmation in range(self.retries if wait else 1):
            sent = time.monotonic()
            with self._lock:
                self.conn.mav.command_long_send(self.target_system, self.target_component, command, confirmation, *padded)
            if not wait:
                return None
            kept = sent
            while time.monotonic() - sent < self.ack_timeout_s:
                self.poll()
                ack = self.acks.get(command)
                if ack is not None and ack[1] >= sent:
                    return ack[0]
                if keep_alive is not None and time.monotonic() - kept >= 0.02:
                    keep_alive()
                    kept = time.monotonic()
                time.sleep(0.005)
        raise CommandFailed(f"command {command} got no COMMAND_ACK in {self.retries} x {self.ack_timeout_s:g} s")

    def set_mode(self, mode: str, *, wait: bool = True, keep_alive: Callable[[], None] | None = None) -> bool:
        result = self.command(mavlink.MAV_CMD_DO_SET_MODE, *mode_params(self.autopilot, mode), wait=wait,
                              keep_alive=keep_alive)
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self.state.mode = mode  # the next heartbeat (1 Hz) confirms it
        return result == mavlink.MAV_RESULT_ACCEPTED

    def arm(self, *, keep_alive: Callable[[], None] | None = None) -> bool:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, keep_alive=keep_alive) == mavlink.MAV_RESULT_ACCEPTED

    def disarm(self, *, force: bool = True, wait: bool = True) -> bool:
        result = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_DISARM_MAGIC if force else 0, wait=wait)
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self.state.armed = False
        return result == mavlink.MAV_RESULT_ACCEPTED

    def start_offboard(self, hover_collective_mps2: float, *, stream_s: float = 0.5, timeout_s: float = 5.0) -> None:
        """Stream hover setpoints for ``stream_s`` (PX4 enters OFFBOARD only on a flowing stream), then
        OFFBOARD and ARM, each acknowledged; then wait until the heartbeat says armed in offboard."""
        def stream(seconds: float) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                self.poll()
                self.send_rates(hover_collective_mps2, np.zeros(3))
                time.sleep(0.02)

        def hover() -> None:
            self.send_rates(hover_collective_mps2, np.zeros(3))

        stream(stream_s)
        # the stream goes on while each acknowledgement is awaited (a lost one waits ack_timeout_s)
        for what, ok in (("OFFBOARD", lambda: self.set_mode("offboard", keep_alive=hover)),
                         ("ARM", lambda: self.arm(keep_alive=hover))):
            hover()
            if not ok():
                raise CommandFailed(f"the vehicle refused {what} ({'; '.join(self.texts[-3:]) or 'no reason given'})")
            stream(0.05)
        end = time.monotonic() + timeout_s
        while not (self.state.armed and self.state.mode == "offboard"):
            if time.monotonic() > end:
                raise CommandFailed(f"the heartbeat never showed armed in offboard (mode {self.state.mode!r}, "
                                    f"armed {self.state.armed}) within {timeout_s:g} s")
            stream(0.02)

    def close(self) -> None:
        self.conn.close()
