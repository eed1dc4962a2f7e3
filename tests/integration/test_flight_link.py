"""The flight stack over real UDP on 127.0.0.1 against the virtual drone process (no Ray).

An independent pymavlink client reads the virtual drone's stream and flies a known manoeuvre by
raw MAVLink; the mavlink driver runs the offboard sequence against it; whole sessions fly with a
fault each and must trigger their failsafe within the deadline the supervisor states for it
(workers/flight/supervisor.py); the kept PPO policy completes a lap in real time with its loop
figures in the index (a 100 Hz loop, the policy at its trained 50 Hz). Processes are stopped by their PID only (tests/processes.py).
"""

from __future__ import annotations

import collections
import json
import math
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import psutil
import pytest
from pydantic import BaseModel, ConfigDict

from controllers.registry import CONTROLLERS, ControllerType, PreparedController
from sim import task
from tests.conftest import REPO_ROOT
from tests.processes import kill
from workers.flight import frames
from workers.flight.mavlink_io import CMD_INJECT_FAULT, bound_port, mavlink, open_connection

pytestmark = [pytest.mark.slow, pytest.mark.independent, pytest.mark.realtime]  # each test starts a virtual drone process (2-5 s) and flies seconds in real time

TINY = str(REPO_ROOT / "tests" / "data" / "tiny_loop.yaml")
START_ENU = np.array([-4.0, -4.0, 1.5])  # tiny_loop's start, heading east


@contextmanager
def virtual_drone(port: int, events: Path, *args: str):
    process = subprocess.Popen([sys.executable, "-m", "workers.flight.virtual_drone", "--connection",
                                f"udpout:127.0.0.1:{port}", "--track", TINY, "--events", str(events), *args],
                               cwd=REPO_ROOT)
    try:
        yield process
    finally:
        kill([psutil.Process(process.pid)])


def read_events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def test_an_independent_pymavlink_client_reads_the_stream_and_flies_a_known_manoeuvre(tmp_path):
    client = open_connection("udpin:127.0.0.1:0", source_system=250, source_component=190)
    with virtual_drone(bound_port(client), tmp_path / "events.jsonl"):
        first = client.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
        assert first is not None, "no heartbeat"
        assert first.autopilot == mavlink.MAV_AUTOPILOT_PX4 and first.type == mavlink.MAV_TYPE_QUADROTOR
        counts, latest = collections.Counter(), {}
        start = time.monotonic()
        while time.monotonic() - start < 3.0:
            msg = client.recv_match(blocking=True, timeout=0.1)
            if msg is not None:
                counts[msg.get_type()] += 1
                latest[msg.get_type()] = msg
        rates = {k: v / 3.0 for k, v in counts.items()}
        # the stated rates: heartbeat 1 Hz, state 100 Hz, battery 10 Hz, sys status 2 Hz (a loaded machine: 60 %)
        assert 2 <= counts["HEARTBEAT"] <= 4, rates
        for name in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ODOMETRY"):
            assert 60 <= rates[name] <= 110, rates
        assert 6 <= rates["BATTERY_STATUS"] <= 11 and 1 <= counts["SYS_STATUS"] <= 7, rates
        position = latest["LOCAL_POSITION_NED"]
        assert np.allclose([position.x, position.y, position.z], frames.enu_to_ned(START_ENU), atol=1e-3)
        battery = latest["BATTERY_STATUS"]
        assert [v for v in battery.voltages if v != 65535] == [4000] * 4
        assert latest["SYS_STATUS"].voltage_battery == 16000
        _, _, yaw = frames.euler_frd_rpy(frames.wxyz_to_xyzw(latest["ODOMETRY"].q))
        assert yaw == pytest.approx(math.pi / 2, abs=1e-3)  # nose east

        # by hand, as a MAVLink user would: stream setpoints, OFFBOARD, ARM, then roll right (FRD p > 0)
        target = (first.get_srcSystem(), first.get_srcComponent())
        hover = 9.81 / 40.0  # thrust is collective / collective max (race_4s: 4 x 10 N / 1 kg)

        def setpoint(p_frd: float, seconds: float) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                client.mav.set_attitude_target_send(0, *target, 128, [1, 0, 0, 0], p_frd, 0, 0, hover / math.cos(0.3))
                time.sleep(0.01)

        def command(cmd: int, *params: float) -> int:
            client.mav.command_long_send(*target, cmd, 0, *params, *[0] * (7 - len(params)))
            ack = client.recv_match(type="COMMAND_ACK", blocking=True, timeout=2)
            return ack.result if ack is not None else -1

        setpoint(0.0, 0.3)
        assert command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6) == mavlink.MAV_RESULT_ACCEPTED  # PX4 OFFBOARD
        assert command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        setpoint(1.0, 0.3)  # roll right about 0.3 rad
        setpoint(0.0, 0.4)
        while client.recv_match(blocking=False) is not None:
            pass
        attitude = client.recv_match(type="ATTITUDE_QUATERNION", blocking=True, timeout=2)
        velocity = client.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=2)
        roll, _, _ = frames.euler_frd_rpy(frames.wxyz_to_xyzw([attitude.q1, attitude.q2, attitude.q3, attitude.q4]))
        assert roll > 0.15  # right wing down
        assert velocity.vx < -0.3  # facing east, banked right: the drone slides south (NED -x)
    client.close()


