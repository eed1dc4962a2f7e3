"""The flight stack's pure parts, no link, no Ray: frames, connection strings, faults, the supervisor."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from workers.flight import frames
from workers.flight.connection import parse_connection
from workers.flight.faults import ActiveFaults, Fault, parse_faults
from workers.flight.supervisor import SafetyConfig, Supervisor


def random_quaternions(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_frames_round_trip_enu_flu_ned_frd():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(50, 3))
    assert np.allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    assert np.allclose(frames.frd_to_flu(frames.flu_to_frd(v)), v)
    q = random_quaternions(50)
    q = np.where(q[:, 3:] < 0, -q, q)
    back = frames.q_enu_flu_from_ned_frd(frames.q_ned_frd_from_enu_flu(q))
    assert np.allclose(back, q, atol=1e-12)
    # the attitude maps a body vector to the same world vector in both conventions
    for qi, bi in zip(q, v, strict=False):
        world_enu = frames.rotate_xyzw(qi, bi)
        world_ned = frames.rotate_xyzw(frames.q_ned_frd_from_enu_flu(qi), frames.flu_to_frd(bi))
        assert np.allclose(frames.ned_to_enu(world_ned), world_enu)
    # MAVLink's w, x, y, z order
    assert frames.xyzw_to_wxyz([0.1, 0.2, 0.3, 0.9]) == [0.9, 0.1, 0.2, 0.3]
    assert np.allclose(frames.wxyz_to_xyzw([0.9, 0.1, 0.2, 0.3]), [0.1, 0.2, 0.3, 0.9])


def test_known_manoeuvres_keep_their_sign():
    # north is ENU +y and NED +x; up is ENU +z and NED -z
    assert np.allclose(frames.enu_to_ned([0.0, 1.0, 2.0]), [1.0, 0.0, -2.0])
    # level, nose east (ENU yaw 0) reads yaw +90 deg in NED; nose north (ENU yaw +90) reads yaw 0
    assert np.allclose(frames.euler_frd_rpy(frames.q_ned_frd_from_enu_flu([0, 0, 0, 1.0])), [0, 0, math.pi / 2])
    north = [0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)]
    assert np.allclose(frames.euler_frd_rpy(frames.q_ned_frd_from_enu_flu(north)), [0, 0, 0], atol=1e-12)
    # rolling right: FLU roll rate +x lifts the left side (the same p in FRD); pitching nose down is
    # +q in FLU (about the left axis) and -q in FRD (about the right axis); yawing left (CCW seen
    # from above) is +r in FLU, -r in FRD
    assert np.allclose(frames.flu_to_frd([1.0, 0.5, 0.2]), [1.0, -0.5, -0.2])
    # banked 30 deg to the right, nose north: NED roll +30 deg, and the lift leans east
    half = math.radians(30) / 2
    roll_right_flu = frames.quat_multiply_xyzw(north, [math.sin(half), 0, 0, math.cos(half)])  # about forward
    roll, pitch, _ = frames.euler_frd_rpy(frames.q_ned_frd_from_enu_flu(roll_right_flu))
    assert roll == pytest.approx(math.radians(30)) and pitch == pytest.approx(0, abs=1e-12)
    thrust_world = frames.rotate_xyzw(roll_right_flu, [0, 0, 1.0])
    assert thrust_world[0] > 0.4  # ENU +x: east


@pytest.mark.parametrize(("text", "url", "baud"), [
    ("udpin:0.0.0.0:14540", "udpin:0.0.0.0:14540", None),
    ("udp:127.0.0.1:14550", "udpin:127.0.0.1:14550", None),
    ("udpout:10.0.0.2:14550", "udpout:10.0.0.2:14550", None),
    ("tcp:localhost:5760", "tcp:localhost:5760", None),
    ("/dev/ttyACM0:921600", "/dev/ttyACM0", 921600),
    ("/dev/serial/by-id/usb-PX4_FMU_v5-if00", "/dev/serial/by-id/usb-PX4_FMU_v5-if00", 57600),
])
def test_connection_strings_as_mavlink_users_write_them(text, url, baud):
    parsed = parse_connection(text)
    assert parsed.url == url
    if baud is not None:
        assert parsed.baud == baud


@pytest.mark.parametrize(("text", "message"), [
    ("", "a connection string is required"),
    ("udpin:0.0.0.0", "expected udpin:HOST:PORT"),
    ("udpin:0.0.0.0:70000", "port '70000' is not a number in 0..65535"),
    ("udpout:127.0.0.1:0", "needs the peer's port"),
    ("serial:/dev/ttyACM0", "expected one of udpin:HOST:PORT"),
    ("/dev/ttyACM0:1234", "baud rate '1234' is not one of"),
    ("/tmp/ttyACM0:57600", "a serial device is a path under /dev"),
    ("udpin:bad host!:14540", "is not an IP address or host name"),
])
def test_bad_connection_strings_say_why(text, message):
    with pytest.raises(ValueError, match=message):
        parse_connection(text)


def test_fault_schedules_count_from_the_flight_start():
    faults = ActiveFaults(parse_faults('[{"kind": "link_drop", "at_s": 1, "duration_s": 0.5},'
                                       ' {"kind": "weak_battery", "at_s": 2}, {"kind": "motor_failure", "magnitude": 2}]'))
    assert not faults.link_down(100.0)  # nothing before the flight starts
    faults.start_flight(100.0)
    assert not faults.link_down(100.9) and faults.link_down(101.2) and not faults.link_down(101.6)
    assert faults.battery_drop_v(101.9) == 0 and faults.battery_drop_v(102.1) == 3.0
    assert faults.failed_motors(100.0) == {2}
    faults.command(Fault("delay_spike", duration_s=1.0, magnitude=0.3), 105.0)
    assert faults.delay_s(105.5) == 0.3 and faults.delay_s(106.5) == 0.0
    with pytest.raises(ValueError, match="unknown fault 'gremlin'"):
        Fault("gremlin")
    with pytest.raises(ValueError, match="probability"):
        Fault("packet_loss", magnitude=2.0)


def supervisor(**overrides) -> Supervisor:
    return Supervisor(SafetyConfig(**overrides), np.array([-10.0, -10.0, 0.0]), np.array([10.0, 10.0, 6.0]))


def nominal(now: float, **over) -> dict:
    args = {"p_world_m": np.array([0.0, 0.0, 2.0]), "v_world_mps": np.zeros(3), "state_rx_s": now, "state_time_s": now,
            "last_rx_s": now,
            "battery_v": 16.0, "consecutive_misses": 0, "omega_body_radps": np.zeros(3), "rates_cmd_radps": np.zeros(3)}
    return {**args, **over}


def test_supervisor_triggers_and_their_responses():
    s = supervisor()
    assert s.check(10.0, **nominal(10.0)) is None
    assert s.check(10.0, **nominal(10.0, p_world_m=np.array([9.6, 0.0, 2.0]))).reason == "geofence"
    assert s.tripped.response == "hover_land"
    # the first trigger stays
    assert s.check(10.1, **nominal(10.1, battery_v=1.0)).reason == "geofence"
    cases = [
        (dict(p_world_m=np.array([0.0, 0.0, 5.6])), "geofence"),  # the ceiling less the margin
        (dict(v_world_mps=np.array([31.0, 0.0, 0.0])), "speed_limit"),
        (dict(last_rx_s=9.7, state_rx_s=9.7, state_time_s=9.7), "link_loss"),
        (dict(state_rx_s=9.85, state_time_s=9.85), "stale_state"),  # other messages still arrive
        (dict(state_rx_s=9.85, state_time_s=9.85, last_rx_s=9.95), "stale_state"),  # 0.1 s after the last state
        (dict(state_time_s=9.8), "stale_state"),  # a state that arrived just now, measured 0.2 s before
        (dict(consecutive_misses=25), "deadline_misses"),
    ]
    for over, reason in cases:
        assert supervisor().check(10.0, **nominal(10.0, **over)).reason == reason, reason
    # nothing at all for less than the link timeout: not yet a trigger (a short gap of a lossy link)
    assert supervisor().check(10.0, **nominal(10.0, last_rx_s=9.85, state_rx_s=9.85, state_time_s=9.84)) is None
    # a link that went quiet just after a state: a message sent before it, read one poll (20 ms) after
    # the state, is no sign that the link talks without states: link_loss at its timeout, not stale_state
    quiet = dict(state_rx_s=9.88, state_time_s=9.88, last_rx_s=9.9)
    assert supervisor().check(10.0, **nominal(10.0, **quiet)) is None
    assert supervisor().check(10.16, **nominal(10.16, **quiet)).reason == "link_loss"
    assert supervisor(responses={"link_loss": "disarm"}).check(10.0, **nominal(10.0, last_rx_s=9.0)).response == "disarm"
    nan = supervisor().check_command(np.array([0.0, math.nan, 0.0, 0.0]), 1.0)
    assert nan.reason == "controller_nan" and nan.response == "hover_land"
    assert supervisor().trip("kill", "Ctrl-C").response == "disarm"


def test_low_battery_is_debounced():
    s = supervisor(battery_debounce_s=0.3)
    assert s.check(10.0, **nominal(10.0, battery_v=13.0)) is None
    assert s.check(10.2, **nominal(10.2, battery_v=13.0)) is None
    assert s.check(10.25, **nominal(10.25, battery_v=14.0)) is None  # a sag that recovers
    assert s.check(10.3, **nominal(10.3, battery_v=13.0)) is None
    trigger = s.check(10.61, **nominal(10.61, battery_v=13.0))
    assert trigger.reason == "low_battery" and trigger.response == "land"


def test_loss_of_control_is_a_rate_error_held_for_rate_error_s():
    s = supervisor(max_rate_error_radps=7.0, rate_error_s=0.2)
    tumbling = dict(omega_body_radps=np.array([-9.0, 8.0, 0.5]), rates_cmd_radps=np.zeros(3))
    assert s.check(10.0, **nominal(10.0, **tumbling)) is None
    assert s.check(10.1, **nominal(10.1, omega_body_radps=np.array([9.0, 0.0, 0.0]),
                                   rates_cmd_radps=np.array([10.0, 0.0, 0.0]))) is None  # a flip, followed: no error
    assert s.check(10.15, **nominal(10.15, **tumbling)) is None  # the error began again
    assert s.check(10.3, **nominal(10.3, **tumbling)) is None
    trigger = s.check(10.36, **nominal(10.36, **tumbling))
    assert trigger.reason == "loss_of_control" and trigger.response == "disarm" and "210 ms" in trigger.detail
    # a rate step the vehicle has not followed yet, shorter than rate_error_s, is flying
    s = supervisor()
    for i in range(8):  # 80 ms of a 20 rad/s step's error
        assert s.check(10 + 0.01 * i, **nominal(10 + 0.01 * i, omega_body_radps=np.array([-10.0 + 2.5 * i, 0, 0]),
                                                rates_cmd_radps=np.array([10.0, 0, 0]))) is None
    # not checked where the loop gives no command
    assert supervisor(rate_error_s=0.01).check(10.0, **nominal(10.0, rates_cmd_radps=None,
                                                                 omega_body_radps=np.full(3, 20.0))) is None


def test_the_specs_triggers_are_the_supervisors():
    from typing import get_args

    from platform.spec import Trigger
    from workers.flight.supervisor import DEFAULT_RESPONSES, TRIGGERS

    assert set(get_args(Trigger)) == set(TRIGGERS) == set(DEFAULT_RESPONSES)


def test_single_quaternions_take_the_fast_path_to_the_same_result():
    a, b = random_quaternions(20, seed=3), random_quaternions(20, seed=4)
    batched = frames.q_ned_frd_from_enu_flu(frames.quat_multiply_xyzw(a, b))
    single = np.array([frames.q_ned_frd_from_enu_flu(frames.quat_multiply_xyzw(x, y)) for x, y in zip(a, b, strict=True)])
    assert np.allclose(batched, single, atol=1e-12) and np.all(single[:, 3] >= 0)


def test_realtime_scheduling_is_taken_and_given_back_or_says_why_not():
    import os

    from workers.flight.realtime import realtime

    with realtime(0) as got:
        assert got == "off"
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    with realtime(7) as got:
        if got.startswith("SCHED_FIFO"):  # allowed here (CAP_SYS_NICE or an rtprio limit)
            assert got == "SCHED_FIFO 7"
            assert os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 7
        else:  # refused: the thread keeps its scheduler, and the reason is given
            assert got.startswith("refused: ") and len(got) > len("refused: ")
            assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before


def test_the_wake_up_latency_bound_is_held_while_inside_and_given_back_or_says_why_not(tmp_path):
    import os
    import struct

    from workers.flight.realtime import CPU_DMA_LATENCY, cpu_latency

    with cpu_latency(None) as got:
        assert got == "off"
    with cpu_latency(0, tmp_path / "absent") as got:
        assert got.startswith("refused: ") and str(tmp_path / "absent") in got
    stand_in = tmp_path / "qos"  # a plain file takes the write as the kernel's device does
    stand_in.write_bytes(b"")
    with cpu_latency(25, stand_in) as got:
        assert got == "25 us" and struct.unpack("i", stand_in.read_bytes()) == (25,)
    with cpu_latency(0) as got:  # the machine's own device
        if got == "0 us":  # root here: while held, the machine-wide bound the kernel reports is 0
            fd = os.open(CPU_DMA_LATENCY, os.O_RDONLY)
            try:
                assert struct.unpack("i", os.read(fd, 4)) == (0,)
            finally:
                os.close(fd)
        else:
            assert got.startswith("refused: ") and len(got) > len("refused: (/dev/cpu_dma_latency)")


def test_the_realtime_priority_of_a_flight_job_is_validated_and_planned(tmp_path):
    from platform.plan import FlightPlan
    from platform.spec import load_spec
    from sim.errors import BadInputError

    text = "experiment: f\njobs:\n  - kind: flight\n    name: s\n    controller: {name: b, type: baseline}\n"
    (tmp_path / "ok.yaml").write_text(text)
    assert load_spec(tmp_path / "ok.yaml")[0].jobs[0].realtime_priority == 10
    (tmp_path / "bad.yaml").write_text(text + "    realtime_priority: 100\n")
    with pytest.raises(BadInputError, match=r"bad\.yaml:6: jobs\.0\.realtime_priority"):
        load_spec(tmp_path / "bad.yaml")
    old = {"task_id": "s-000", "job": "s", "controller": {}, "env": {}, "rate_hz": 100.0, "max_speed_mps": 30.0,
           "max_time_s": 10.0, "seed": 0}
    assert FlightPlan(**old).realtime_priority == 0  # a plan written before the option flew without it
    assert FlightPlan(**old).cpu_latency_us is None
    assert load_spec(tmp_path / "ok.yaml")[0].jobs[0].cpu_latency_us == 0
    from platform.plan import make_plan

    (tmp_path / "set.yaml").write_text(text + "    cpu_latency_us: 20\n    link_delay_s: 0.03\n")
    (flight,) = make_plan(load_spec(tmp_path / "set.yaml")[0], "f-1").flights  # each value in its own field
    assert (flight.cpu_latency_us, flight.link_delay_s, flight.realtime_priority) == (20, 0.03, 10)
    (tmp_path / "bad.yaml").write_text(text + "    cpu_latency_us: -1\n")
    with pytest.raises(BadInputError, match=r"bad\.yaml:6: jobs\.0\.cpu_latency_us"):
        load_spec(tmp_path / "bad.yaml")


def test_the_vehicle_clock_sees_a_delay_that_arrival_times_hide():
    from workers.flight.driver import VehicleClock

    clock = VehicleClock(drift_per_s=0.0)
    boot = 1000.0  # our clock when the vehicle booted; messages sent every 10 ms, 1-3 ms on the way
    rng = np.random.default_rng(0)
    for i in range(100):
        sent = 5.0 + 0.01 * i
        assert clock.to_local(sent, boot + sent + rng.uniform(0.001, 0.003)) == pytest.approx(boot + sent, abs=0.003)
    sent = 6.0  # a 0.2 s delay spike: the message arrives 0.2 s late, its age says so
    assert (boot + sent + 0.2) - clock.to_local(sent, boot + sent + 0.2) == pytest.approx(0.2, abs=0.003)
    assert clock.to_local(0.0, 1234.5) == 1234.5  # an unstamped message: its arrival
    # a reboot (the vehicle's clock goes back) starts again
    assert clock.to_local(0.5, 2000.0) == pytest.approx(2000.0)
    drifting = VehicleClock(drift_per_s=1e-4)
    drifting.to_local(1.0, 11.0)
    # 100 s later a message 12 ms later than the first one was: 10 ms of it is the allowed drift
    assert 111.012 - drifting.to_local(101.0, 111.012) == pytest.approx(0.002, abs=1e-5)


def test_preflight_checks():
    s = supervisor()
    ok = dict(link_alive=True, battery_v=16.0, p_world_m=np.array([0.0, 0.0, 1.0]), first_call_s=0.001, period_s=0.01)
    assert s.preflight(**ok) == []
    problems = s.preflight(**{**ok, "link_alive": False, "battery_v": 13.5, "p_world_m": np.array([20.0, 0, 1]),
                              "first_call_s": 0.009})
    assert [p.split(":")[0].split(" ")[0] for p in problems] == ["link", "battery", "position", "controller"]
    assert s.preflight(**{**ok, "battery_v": math.nan})  # no battery reading is no battery
    # stale_state_s (0.1 s) under three loop periods: a message read a poll late would look like a
    # link that talks without states
    (slow,) = s.preflight(**{**ok, "period_s": 0.04})
    assert slow.startswith("safety.stale_state_s: 100 ms is under three loop periods (120 ms)"), slow
    assert s.preflight(**{**ok, "period_s": 0.033}) == []


def test_the_watchdog_trips_a_stalled_call_from_its_own_thread():
    s = supervisor(stall_s=0.05)
    busy = {"since": None}
    tripped = []
    s.start_watchdog(lambda: busy["since"], lambda trigger: tripped.append((trigger, time.monotonic())))
    try:
        time.sleep(0.1)
        assert not tripped  # idle between calls is no stall
        busy["since"] = time.monotonic()
        time.sleep(0.2)  # the "controller" is stuck; the loop could not react
    finally:
        s.stop_watchdog()
    (trigger, when), = tripped
    assert trigger.reason == "controller_stall"
    assert 0.05 <= when - busy["since"] <= 0.05 + 0.05  # stall_s + the 10 ms poll (+ a loaded machine's slack)


KEPT_POLICY = "examples/policies/split_s_race_4s.pt"  # trained at 50 Hz, 8 substeps


@pytest.mark.parametrize(("loop_hz", "controller_hz", "every"),
                         [(100.0, 50.0, 2), (100.0, 100.0, 1), (50.0, 50.0, 1), (120.0, 40.0, 3), (300.0, 100.0, 3),
                          (1000.0, 50.0, 20)])
def test_a_policy_is_evaluated_every_kth_cycle_of_the_loop(loop_hz, controller_hz, every):
    from workers.flight.rates import controller_every

    assert controller_every(loop_hz, controller_hz) == every


@pytest.mark.parametrize(("loop_hz", "controller_hz"), [(100.0, 30.0), (75.0, 50.0), (50.0, 100.0), (100.0, 0.0)])
def test_a_loop_rate_that_is_not_a_whole_multiple_of_the_policys_is_refused_naming_both(loop_hz, controller_hz):
    from sim.errors import BadInputError
    from workers.flight.rates import controller_every

    with pytest.raises(BadInputError, match=rf"{loop_hz:g} Hz.*{controller_hz:g} Hz"):
        controller_every(loop_hz, controller_hz)


def test_the_bookkeeping_of_a_100_hz_loop_with_a_50_hz_policy_counts_loop_cycles():
    """The env of the session's race bookkeeping: the loop's control_hz (time, lap times, delay line
    in loop cycles), the policy's observation (its frame and extras); the policy every second cycle."""
    import torch

    from controllers.rl.controller import RLController
    from sim.config import RacingConfig
    from sim.env import RacingEnv
    from sim.quadrotor import history_length
    from workers.flight.rates import loop_config
    from workers.flight.session import measured_race_step

    job = RacingConfig.model_validate({"track": "split_s", "laps": 1, "physics": {"control_hz": 100, "delay_s": 0.04}})
    policy = RLController.from_checkpoint(KEPT_POLICY)
    flown = policy.fly_config(job)
    assert (flown.physics.control_hz, flown.physics.substeps) == (50.0, 8)  # what the policy was trained at
    config, every = loop_config(job, flown, 100.0)
    assert every == 2
    assert config.physics == job.physics and config.physics.control_hz == 100.0
    assert config.observation == flown.observation and "last_action" in config.observation.extras
    env = RacingEnv(config, num_envs=1, seed=0)
    assert env.rules.control_dt_s == 0.01 and env.history == history_length(0.04, 0.01) == 5
    env.reset(seed=0)
    quad, race = env.state, env.race
    held = torch.tensor([[0.1, -0.2, 0.3, -0.4]])
    for _ in range(100):  # one second of a still vehicle at 100 Hz: 100 cycles, 1.0 s of race time
        out = measured_race_step(env.rules, env.params, quad, race, held, quad)
        quad, race = out.quad, out.race
    assert int(race.steps[0]) == 100 and float(race.t_s[0]) == pytest.approx(1.0)
    assert torch.equal(out.observation[0, -4:], held[0])  # last_action: the held action, the policy's own


