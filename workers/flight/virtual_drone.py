"""The virtual drone: the batched simulator (one env) as a MAVLink vehicle in its own process.

    python -m workers.flight.virtual_drone --connection udpout:127.0.0.1:14540 [--track split_s]
        [--drone race_4s] [--model nominal|realistic] [--faults '[{"kind": "link_drop", "at_s": 2}]']
        [--events events.jsonl]

It behaves like PX4 SITL: it sends to the offboard port (``udpout``, PX4's 14540) or listens
(``udpin``), runs the physics in real time at ``--rate-hz`` and speaks the MAVLink subset of the
flight stack (workers.flight.driver), so a pymavlink or MAVProxy session sees it too:

    out  HEARTBEAT 1 Hz; ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ODOMETRY --state-hz (100);
         BATTERY_STATUS 10 Hz; SYS_STATUS 2 Hz; COMMAND_ACK; TIMESYNC replies; STATUSTEXT
    in   HEARTBEAT; SET_ATTITUDE_TARGET (body rates FRD + normalised thrust); TIMESYNC;
         COMMAND_LONG: ARM_DISARM, DO_SET_MODE (PX4 OFFBOARD, AUTO.LOITER, AUTO.LAND),
         SET_MESSAGE_INTERVAL, USER_1 (inject a fault: param1 its index in FAULT_KINDS,
         param2 duration_s, param3 magnitude)

Physics: AOT-compiled when cached (``--compile auto``): 0.03 ms a step. Eager, the nominal model
takes 1-5 ms a step and the realistic one about 17 ms on the 2-core machine, too slow for real time
at 100 Hz (the events file then says ``behind_real_time``): build the AOT package once with
``--compile aot`` (minutes for the realistic model), then every later start finds it cached.

Before it is armed the drone is held at the track's race start (a hover, as the simulator starts
races). OFFBOARD needs a setpoint stream already flowing; when setpoints stop for longer than
``--offboard-loss-s`` it lands by itself (PX4's COM_OF_LOSS_T). HOLD and LAND fly an internal
position controller; a landed drone disarms. Faults: workers.flight.faults. Imports sim only.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch

from sim.compiled import aot_package, compile_step
from sim.config import RacingConfig
from sim.env import RacingEnv
from sim.quadrotor import GRAVITY_MPS2, hover_state, rotation_matrix
from workers.flight import frames
from workers.flight.connection import parse_connection
from workers.flight.faults import FAULT_KINDS, ActiveFaults, Fault, parse_faults
from workers.flight.mavlink_io import (
    CMD_INJECT_FAULT,
    FORCE_DISARM_MAGIC,
    PX4_AUTO_SUB,
    PX4_MAIN,
    VEHICLE_COMPONENT_ID,
    VEHICLE_SYSTEM_ID,
    mavlink,
    open_connection,
    px4_custom_mode,
)
from workers.flight.realtime import set_realtime

DEFAULT_INTERVALS_S = {"HEARTBEAT": 1.0, "ATTITUDE_QUATERNION": 0.01, "LOCAL_POSITION_NED": 0.01, "ODOMETRY": 0.01,
                       "BATTERY_STATUS": 0.1, "SYS_STATUS": 0.5}
MODES = {"hold": px4_custom_mode(PX4_MAIN["auto"], PX4_AUTO_SUB["loiter"]),
         "land": px4_custom_mode(PX4_MAIN["auto"], PX4_AUTO_SUB["land"]),
         "offboard": px4_custom_mode(PX4_MAIN["offboard"])}
NOMINAL_CELL_V = 4.0  # the nominal model has no battery: its pack reads cells x 4.0 V (less a weak_battery fault)


class LossyLink:
    """What the fault schedule does to the link: a file-like object pymavlink's encoder writes to."""

    def __init__(self, conn: object, faults: ActiveFaults, rng: random.Random) -> None:
        self.conn, self.faults, self.rng = conn, faults, rng
        self.queue: collections.deque[tuple[float, bytes]] = collections.deque()

    def write(self, buf: bytes) -> None:
        now = time.monotonic()
        if self.faults.link_down(now) or self.rng.random() < self.faults.loss_probability(now):
            return
        self.queue.append((now + self.faults.delay_s(now), bytes(buf)))
        self.release(now)

    def release(self, now: float) -> None:
        while self.queue and self.queue[0][0] <= now:
            self.conn.write(self.queue.popleft()[1])

    def drops_incoming(self, now: float) -> bool:
        return self.faults.link_down(now) or self.rng.random() < self.faults.loss_probability(now)