def test_the_mavlink_driver_runs_the_offboard_sequence_against_the_virtual_drone(tmp_path):
    from workers.flight.driver import MavlinkDriver

    driver = MavlinkDriver("udpin:127.0.0.1:0", collective_max_mps2=40.0, ack_timeout_s=0.5)
    events = tmp_path / "events.jsonl"
    with virtual_drone(bound_port(driver.conn), events):
        driver.wait_heartbeat(30)
        state = driver.poll()
        assert np.allclose(state.p_world_m, START_ENU, atol=1e-3) and np.allclose(state.v_world_mps, 0, atol=1e-6)
        assert np.allclose(state.q_world_from_body_xyzw, [0, 0, 0, 1], atol=1e-6)  # level, nose east (ENU yaw 0)
        assert state.battery_voltage_v == pytest.approx(16.0) and not state.armed
        assert not driver.set_mode("offboard")  # no setpoint stream yet: refused, as PX4 does
        driver.start_offboard(9.81, stream_s=0.3, timeout_s=5)
        assert driver.state.armed and driver.state.mode == "offboard"
        end = time.monotonic() + 0.5
        while time.monotonic() < end:  # climb: collective above g
            driver.poll()
            driver.send_rates(12.0, np.zeros(3))
            time.sleep(0.01)
        assert driver.state.v_world_mps[2] > 0.5 and driver.state.p_world_m[2] > START_ENU[2]  # up is up
        assert 0 < driver.latency_s * 1e3 < 50
        # yaw left (FLU +r): the heading turns towards north
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            driver.poll()
            driver.send_rates(9.81, np.array([0.0, 0.0, 1.0]))
            time.sleep(0.01)
        driver.poll()
        assert driver.state.omega_body_radps[2] > 0.5 and driver.state.q_world_from_body_xyzw[2] > 0.05
        # a fault on command: weak battery, 3 V less
        assert driver.command(CMD_INJECT_FAULT, 3, 0, 3.0) == mavlink.MAV_RESULT_ACCEPTED
        end = time.monotonic() + 1.0
        while time.monotonic() < end and driver.state.battery_voltage_v > 13.5:
            driver.poll()
            time.sleep(0.01)
        assert driver.state.battery_voltage_v == pytest.approx(13.0, abs=0.01)
        assert driver.set_mode("hold") and driver.set_mode("land")
        assert driver.disarm()  # forced, in the air
    driver.close()
    kinds = [e["kind"] for e in read_events(events)]
    assert kinds[:4] == ["started", "statustext", "mode", "armed"] and "fault_commanded" in kinds and kinds[-1] == "disarmed"