def test_a_flight_job_whose_rate_is_not_a_multiple_of_its_policys_is_refused_at_plan_time(tmp_path):
    from platform.plan import make_plan
    from platform.spec import load_spec
    from sim.errors import BadInputError

    text = ("experiment: f\ntrack: split_s\njobs:\n  - kind: flight\n    name: s\n"
            f"    controller: {{name: p, policy: {{checkpoint: {KEPT_POLICY}}}}}\n    rate_hz: {{rate}}\n")
    for rate in (50, 100, 200):
        (tmp_path / "ok.yaml").write_text(text.replace("{rate}", str(rate)))
        spec, data = load_spec(tmp_path / "ok.yaml")
        assert make_plan(spec, "f-1", data=data, source="ok.yaml").flights[0].rate_hz == rate
    (tmp_path / "bad.yaml").write_text(text.replace("{rate}", "75"))
    spec, data = load_spec(tmp_path / "bad.yaml")
    with pytest.raises(BadInputError, match=r"bad\.yaml:7: jobs\.0\.rate_hz: controller 'p': .*75 Hz.*50 Hz"):
        make_plan(spec, "f-1", data=data, source="bad.yaml")


def test_the_link_delay_of_a_flight_job_is_validated_and_planned(tmp_path):
    from platform.plan import make_plan
    from platform.spec import load_spec
    from sim.errors import BadInputError

    text = "experiment: f\njobs:\n  - kind: flight\n    name: s\n    controller: {name: b, type: baseline}\n"
    (tmp_path / "ok.yaml").write_text(text + "    link_delay_s: 0.035\n")
    spec = load_spec(tmp_path / "ok.yaml")[0]
    assert spec.jobs[0].link_delay_s == 0.035
    (tmp_path / "bad.yaml").write_text(text + "    link_delay_s: -0.01\n")
    with pytest.raises(BadInputError, match=r"bad\.yaml:6: jobs\.0\.link_delay_s"):
        load_spec(tmp_path / "bad.yaml")
    (flight,) = make_plan(spec, "f-1").flights
    assert flight.link_delay_s == 0.035