class VirtualDrone:
    def __init__(self, args: argparse.Namespace) -> None:
        torch.set_num_threads(1)
        config = RacingConfig.model_validate({
            "track": args.track, "drone": args.drone, "model": args.model,
            "physics": {"control_hz": args.rate_hz, "delay_s": args.delay_s, "substeps": args.substeps}})
        env = RacingEnv(config, num_envs=1, seed=args.seed)
        env.reset(seed=args.seed)
        self.model, self.env = env.model, env
        self.params, self.state = env.params, env.state
        self.dt_s = env.control_dt_s
        self.physics, self.compiled = self._physics(config, args.compile)
        self.collective_max_mps2 = float(self.params.collective_max_mps2[0])
        self.rate_limit_radps = self.params.rate_limit_radps[0].numpy().astype(float)
        self.cells = env.drone.realistic.battery.cells if env.drone.realistic is not None else 4
        self.faults = ActiveFaults(parse_faults(args.faults))
        self.conn = open_connection(args.connection, source_system=VEHICLE_SYSTEM_ID, source_component=VEHICLE_COMPONENT_ID)
        self.link = LossyLink(self.conn, self.faults, random.Random(args.seed))
        self.conn.mav.file = self.link  # every message we send goes through the faults
        self.events_path = Path(args.events) if args.events else None
        self.offboard_loss_s, self.land_speed_mps = args.offboard_loss_s, args.land_speed_mps
        self.intervals = dict(DEFAULT_INTERVALS_S)
        self.intervals.update({k: 1.0 / args.state_hz for k in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ODOMETRY")})
        self.armed, self.mode, self.started = False, "hold", False
        self.setpoint = np.array([GRAVITY_MPS2, 0.0, 0.0, 0.0])  # collective m/s^2, body rates FLU rad/s
        self.setpoint_s = -math.inf
        self.hold_p = self.state.p_world_m[0].numpy().astype(float)
        self.boot_s = time.monotonic()
        self.parent_pid = args.parent_pid
        self._ned: tuple | None = None
        self.behind_logged_s = -math.inf

    def _physics(self, config: RacingConfig, compile_mode: str) -> tuple[object, str]:
        """The physics step: AOT-compiled (0.03 ms a step; the first build ~80 s, then cached on disk),
        or eager (1-5 ms a step with 4 substeps: real time only on an idle machine). ``auto``: AOT
        when its package is cached already, else eager."""
        physics = config.physics
        settings = {"control_dt_s": self.dt_s, "substeps": physics.substeps, "integrator": physics.integrator}
        zeros = torch.zeros(1, 3, dtype=self.state.p_world_m.dtype)
        probe = self.model.initial_state(hover_state(self.params, zeros, zeros[:, 0], history=self.env.history), self.params)
        example = (self.params, probe, probe.command_history[:, 0])
        if compile_mode == "auto":
            compile_mode = "aot" if aot_package(self.model.step, example, **settings).exists() else "eager"
        return compile_step(self.model.step, mode=compile_mode, example=example, **settings), compile_mode

    # -- bookkeeping ----------------------------------------------------------------------------------

    def log(self, kind: str, **fields: object) -> None:
        if self.events_path is not None:
            with self.events_path.open("a") as f:
                f.write(json.dumps({"t_monotonic_s": time.monotonic(), "kind": kind, **fields}) + "\n")

    def ack(self, command: int, result: int) -> None:
        self.conn.mav.command_ack_send(command, result)

    def text(self, message: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> None:
        self.conn.mav.statustext_send(severity, message.encode()[:50])
        self.log("statustext", text=message)

    def set_mode(self, mode: str, why: str) -> None:
        if mode != self.mode:
            self.mode = mode
            if mode == "hold":
                self.hold_p = self.np_state()[0]
            self.log("mode", mode=mode, why=why)
            if mode == "offboard" and self.armed:
                for fault, start, end in self.faults.start_flight(time.monotonic()):
                    self.log("fault_scheduled", fault=fault.as_dict(), start_s=start, end_s=end)

    def set_armed(self, armed: bool, why: str) -> None:
        if armed != self.armed:
            self.armed = armed
            self.started = self.started or armed
            self.log("armed" if armed else "disarmed", why=why)
            if armed and self.mode == "offboard":
                for fault, start, end in self.faults.start_flight(time.monotonic()):
                    self.log("fault_scheduled", fault=fault.as_dict(), start_s=start, end_s=end)

    def ned_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position and velocity NED, attitude NED/FRD (xyzw), body rates FRD: once per physics step."""
        if self._ned is None:
            p, v, q, w = self.np_state()
            self._ned = (frames.enu_to_ned(p), frames.enu_to_ned(v), frames.q_ned_frd_from_enu_flu(q), frames.flu_to_frd(w))
        return self._ned

    def np_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        s = self.state
        return tuple(t[0].double().numpy() for t in (s.p_world_m, s.v_world_mps, s.q_world_from_body_xyzw, s.omega_body_radps))

    # -- incoming -------------------------------------------------------------------------------------

    def receive(self, now: float) -> None:
        while True:
            msg = self.conn.recv_msg()
            if msg is None:
                return
            if self.link.drops_incoming(now) or msg.get_type() == "BAD_DATA":
                continue
            kind = msg.get_type()
            if kind == "SET_ATTITUDE_TARGET" and msg.type_mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
                rates_flu = frames.frd_to_flu([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate])
                self.setpoint = np.array([float(np.clip(msg.thrust, 0, 1)) * self.collective_max_mps2, *rates_flu])
                self.setpoint_s = now
            elif kind == "COMMAND_LONG":
                self.command(msg, now)
            elif kind == "TIMESYNC" and msg.tc1 == 0:
                self.conn.mav.timesync_send(time.monotonic_ns(), msg.ts1)

    def command(self, msg: object, now: float) -> None:
        c = msg.command
        ok, denied = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 >= 0.5:
                self.set_armed(True, "command")
                self.ack(c, ok)
            elif self.on_ground() or int(msg.param2) == FORCE_DISARM_MAGIC:
                self.set_armed(False, "command (forced)" if int(msg.param2) == FORCE_DISARM_MAGIC else "command")
                self.ack(c, ok)
            else:
                self.ack(c, denied)  # PX4 refuses to disarm in the air unless forced
        elif c == mavlink.MAV_CMD_DO_SET_MODE:
            main, sub = int(msg.param2), int(msg.param3)
            mode = next((m for m, code in MODES.items() if code == px4_custom_mode(main, sub if main == PX4_MAIN["auto"] else 0)), None)
            if mode is None:
                self.ack(c, mavlink.MAV_RESULT_UNSUPPORTED)
            elif mode == "offboard" and now - self.setpoint_s > self.offboard_loss_s:
                self.text("offboard rejected: no setpoint stream")
                self.ack(c, denied)
            else:
                self.set_mode(mode, "command")
                self.ack(c, ok)
        elif c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = mavlink.mavlink_map.get(int(msg.param1))
            name = name.msgname if name is not None else None
            if name not in self.intervals:
                self.ack(c, mavlink.MAV_RESULT_UNSUPPORTED)
            else:
                us = msg.param2
                self.intervals[name] = math.inf if us < 0 else DEFAULT_INTERVALS_S[name] if us == 0 else us / 1e6
                self.ack(c, ok)
        elif c == CMD_INJECT_FAULT:
            try:
                fault = Fault(FAULT_KINDS[int(msg.param1)], duration_s=msg.param2 if msg.param2 > 0 else math.inf,
                              magnitude=None if math.isnan(msg.param3) else msg.param3)
            except (IndexError, ValueError) as exc:
                self.text(f"fault rejected: {exc}")
                self.ack(c, mavlink.MAV_RESULT_DENIED)
                return
            self.ack(c, ok)  # the acknowledgement leaves before a link drop begins
            _, start, end = self.faults.command(fault, time.monotonic())
            self.log("fault_commanded", fault=fault.as_dict(), start_s=start, end_s=end)
        else:
            self.ack(c, mavlink.MAV_RESULT_UNSUPPORTED)

    # -- physics --------------------------------------------------------------------------------------

    def on_ground(self) -> bool:
        return float(self.state.p_world_m[0, 2]) <= 0.02

    def autopilot_command(self, p: np.ndarray, v: np.ndarray, q: np.ndarray) -> np.ndarray:
        """HOLD (position hold) and LAND (descend at land_speed_mps): a PD on position, attitude P."""
        if self.mode == "land":
            a = 2.5 * (np.r_[self.hold_p[:2], 0.0] - np.r_[p[:2], 0.0]) + 3.0 * (np.r_[0.0, 0.0, -self.land_speed_mps] - v)
        else:
            a = 2.5 * (self.hold_p - p) + 3.0 * (-v)
        horizontal = np.linalg.norm(a[:2])
        if horizontal > 6.0:
            a[:2] *= 6.0 / horizontal
        a[2] += GRAVITY_MPS2
        collective = float(np.clip(np.linalg.norm(a), 0.0, self.collective_max_mps2))
        z_des = a / max(np.linalg.norm(a), 1e-6)
        r = rotation_matrix(torch.as_tensor(q)).numpy()
        rates = r.T @ (8.0 * np.cross(r[:, 2], z_des))
        rates[2] = 0.0
        return np.r_[collective, np.clip(rates, -self.rate_limit_radps, self.rate_limit_radps)]

    def step(self, now: float) -> None:
        if not self.started:
            return  # held at the race start until first armed
        p, v, q, _ = self.np_state()
        if self.mode == "offboard" and self.armed and now - self.setpoint_s > self.offboard_loss_s:
            self.set_mode("land", "offboard setpoints lost")
            self.text("offboard lost: landing")
        if not self.armed:
            command = np.zeros(4)
        elif self.mode == "offboard":
            command = self.setpoint
        else:
            command = self.autopilot_command(p, v, q)
        params = self.params
        failed = self.faults.failed_motors(now)
        if failed:
            allocation = params.allocation.clone()
            allocation[:, :, sorted(failed)] = 0.0
            params = params._replace(allocation=allocation)
        dtype = self.state.p_world_m.dtype
        self.state = self.physics(params, self.state, torch.as_tensor(command, dtype=dtype)[None])
        self._ned = None
        if float(self.state.p_world_m[0, 2]) < 0.0:  # the floor: rest on it
            s = self.state
            p_floor = s.p_world_m.clone()
            p_floor[:, 2] = 0.0
            self.state = s._replace(p_world_m=p_floor, v_world_mps=torch.zeros_like(s.v_world_mps),
                                    omega_body_radps=torch.zeros_like(s.omega_body_radps))
        if self.armed and self.mode == "land" and self.on_ground():
            self.set_armed(False, "landed")

    # -- outgoing -------------------------------------------------------------------------------------

    def battery(self, now: float) -> tuple[float, float]:
        """Pack voltage (V) and current (A; NaN where the model has none)."""
        telemetry = self.model.telemetry(self.params, self.state)
        voltage = telemetry.get("battery_voltage_v")
        current = telemetry.get("battery_current_a")
        volts = float(voltage[0]) if voltage is not None else self.cells * NOMINAL_CELL_V
        amps = float(current[0]) if current is not None else math.nan
        return volts - self.faults.battery_drop_v(now), amps

    def send(self, name: str, now: float) -> None:
        mav = self.conn.mav
        boot_ms = int((now - self.boot_s) * 1000) & 0xFFFFFFFF
        if name == "HEARTBEAT":
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
            mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, MODES[self.mode], status)
            return
        if name in ("BATTERY_STATUS", "SYS_STATUS"):
            volts, amps = self.battery(now)
            centi_amps = -1 if math.isnan(amps) else int(round(amps * 100))
            if name == "SYS_STATUS":
                sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                           | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
                # health: every bit healthy (MAVProxy reads a clear geofence bit as a fence breach)
                mav.sys_status_send(sensors, sensors, 0xFFFFFFFF, 0, int(volts * 1000), centi_amps, -1, 0, 0, 0, 0, 0, 0)
            else:
                cell_mv = int(volts / self.cells * 1000)
                cells = [cell_mv] * self.cells + [65535] * (10 - self.cells)
                mav.battery_status_send(0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells,
                                        centi_amps, -1, -1, -1)
            return
        p_ned, v_ned, q_ned, w_frd = self.ned_state()
        if name == "ATTITUDE_QUATERNION":
            mav.attitude_quaternion_send(boot_ms, *frames.xyzw_to_wxyz(q_ned), *w_frd)
        elif name == "LOCAL_POSITION_NED":
            mav.local_position_ned_send(boot_ms, *p_ned, *v_ned)
        elif name == "ODOMETRY":
            v_frd = frames.rotate_xyzw(frames.quat_conjugate_xyzw(q_ned), v_ned)  # PX4: twist in the body frame
            nan21 = [math.nan] * 21
            mav.odometry_send(int((now - self.boot_s) * 1e6), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                              *p_ned, frames.xyzw_to_wxyz(q_ned), *v_frd, *w_frd, nan21, nan21, 0,
                              mavlink.MAV_ESTIMATOR_TYPE_NAIVE, 100)

    # -- main loop ------------------------------------------------------------------------------------

    def run(self, duration_s: float) -> None:
        start = time.monotonic()
        next_step = start
        next_send = dict.fromkeys(self.intervals, start)
        next_parent_check = start + 1.0
        self.log("started", pid=os.getpid(), physics=self.compiled, connection=str(self.conn.address if hasattr(self.conn, "address") else ""))
        while duration_s <= 0 or time.monotonic() - start < duration_s:
            now = time.monotonic()
            self.receive(now)
            if now >= next_step:
                self.step(now)
                next_step += self.dt_s
                if next_step < now - 0.1:  # far behind (a stalled machine, eager realistic physics): skip,
                    next_step = now + self.dt_s  # do not race to catch up; simulated time runs slow, and says so
                    if now - self.behind_logged_s > 1.0:
                        self.behind_logged_s = now
                        self.log("behind_real_time", physics=self.compiled, step_s=self.dt_s)
            for name, at in next_send.items():
                if now >= at:
                    self.send(name, now)
                    next_send[name] = max(at + self.intervals[name], now) if math.isfinite(self.intervals[name]) else math.inf
            self.link.release(now)
            if now >= next_parent_check:
                next_parent_check = now + 1.0
                if self.parent_pid and not _alive(self.parent_pid):
                    self.log("parent gone")
                    return
            wake = min(next_step, *next_send.values(), self.link.queue[0][0] if self.link.queue else math.inf)
            time.sleep(max(0.0, min(wake - time.monotonic(), 0.002)))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m workers.flight.virtual_drone", description=__doc__.split("\n")[0])
    parser.add_argument("--connection", default="udpout:127.0.0.1:14540",
                        help="where to send (udpout:HOST:PORT, like PX4 SITL) or listen (udpin:HOST:PORT)")
    parser.add_argument("--track", default="split_s")
    parser.add_argument("--drone", default="race_4s")
    parser.add_argument("--model", default="nominal", help="the simulator's dynamics model (nominal, realistic)")
    parser.add_argument("--rate-hz", type=float, default=100.0, help="physics steps per second (real time)")
    parser.add_argument("--substeps", type=int, default=4)
    parser.add_argument("--compile", choices=("auto", "aot", "eager"), default="auto",
                        help="the physics: aot (compiled once, ~80 s, cached), eager, auto (aot if cached)")
    parser.add_argument("--delay-s", type=float, default=0.0, help="the model's actuation delay (the link adds its own)")
    parser.add_argument("--state-hz", type=float, default=100.0, help="ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ODOMETRY")
    parser.add_argument("--offboard-loss-s", type=float, default=0.5, help="land when setpoints stop this long")
    parser.add_argument("--land-speed-mps", type=float, default=1.0)
    parser.add_argument("--faults", default="", help='JSON list: [{"kind": "link_drop", "at_s": 1, "duration_s": 2}]')
    parser.add_argument("--events", default="", help="append what happens (modes, faults) to this JSON-lines file")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration-s", type=float, default=0.0, help="stop after this long (0: run until killed)")
    parser.add_argument("--parent-pid", type=int, default=0, help="stop when this process is gone")
    parser.add_argument("--realtime-priority", type=int, default=0,
                        help="SCHED_FIFO priority of its real-time loop (0: the normal scheduler; workers.flight.realtime)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        parse_faults(args.faults)
    except (ValueError, TypeError) as exc:
        print(f"--faults: {exc}", file=sys.stderr)
        return 2
    try:
        parse_connection(args.connection)
    except ValueError as exc:
        print(f"--connection: {exc}", file=sys.stderr)
        return 2
    drone = VirtualDrone(args)
    scheduling = set_realtime(args.realtime_priority)  # after the build and compile, before flying
    if scheduling.startswith("refused"):
        print(f"--realtime-priority {args.realtime_priority}: {scheduling}; the normal scheduler", file=sys.stderr)
    try:
        drone.run(args.duration_s)
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