# -- whole sessions with faults ------------------------------------------------------------------------


class ProbeConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    mode: str = "hover"  # hover | raise | stall | nan | climb
    after_s: float = 0.5
    stall_s: float = 1.0


PROBE_LOG: dict[str, float] = {}


class Probe:
    """Hovers, then misbehaves ``after_s`` into the flight (PROBE_LOG records when)."""

    def __init__(self, env: object, params: ProbeConfig) -> None:
        self.params_env, self.config, self.name, self.t0 = env.params, params, "probe", None
        self.flying = False  # warm-up calls come before the session's reset

    def reset(self, mask: object = None) -> None:
        self.t0, self.flying = None, True

    def act(self, inputs: object) -> object:
        import torch

        command = inputs.state.command_history[:, -1].clone()
        command[:, 0] = 9.81
        command[:, 1:] = 0.0
        if self.config.mode == "climb":
            command[:, 0] = 25.0
        action = task.command_to_action(self.params_env, command)
        now = time.monotonic()
        self.t0 = self.t0 or now
        if self.flying and now - self.t0 >= self.config.after_s and self.config.mode != "hover":
            PROBE_LOG.setdefault(self.config.mode, now)
            if self.config.mode == "raise":
                raise RuntimeError("probe: a bug in the controller")
            if self.config.mode == "stall":
                time.sleep(self.config.stall_s)
            if self.config.mode == "nan":
                return torch.full_like(action, math.nan)
        return action


def _prepare(request: object) -> PreparedController:
    return PreparedController(build=lambda env: Probe(env, request.params))


if "probe" not in CONTROLLERS:
    CONTROLLERS.register(ControllerType("probe", ProbeConfig, "scripted", _prepare))


def fly(tmp_path: Path, *, mode: str = "hover", faults: list | None = None, safety: dict | None = None,
        max_time_s: float = 4.0, rate_hz: float = 50.0, during=None, live: dict | None = None,
        ) -> tuple[dict, list[dict], list[dict]]:
    """One session (workers.flight.session.fly_session, no Ray) on the tiny loop; returns its summary,
    the virtual drone's events and the session file's race events."""
    from datasets.reader import read_rollout
    from workers.flight.session import fly_session, kill_file

    PROBE_LOG.clear()
    flight = {"task_id": "s-000", "job": "s", "controller": {"name": "probe", "type": "probe", "params": {"mode": mode}},
              "env": {"track": TINY, "laps": 1, "max_time_s": 60, "physics": {"control_hz": rate_hz}},
              "rate_hz": rate_hz, "max_speed_mps": 25, "max_time_s": max_time_s, "seed": 0,
              "realtime_priority": 10,  # a flight job's default: SCHED_FIFO where allowed (workers.flight.realtime)
              "drone": {"driver": "virtual", "virtual": {"faults": faults or []}},
              "safety": {"hover_s": 0.2, "land_timeout_s": 1.0, "on_end": "land", **(safety or {})}, "live": live or {}}
    root = tmp_path / "storage"
    watcher = None
    if during is not None:
        watcher = threading.Thread(target=during, args=(kill_file(root, "exp", "s-000"),), daemon=True)
        watcher.start()
    summary = fly_session(flight, root, "exp", {})
    drone_events = read_events(root / "logs" / "exp" / "s-000" / "virtual_drone.jsonl")
    race = read_rollout(root / "logs" / "exp" / "s-000" / "session.mcap", telemetry=False).events
    return summary, drone_events, race


def fault_start(events: list[dict], kind: str) -> float:
    return next(e["start_s"] for e in events if e["kind"] == "fault_scheduled" and e["fault"]["kind"] == kind)