def test_the_setpoint_stream_goes_on_while_an_acknowledgement_is_awaited():
    """A lost COMMAND_ACK waits ack_timeout_s (1 s), longer than a vehicle in OFFBOARD waits for
    setpoints (PX4's COM_OF_LOSS_T, 0.5 s in the virtual drone): the offboard sequence's keep-alive
    runs every 20 ms meanwhile (a CI run lost its vehicle to LAND on a lossy link without it)."""
    from workers.flight.driver import CommandFailed, MavlinkDriver

    driver = MavlinkDriver("udpin:127.0.0.1:0", collective_max_mps2=30.0, ack_timeout_s=0.3, retries=2)
    calls: list[float] = []
    try:
        with pytest.raises(CommandFailed, match="no COMMAND_ACK in 2 x 0.3 s"):
            driver.arm(keep_alive=lambda: calls.append(time.monotonic()))
    finally:
        driver.close()
    assert len(calls) >= 20, len(calls)  # 0.6 s of waiting
    assert max(np.diff(calls)) < 0.1, max(np.diff(calls))  # never a gap a vehicle would notice


@pytest.mark.parametrize("observer", [False, True], ids=["policy", "mpc-observer"])
def test_the_compiled_loop_step_compiles_in_the_warm_up_and_never_in_the_loop(observer):
    """The loop's bookkeeping (session.loop_step: the motor observer and the race's step, one compiled
    function) is compiled during warm_up, on inputs laid out as the loop's are; in the loop, a new
    layout (strides, inference tensors) would be a recompile of ~30 s in the first cycles. Traced
    with Dynamo's "eager" backend (its guards, no Inductor): a recompile after the warm-up raises."""
    import functools

    import torch
    import torch._dynamo

    from sim import task
    from sim.config import RacingConfig
    from sim.env import RacingEnv
    from sim.quadrotor import clip_command
    from workers.flight.driver import VehicleState
    from workers.flight.observer import MotorObserver
    from workers.flight.session import inference_copy, loop_step, measurement, newest_command, warm_up

    env = RacingEnv(RacingConfig.model_validate({"track": "split_s", "physics": {"control_hz": 100}}), num_envs=1, seed=0)
    env.reset(seed=0)
    motors = MotorObserver.for_drone(env.drone, delay_s=0.06, period_s=0.01) if observer else None

    class Still:
        def act(self, inputs):
            return torch.zeros(1, 4)

    torch._dynamo.reset()
    try:
        step = torch.compile(functools.partial(loop_step, env.rules, motors), dynamic=False, backend="eager")
        warm_up(step, Still(), env.params, env.state, env.race, 5)
        with torch.inference_mode(), torch._dynamo.config.patch(error_on_recompile=True):
            quad, race = inference_copy(env.state), inference_copy(env.race)  # as Loop.run begins
            last_action, command = torch.zeros(1, 4), newest_command(quad)
            start = [t[0].double().numpy() for t in env.state[:4]]
            for k in range(6):  # the vehicle's state as the driver has it: numpy, moving 1 cm a cycle
                state = VehicleState(start[0] + 0.01 * k, *start[1:])
                out = step(env.params, quad, race, last_action, measurement(state, quad.p_world_m.dtype), command)
                quad, race = out.quad, out.race
                last_action = torch.full((1, 4), 0.1 * k).clamp(-1, 1)  # a controller's own command from here on
                command = clip_command(env.params, task.action_to_command(env.params, last_action))
        assert float(quad.p_world_m[0, 0]) == pytest.approx(float(env.state.p_world_m[0, 0]) + 0.05, abs=1e-5)
    finally:
        torch._dynamo.reset()