def assert_logged(summary: dict, race: list[dict], reason: str) -> dict:
    failsafe = summary["failsafe"]
    assert failsafe is not None and failsafe["reason"] == reason, summary
    assert summary["outcome"] == f"failsafe: {reason}"
    (event,) = [e for e in race if e["kind"] == "failsafe"]
    assert event["reason"] == reason and event["response"] == failsafe["response"]
    assert abs(event["t_ns"] / 1e9 - failsafe["t_s"]) < 1e-3
    assert summary["response"]["sent_monotonic_s"] is not None
    return failsafe


PERIOD_S = 1 / 50


def test_a_link_drop_trips_link_loss_within_the_link_timeout(tmp_path):
    summary, drone, race = fly(tmp_path, faults=[{"kind": "link_drop", "at_s": 0.6, "duration_s": 1.5}])
    failsafe = assert_logged(summary, race, "link_loss")
    delay = failsafe["t_monotonic_s"] - fault_start(drone, "link_drop")
    assert 0.25 - PERIOD_S <= delay <= 0.25 + 2 * PERIOD_S + 0.05, delay  # link_timeout_s + 1 cycle
    assert failsafe["response"] == "land"
    # the link was down: the vehicle's own offboard-loss failsafe landed it (0.5 s after the last setpoint)
    assert any(e["kind"] == "mode" and e["mode"] == "land" for e in drone)


def test_a_weak_battery_lands_within_the_debounce(tmp_path):
    summary, drone, race = fly(tmp_path, faults=[{"kind": "weak_battery", "at_s": 0.6}])
    failsafe = assert_logged(summary, race, "low_battery")
    delay = failsafe["t_monotonic_s"] - fault_start(drone, "weak_battery")
    assert delay <= 0.3 + 0.1 + 2 * PERIOD_S + 0.05, delay  # debounce + the battery stream's period + 1 cycle
    assert failsafe["response"] == "land" and "land" in summary["response"]["commands"]
    land = next(e for e in drone if e["kind"] == "mode" and e["mode"] == "land")
    assert land["t_monotonic_s"] - failsafe["t_monotonic_s"] < 0.2


def test_a_delay_spike_trips_stale_state_when_the_first_late_state_arrives(tmp_path):
    # every message from the vehicle 0.2 s late: 0.2 s of silence (below the link timeout), then
    # states that arrive on time but were measured 0.2 s before (above stale_state_s, 0.1 s)
    summary, drone, race = fly(tmp_path, faults=[{"kind": "delay_spike", "at_s": 0.6, "magnitude": 0.2}])
    failsafe = assert_logged(summary, race, "stale_state")
    delay = failsafe["t_monotonic_s"] - fault_start(drone, "delay_spike")
    assert 0.2 - PERIOD_S <= delay <= 0.2 + 2 * PERIOD_S + 0.05, delay  # the spike's delay + 1 cycle
    age_ms = float(failsafe["detail"].split(" ms old")[0].rsplit(" ", 1)[1])  # "the state arrived N ms old"
    assert 150 <= age_ms <= 300, failsafe["detail"]  # the state's age as its timestamp tells it
    assert failsafe["response"] == "land" and "land" in summary["response"]["commands"]
    assert any(e["kind"] == "mode" and e["mode"] == "land" for e in drone)  # our commands were not delayed


def test_a_motor_failure_trips_loss_of_control_before_the_vehicle_falls_to_the_floor(tmp_path):
    from datasets.reader import read_rollout

    summary, drone, race = fly(tmp_path, faults=[{"kind": "motor_failure", "at_s": 0.6, "magnitude": 0}])
    failsafe = assert_logged(summary, race, "loss_of_control")
    failed = fault_start(drone, "motor_failure")
    assert failsafe["t_monotonic_s"] - failed <= 0.45, failsafe  # ~0.1 s for the error to build + rate_error_s + 1 cycle
    assert failsafe["response"] == "disarm" and summary["response"]["commands"][0] == "disarm"
    assert any(e["kind"] == "disarmed" and "forced" in e["why"] for e in drone)
    # the deadline from the cycle whose state first showed the error: rate_error_s + 1 cycle
    data = read_rollout(tmp_path / "storage" / "logs" / "exp" / "s-000" / "session.mcap")
    t = data.telemetry
    flying = np.isfinite(t["loop_time_ms"])  # the loop's rows, not the failsafe phase's
    t_s = t["t_ns"][flying] / 1e9
    measured = np.stack([t[f"w{a}_radps"][flying] for a in "xyz"], 1)
    commanded = np.stack([t[f"w{a}_cmd_radps"][flying] for a in "xyz"], 1)
    error = np.abs(measured[1:] - commanded[:-1]).max(1)  # each row's rates against the command sent before
    first = t_s[1:][np.argmax(error > 7.0)]
    assert error.max() > 7.0 and 0.2 <= failsafe["t_s"] - first <= 0.2 + PERIOD_S + 0.005, (failsafe["t_s"], first)
    assert t["pz_m"][flying].min() > 0.5  # still in the air when the motors were cut (1.5 m at the start)


def test_a_raising_controller_trips_in_the_same_cycle(tmp_path):
    summary, drone, race = fly(tmp_path, mode="raise")
    failsafe = assert_logged(summary, race, "controller_error")
    assert "probe: a bug in the controller" in failsafe["detail"]
    assert failsafe["t_monotonic_s"] - PROBE_LOG["raise"] < 0.005
    assert failsafe["response"] == "hover_land" and summary["response"]["commands"][:2] == ["hold", "land"]


def test_a_stalled_controller_is_stopped_by_the_watchdog_while_it_hangs(tmp_path):
    summary, drone, race = fly(tmp_path, mode="stall")
    failsafe = assert_logged(summary, race, "controller_stall")
    stall_began = PROBE_LOG["stall"]
    assert 0.1 <= failsafe["t_monotonic_s"] - stall_began <= 0.1 + 0.05  # stall_s + the watchdog's 10 ms poll
    # the hold went out from the watchdog's thread while the controller still hung (it hangs 1 s)
    hold = next(e for e in drone if e["kind"] == "mode" and e["mode"] == "hold")
    assert hold["t_monotonic_s"] - stall_began < 0.1 + 0.1


def test_a_geofence_exit_trips_in_the_cycle_that_sees_it(tmp_path):
    from workers.flight.supervisor import DEFAULT_RESPONSES

    # tiny_loop's ceiling is 6 m; a 3.5 m margin puts the fence at 2.5 m, 1 m above the start
    summary, drone, race = fly(tmp_path, mode="climb", safety={"geofence_margin_m": 3.5})
    failsafe = assert_logged(summary, race, "geofence")
    assert failsafe["response"] == DEFAULT_RESPONSES["geofence"] == "hover_land"
    from datasets.reader import read_rollout

    data = read_rollout(tmp_path / "storage" / "logs" / "exp" / "s-000" / "session.mcap")
    t_s, z = data.telemetry["t_ns"] / 1e9, data.telemetry["pz_m"]
    first_outside = t_s[np.argmax(z > 2.5)]
    assert failsafe["t_s"] - first_outside <= PERIOD_S + 0.005  # the same row, or the next cycle


def test_the_kill_command_stops_the_session_within_five_cycles(tmp_path):
    touched = {}

    def kill_later(path: Path) -> None:
        events = tmp_path / "storage" / "logs" / "exp" / "s-000" / "virtual_drone.jsonl"
        while not any(e["kind"] == "armed" for e in read_events(events)):  # the flight has begun
            time.sleep(0.05)
        time.sleep(0.5)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.touch()
        touched["t"] = time.monotonic()

    summary, drone, race = fly(tmp_path, during=kill_later, max_time_s=30.0)
    failsafe = assert_logged(summary, race, "kill")
    assert failsafe["t_monotonic_s"] - touched["t"] <= 6 * PERIOD_S + 0.02
    assert failsafe["response"] == "disarm" and summary["response"]["commands"][0] == "disarm"
    assert any(e["kind"] == "disarmed" and "forced" in e["why"] for e in drone)


def test_the_kept_policy_completes_a_lap_in_a_100_hz_loop_at_its_own_50_hz_with_its_loop_figures_in_the_index(tmp_path):
    """The loop, the supervisor, the race's bookkeeping and the rows at the job's 100 Hz; the policy
    (trained at 50 Hz) every second cycle, its command held in between, as in training."""
    import duckdb

    from datasets.indexer import index_run
    from workers.flight.session import fly_session

    flight = {"task_id": "s-000", "job": "s", "seed": 0, "rate_hz": 100, "max_speed_mps": 30, "max_time_s": 20,
              "realtime_priority": 10, "controller": {"name": "kept-policy", "type": "rl",
                             "policy": {"checkpoint": "examples/policies/split_s_race_4s.pt"}},
              "env": {"track": "split_s", "laps": 1, "max_time_s": 60, "physics": {"control_hz": 100}},
              "drone": {"driver": "virtual"}, "safety": {"land_timeout_s": 1.0, "hover_s": 0.2, "on_end": "land"}}
    root = tmp_path / "storage"
    # the loop's mechanics are under test, not the policy's robustness: in simulation it finishes
    # 98.5-99.5 % of races at 20-60 ms of delay, and one flight beside a busy CI worker left the
    # geofence (a fit host by tests/host.py: steal 7 %). A second session if the first tripped one of
    # the supervisor's failsafes; each is a whole session of its own (task s-000, s-001)
    tripped = []
    for task_id in ("s-000", "s-001"):
        summary = fly_session({**flight, "task_id": task_id}, root, "exp",
                              {"kept-policy": str(REPO_ROOT / "examples/policies/split_s_race_4s.pt")})
        if summary["outcome"] == "finished":
            break
        assert summary["outcome"].startswith("failsafe: ") and summary["failsafe"]["response"], summary
        tripped.append(summary["stop_reason"])
    assert summary["outcome"] == "finished", (tripped, summary)
    assert summary["scheduling"] == "SCHED_FIFO 10" or summary["scheduling"].startswith("refused: "), summary
    assert (summary["rate_hz"], summary["controller_rate_hz"], summary["controller_every"]) == (100, 50, 2), summary
    assert len(summary["laps_s"]) == 1 and 5.5 < summary["laps_s"][0] < 9.0, summary  # ~6.0 s in simulation
    assert summary["controller_calls"] == pytest.approx(summary["steps"] / 2, abs=1)  # the last cycle finishes
    index_run(root, "exp", summary["task_id"])
    row = duckdb.sql(f"SELECT kind, outcome, laps_completed, cycles, loop_time_p50_ms, loop_time_p99_ms, "
                     f"loop_jitter_p99_ms, deadline_misses, missed_per_1000, link_latency_p50_ms "
                     f"FROM read_parquet('{root}/index/rollouts/*/*.parquet')").fetchall()
    kind, outcome, laps, cycles, p50, p99, jitter, misses, per_1000, latency = row[0]
    assert (kind, outcome, laps) == ("flight", "finished", 1)
    assert cycles == summary["steps"] and misses == summary["deadline_misses"]
    assert 0 < p50 <= p99 and jitter is not None and 0 < latency < 50
    assert per_1000 == pytest.approx(1000 * misses / cycles)
    # ~100 rows a second of measured time, every other one the policy's cycle (SQL tells which)
    rows, span_ns, evaluated, first, second = duckdb.sql(
        f"SELECT count(*), max(t_ns) - min(t_ns), sum(controller_evaluated), "
        f"sum(controller_evaluated) FILTER (WHERE step % 2 = 1), sum(controller_evaluated) FILTER (WHERE step % 2 = 0) "
        f"FROM read_parquet('{root}/index/telemetry/*/*.parquet') WHERE loop_time_ms IS NOT NULL").fetchall()[0]
    assert rows == cycles and 95.0 < (rows - 1) / (span_ns * 1e-9) < 101.0, (rows, span_ns)
    assert evaluated == summary["controller_calls"] and sorted((first, second))[0] == 0, (first, second)
    # each loop row after the first carries the previous row's logging time (the cycle's whole work: loop + log)
    logged, first_row, log_p50 = duckdb.sql(
        f"SELECT count(log_time_ms), count(log_time_ms) FILTER (WHERE step = 0), median(log_time_ms) "
        f"FROM read_parquet('{root}/index/telemetry/*/*.parquet') WHERE loop_time_ms IS NOT NULL").fetchall()[0]
    assert (logged, first_row) == (cycles - 1, 0) and 0 < log_p50 < 10.0, (logged, first_row, log_p50)


def test_the_live_view_serves_the_files_channels_to_a_foxglove_client(tmp_path):
    """A Foxglove client that connects after take-off (foxglove-sdk sends only what is logged after a
    client subscribed) still gets the file's channels, live telemetry, and the static gate scene."""
    import asyncio
    import base64

    import aiohttp
    from mcap.reader import make_reader

    from datasets.writer import gate_scene
    from sim.track import load_track
    from tests.processes import free_ports

    (port,) = free_ports(1)
    seen: dict = {"channels": [], "messages": 0, "gates": [], "connected_after_armed_s": None}
    events = tmp_path / "storage" / "logs" / "exp" / "s-000" / "virtual_drone.jsonl"

    async def client() -> None:
        end = time.monotonic() + 120
        while time.monotonic() < end:  # connect only once the vehicle is armed and flying
            armed = next((e for e in read_events(events) if e["kind"] == "armed"), None)
            if armed is not None:
                break
            await asyncio.sleep(0.05)
        else:
            return
        await asyncio.sleep(0.5)
        async with aiohttp.ClientSession() as http:
            ws = await http.ws_connect(f"ws://127.0.0.1:{port}", protocols=["foxglove.sdk.v1"])
            seen["connected_after_armed_s"] = time.monotonic() - armed["t_monotonic_s"]
            async with ws:
                async for msg in ws:
                    if msg.type == aiohttp.WSMsgType.TEXT:
                        data = json.loads(msg.data)
                        if data["op"] == "advertise":
                            seen["channels"] += data["channels"]
                            wanted = {"/drone/telemetry": 1, "/track/gates": 2}
                            subscriptions = [{"id": wanted[c["topic"]], "channelId": c["id"]} for c in data["channels"]
                                             if c["topic"] in wanted]
                            await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
                    elif msg.type == aiohttp.WSMsgType.BINARY and msg.data[0] == 1:  # message data
                        subscription = int.from_bytes(msg.data[1:5], "little")
                        if subscription == 2:
                            seen["gates"].append(bytes(msg.data[13:]))  # after opcode, id and the uint64 time
                        else:
                            seen["messages"] += 1
                        if seen["messages"] >= 20 and seen["gates"]:
                            return
                    elif msg.type in (aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
                        return

    watcher = threading.Thread(target=lambda: asyncio.run(client()), daemon=True)
    watcher.start()
    summary, _, _ = fly(tmp_path, max_time_s=2.5, live={"enabled": True, "port": port})
    watcher.join(timeout=10)
    assert summary["outcome"] == "time_limit"
    assert seen["connected_after_armed_s"] is not None and seen["connected_after_armed_s"] >= 0.5, seen
    assert seen["messages"] >= 20  # live telemetry while the session flew
    assert seen["gates"] and seen["gates"][0] == gate_scene(load_track(TINY)).encode()  # the scene, sent on subscribing
    with open(tmp_path / "storage" / "logs" / "exp" / "s-000" / "session.mcap", "rb") as f:
        reader = make_reader(f)
        summary_ = reader.get_summary()
        in_file = {(c.topic, summary_.schemas[c.schema_id].name, bytes(summary_.schemas[c.schema_id].data))
                   for c in summary_.channels.values()}
        gates_in_file = [m for _, c, m in reader.iter_messages() if c.topic == "/track/gates"]
    live = {(c["topic"], c["schemaName"], base64.b64decode(c["schema"])) for c in seen["channels"]}
    assert in_file <= live, (sorted(t for t, _, _ in in_file), sorted(t for t, _, _ in live))
    assert len(gates_in_file) == 1 and gates_in_file[0].log_time == 0  # the file's scene, once: the view's is not in it


def test_ctrl_c_of_a_session_disarms_through_its_kill_response(tmp_path):
    """A real SIGINT to a process flying a session (the Ctrl-C of a user who runs it by hand)."""
    import signal

    script = (
        "import json, sys\n"
        "from pathlib import Path\n"
        "from tests.integration.test_flight_link import TINY\n"
        "from workers.flight.session import fly_session\n"
        "flight = {'task_id': 's-000', 'job': 's', 'controller': {'name': 'b', 'type': 'baseline'}, 'seed': 0,\n"
        "          'env': {'track': TINY, 'laps': 1, 'max_time_s': 60, 'physics': {'control_hz': 50}},\n"
        "          'rate_hz': 50, 'max_speed_mps': 25, 'max_time_s': 60, 'drone': {'driver': 'virtual'},\n"
        "          'safety': {'land_timeout_s': 1.0}}\n"
        "print('SUMMARY ' + json.dumps(fly_session(flight, Path(sys.argv[1]), 'exp', {})), flush=True)\n")
    root = tmp_path / "storage"
    process = subprocess.Popen([sys.executable, "-c", script, str(root)], cwd=REPO_ROOT, stdout=subprocess.PIPE, text=True)
    events = root / "logs" / "exp" / "s-000" / "virtual_drone.jsonl"
    try:
        end = time.monotonic() + 120
        while not any(e["kind"] == "armed" for e in read_events(events)) and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.5)
        sent = time.monotonic()
        process.send_signal(signal.SIGINT)
        out, _ = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            kill([psutil.Process(process.pid)])
    summary = json.loads(next(line for line in out.splitlines() if line.startswith("SUMMARY "))[len("SUMMARY "):])
    assert summary["outcome"] == "failsafe: kill" and summary["failsafe"]["response"] == "disarm"
    assert summary["failsafe"]["t_monotonic_s"] - sent <= 2 * (1 / 50) + 0.02  # the next cycle
    assert any(e["kind"] == "disarmed" and "forced" in e["why"] for e in read_events(events))


def test_a_session_flies_a_virtual_drone_started_by_hand_through_a_lossy_link(tmp_path):
    """``drone: {driver: virtual, connection: ...}``: the job connects to a virtual drone someone
    started (here with 20 % packet loss both ways from the flight's start); a hovering controller, so
    only the link is under test: the supervisor rides it out."""
    from tests.processes import free_ports
    from workers.flight.session import fly_session

    (port,) = free_ports(1)
    events = tmp_path / "by-hand.jsonl"
    faults = json.dumps([{"kind": "packet_loss", "at_s": 0.0, "magnitude": 0.2}])
    with virtual_drone(port, events, "--faults", faults):
        flight = {"task_id": "s-000", "job": "s", "controller": {"name": "probe", "type": "probe"}, "seed": 0,
                  "env": {"track": TINY, "laps": 1, "max_time_s": 60, "physics": {"control_hz": 50}},
                  "rate_hz": 50, "max_speed_mps": 25, "max_time_s": 3.0,
                  # 20 % loss each way: arm or mode and its ack pass with 0.64, 3 tries fail 4.7 % of sessions
                  "drone": {"driver": "virtual", "connection": f"udpin:127.0.0.1:{port}", "command_retries": 8},
                  "safety": {"land_timeout_s": 1.0, "on_end": "land"}}
        summary = fly_session(flight, tmp_path / "storage", "exp", {})
    assert "virtual_drone_pid" not in summary  # the job started none
    assert summary["outcome"] == "time_limit" and summary["failsafe"] is None, summary
    assert any(e["kind"] == "fault_scheduled" and e["fault"]["kind"] == "packet_loss" for e in read_events(events))
