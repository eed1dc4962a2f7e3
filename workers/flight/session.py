"""Flight sessions: a controller flies a vehicle over MAVLink in real time, under a safety supervisor.

    summary = run_flight(flight, storage_root, experiment_id, policies)

One cycle every 1 / rate_hz seconds of wall clock: read the vehicle's state (workers.flight.driver),
advance the race's bookkeeping on the measured positions (sim.race.race_step with the vehicle as
its physics: gates, laps, crashes exactly as in simulation), let the supervisor check it, compute
the command (policy, MPC, scripted pilot), send it, and log the row like any rollout (kind
``flight``, through datasets.sim_source.RolloutLogger, measured time) with the loop's own signals
(loop time, jitter, link latency, state age, missed deadline, controller evaluated). A policy
trained at a lower rate than the loop's is evaluated every k-th cycle, its command held in between
(workers.flight.rates); everything else runs every cycle. The session ends on finishing the
laps, the time limit, or a supervisor trigger (workers.flight.supervisor), whose response (hover
then land, land, disarm) the autopilot flies while the session keeps logging; the trigger is a
``failsafe`` race event and the summary names it. ``drone.driver: virtual`` starts the virtual
drone process (workers.flight.virtual_drone) on a free UDP port of 127.0.0.1, unless a connection
names one already running. Run as a Ray task holding ``{"arena": 1}``, never retried.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from controllers.base import ControllerInput
from controllers.human.sticks import StickLostError
from controllers.registry import CONTROLLERS
from datasets.provenance import code_version
from datasets.storage import Storage
from sim import task
from sim.config import RacingConfig
from sim.env import RacingEnv
from sim.errors import LinkLostError
from sim.quadrotor import QuadState, clip_command
from sim.race import race_step
from sim.task import CrashReason
from workers.evaluate import controller_type, local_policies, make_controller, node_id, rollout_logger
from workers.flight.driver import CommandFailed, MavlinkDriver, VehicleState
from workers.flight.mavlink_io import bound_port
from workers.flight.observer import MotorObserver
from workers.flight.rates import loop_config
from workers.flight.realtime import cpu_latency, realtime
from workers.flight.supervisor import SafetyConfig, Supervisor, Trigger

log = logging.getLogger(__name__)

MEASURED_SIGNALS = ("position_m", "velocity_mps", "orientation_xyzw", "body_rates_radps", "battery_voltage_v",
                    "battery_current_a")
"""What a flight's vehicle gives (the rest of a model's signals, motor thrusts, are not measured)."""
LINK_DELAY_S = 0.02
"""The link's delay a flight's controllers predict through by default (platform.spec.FlightJob.link_delay_s)."""
LOOP_SIGNALS = ("loop_time_ms", "loop_jitter_ms", "link_latency_ms", "state_age_ms", "deadline_missed",
                "controller_evaluated", "log_time_ms")


@dataclass
class Sample:
    """One row's measured state: the QuadState the race and the controller see, plus the battery."""

    quad: QuadState
    battery_voltage_v: float
    battery_current_a: float


def measured_telemetry(params: object, sample: Sample) -> dict[str, torch.Tensor]:
    q = sample.quad
    return {"position_m": q.p_world_m, "velocity_mps": q.v_world_mps, "orientation_xyzw": q.q_world_from_body_xyzw,
            "body_rates_radps": q.omega_body_radps, "battery_voltage_v": torch.tensor([sample.battery_voltage_v]),
            "battery_current_a": torch.tensor([sample.battery_current_a])}


def measurement(state: VehicleState, dtype: torch.dtype) -> torch.Tensor:
    """[1, 13] the measured position, velocity, attitude (xyzw) and body rates, one tensor: one
    conversion a cycle (each small torch call costs tens of microseconds after the loop's sleep)."""
    packed = np.concatenate((state.p_world_m, state.v_world_mps, state.q_world_from_body_xyzw, state.omega_body_radps))
    return torch.as_tensor(packed, dtype=dtype)[None]


def quad_of(measured: torch.Tensor, previous: QuadState, command: torch.Tensor,
            motors: MotorObserver | None = None) -> QuadState:
    """The measured state ``measured`` [1, 13] (:func:`measurement`) as a QuadState, the command
    history shifted by the command sent last cycle (model-based controllers read it); motor thrusts
    (not measured) estimated by ``motors`` (workers.flight.observer) from the measured rates and the
    command that acted, or kept from before without one. Tensors only: compiled with the loop step."""
    history = torch.cat((command[:, None, :].to(measured.dtype), previous.command_history[:, :-1]), 1)
    # copies, not views of the [1, 13]: a fresh [1, 3]'s strides whatever made the state (a compiled
    # loop step guards on strides, and recompiled in the loop for a view's)
    p, v, q, omega = (measured[:, a:b].clone(memory_format=torch.contiguous_format) for a, b in ((0, 3), (3, 6), (6, 10), (10, 13)))
    thrust = previous.motor_thrust_n.clone() if motors is None else motors.update(previous.motor_thrust_n, omega, history)
    return QuadState(p, v, q, omega, thrust, history)


def measured_quad(state: VehicleState, previous: QuadState, command: torch.Tensor,
                  motors: MotorObserver | None = None) -> QuadState:
    """:func:`quad_of` of the vehicle's state."""
    return quad_of(measurement(state, previous.p_world_m.dtype), previous, command, motors)


def newest_command(quad: QuadState) -> torch.Tensor:
    """[1, 4] a copy of the delay line's newest command, with the strides of a fresh [1, 4] (a view's
    row stride is the line's: a compiled loop step guards on it, and recompiled in the first cycle
    that held a command of the controller's own)."""
    return quad.command_history[:, 0].clone(memory_format=torch.contiguous_format)


def measured_race_step(rules: object, params: object, quad: QuadState, race: object, action: torch.Tensor,
                       measured: QuadState) -> object:
    """The race's step with the vehicle as its physics: gates, laps and crashes from measured positions."""
    return race_step(rules, lambda _p, _q, _c: measured, params, quad, race, action)


def loop_step(rules: object, motors: MotorObserver | None, params: object, quad: QuadState, race: object,
              action: torch.Tensor, measured: torch.Tensor, command: torch.Tensor) -> object:
    """A cycle's bookkeeping in one function (one compiled call where the flight compiles): the
    measured state [1, 13] as a QuadState with the observer's thrusts, then the race's step on it.
    Eager, the observer's ~100 small torch ops cost 0.65-0.9 ms a cycle on the 2-vCPU machine."""
    return measured_race_step(rules, params, quad, race, action, quad_of(measured, quad, command, motors))


class VirtualDroneProcess:
    """``python -m workers.flight.virtual_drone`` sending to our port; stopped by its PID."""

    def __init__(self, port: int, env: RacingConfig, drone: dict[str, Any], events: Path, seed: int) -> None:
        virtual = drone.get("virtual") or {}
        cmd = [sys.executable, "-m", "workers.flight.virtual_drone", "--connection", f"udpout:127.0.0.1:{port}",
               "--track", str(env.track), "--drone", env.drone, "--model", virtual.get("model") or env.model,
               "--rate-hz", str(virtual.get("rate_hz", 100.0)),
               # the simulated vehicle's actuation delay: the env's (what its controllers were built
               # for), unless the spec names another; the link adds its own on top
               "--delay-s", str(float(env.physics.delay_s if virtual.get("delay_s") is None else virtual["delay_s"])),
               "--faults", json.dumps(virtual.get("faults", [])),
               "--events", str(events), "--seed", str(seed), "--parent-pid", str(__import__("os").getpid()),
               "--land-speed-mps", str(virtual.get("land_speed_mps", 1.0)),
               "--offboard-loss-s", str(virtual.get("offboard_loss_s", 0.5)),
               "--realtime-priority", str(int(drone.get("realtime_priority", 0)))]
        events.parent.mkdir(parents=True, exist_ok=True)
        # its own session: a terminal's Ctrl-C (SIGINT to the whole foreground group) stops the
        # flight through its kill trigger, not the vehicle; the session stops it by PID, and it stops
        # by itself when its parent is gone (--parent-pid)
        self.process = subprocess.Popen(cmd, cwd=Path(__file__).resolve().parents[2], stdout=subprocess.DEVNULL,
                                        stderr=events.with_suffix(".stderr").open("w"), start_new_session=True)
        self.pid = self.process.pid

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def safety_config(flight: dict[str, Any]) -> SafetyConfig:
    safety = dict(flight.get("safety") or {})
    fields = SafetyConfig.__dataclass_fields__
    return SafetyConfig(**{k: v for k, v in safety.items() if k in fields})


def run_flight(flight: dict[str, Any], storage_root: str, experiment_id: str, policies: dict[str, str]) -> dict[str, Any]:
    """Fly one session, log and index it; returns its summary (outcome, laps, failsafe, loop figures)."""
    from datasets.indexer import index_run, publish_run

    torch.set_num_threads(1)
    store = Storage.open(storage_root)
    root = store.local
    if store.remote and CONTROLLERS.get(controller_type(flight["controller"])).plan_ahead is not None:
        store.pull("references")  # what the job's plan-ahead step made (workers.planning)
    summary = fly_session(flight, root, experiment_id, local_policies(store, policies))
    if summary.get("logged"):
        summary["rows_indexed"] = index_run(root, experiment_id, flight["task_id"]).telemetry_rows
        publish_run(store, experiment_id, flight["task_id"])
    return summary


def kill_file(root: Path, experiment_id: str, task_id: str) -> Path:
    """Touch it to stop a running session (the kill switch's command form): ``<root>/experiments/<id>/kill/<task>``."""
    return Path(root) / "experiments" / experiment_id / "kill" / task_id


def fly_session(flight: dict[str, Any], root: Path, experiment_id: str, policies: dict[str, str]) -> dict[str, Any]:
    """The session itself (no Ray, no index): connect, check, fly, respond, log."""
    drone = dict(flight.get("drone") or {"driver": "virtual"})
    config = safety_config(flight)
    env_config = RacingConfig.model_validate(flight["env"])
    run_dir = root / "logs" / experiment_id / flight["task_id"]
    started_unix_s = time.time()
    virtual = None
    # the link's settings where the spec gives them (platform.spec.DroneDriver), else the driver's defaults
    link = {arg: drone[key] for key, arg in (("ack_timeout_s", "ack_timeout_s"), ("command_retries", "retries")) if key in drone}
    driver = MavlinkDriver(drone.get("connection") or "udpin:127.0.0.1:0", autopilot=drone.get("autopilot", "px4"),
                           collective_max_mps2=math.nan, hover_thrust=drone.get("hover_thrust"), **link)
    summary: dict[str, Any] = {"task_id": flight["task_id"], "job": flight["job"], "controller": flight["controller"]["name"],
                               "driver": drone.get("driver", "virtual"), "laps_s": [], "steps": 0, "deadline_misses": 0,
                               "failsafe": None, "logged": False, "node_id": node_id(), "started_unix_s": started_unix_s}
    try:
        if drone.get("driver", "virtual") == "virtual" and not drone.get("connection"):
            # started first: its few seconds of start-up overlap the controller's build and warm-up
            virtual = VirtualDroneProcess(bound_port(driver.conn), env_config,
                                          {**drone, "realtime_priority": flight.get("realtime_priority", 0)},
                                          run_dir / "virtual_drone.jsonl", flight["seed"])
            summary["virtual_drone_pid"] = virtual.pid
        build, flown = make_controller(flight["controller"], env_config, policies, root / "references")
        # the loop (and the race's bookkeeping) at the job's rate; a policy at its trained rate, every
        # k-th cycle (refused unless k is whole)
        loop_hz = float(flight.get("rate_hz") or env_config.physics.control_hz)
        env_config, every = loop_config(env_config, flown, loop_hz)
        # what model-based controllers predict through: the vehicle's delay (the env's, which the
        # virtual drone flies) plus the link's (the state's age, the command's way to the vehicle)
        delay_s = env_config.physics.delay_s + float(flight.get("link_delay_s", LINK_DELAY_S))
        env_config = env_config.model_copy(update={"physics": env_config.physics.model_copy(update={"delay_s": delay_s})})
        summary.update(rate_hz=loop_hz, controller_rate_hz=flown.physics.control_hz, controller_every=every,
                       controller_delay_s=delay_s)
        env = RacingEnv(env_config, num_envs=1, seed=flight["seed"])
        try:
            controller = build(env)
        except StickLostError as lost:  # a human pilot's joystick is not there: nothing takes off
            summary.update(outcome="preflight_failed", preflight=[f"pilot sticks: {lost.reason}"], stop_reason=lost.reason)
            return summary
        try:
            return _fly_with(controller, flight, env, driver, drone, config, root, experiment_id, summary, every)
        finally:
            _close_controller(controller, root, experiment_id, flight["task_id"], summary)
    finally:
        summary.setdefault("outcome", "aborted")
        summary["ended_unix_s"] = time.time()
        driver.close()
        if virtual is not None:
            virtual.stop()
        summary["link_texts"] = driver.texts[-10:]


def _close_controller(controller: object, root: Path, experiment_id: str, task_id: str, summary: dict[str, Any]) -> None:
    """A human pilot's sticks, saved beside the session's MCAP file, then its device and window closed."""
    save_recording = getattr(controller, "save_recording", None)
    if save_recording is not None:
        path = save_recording(root / "logs" / experiment_id / task_id / "session.sticks.csv")
        summary["sticks_file"] = "" if path is None else str(path)
    close = getattr(controller, "close", None)
    if close is not None:
        close()


def _fly_with(controller: object, flight: dict[str, Any], env: RacingEnv, driver: MavlinkDriver, drone: dict[str, Any],
              config: SafetyConfig, root: Path, experiment_id: str, summary: dict[str, Any],
              every: int = 1) -> dict[str, Any]:
    """Warm up, check, connect and fly ``controller`` (fly_session's part once the controller exists),
    evaluated every ``every`` cycles of the loop."""
    summary["controller"] = controller.name
    kind = controller_type(flight["controller"])
    period_s = env.control_dt_s  # the loop's: the job's rate_hz (a policy's own rate is every x this)
    obs = env.reset(seed=flight["seed"])
    params, quad0, race = env.params, env.state, env.race
    driver.collective_max_mps2 = float(params.collective_max_mps2[0])
    supervisor = Supervisor(config, env.track.arena_min_m.double().numpy(), env.track.arena_max_m.double().numpy())
    # the rotor thrusts' estimate, for a controller that reads them (controllers.base: the MPCs'
    # model has them as state); not measured, and left as they were for the others
    motors = MotorObserver.for_drone(env.drone, delay_s=env.config.physics.delay_s, period_s=period_s,
                                     dtype=env.state.p_world_m.dtype) if getattr(controller, "uses_motor_state", False) else None
    race_fn = functools.partial(loop_step, env.rules, motors)
    if flight.get("compile"):
        race_fn = torch.compile(race_fn, dynamic=False)
    # warm-up on the simulated start while the link comes up, through the loop's own calls (so a
    # compiled policy or bookkeeping compiles here, for the inputs the loop gives it, not in the
    # first cycle); then once more on the measured state, timed for the pre-flight check
    try:
        warm_up(race_fn, controller, params, quad0, race, int(flight.get("warmup_calls", 5)))
    except StickLostError as lost:
        summary.update(outcome="preflight_failed", preflight=[f"pilot sticks: {lost.reason}"], stop_reason=lost.reason)
        return summary
    try:
        driver.wait_heartbeat(drone.get("connect_timeout_s", 30.0))
        link_alive = True
    except LinkLostError:
        link_alive = False
    state = driver.state
    quad = measured_quad(state, quad0, quad0.command_history[:, 0]) if state.complete else quad0
    inputs = ControllerInput(_observe(env, quad, race), quad, race.next_gate, race.t_s)
    timed = []
    try:
        with torch.inference_mode():  # the first calls on the measured state; their median is checked,
            for _ in range(5):        # so one preemption of a busy machine does not ground the flight
                t0 = time.perf_counter()
                controller.act(inputs)
                timed.append(time.perf_counter() - t0)
    except StickLostError as lost:
        summary.update(outcome="preflight_failed", preflight=[f"pilot sticks: {lost.reason}"], stop_reason=lost.reason)
        return summary
    controller.reset()
    first_call_s = float(np.median(timed))
    problems = supervisor.preflight(link_alive=link_alive, battery_v=state.battery_voltage_v, p_world_m=state.p_world_m,
                                    first_call_s=first_call_s, period_s=period_s)
    summary["first_call_ms"], summary["first_calls_ms"] = timed[0] * 1e3, [round(t * 1e3, 3) for t in timed]
    if problems:
        summary.update(outcome="preflight_failed", preflight=problems, ended_unix_s=time.time())
        return summary
    logger = rollout_logger(root, experiment_id, flight["task_id"], ["session"], env, controller, kind="flight",
                            controller_type=kind, seeds=[flight["seed"]], attachments_json=json.dumps(flight, indent=1),
                            code=code_version(flight), state_signals=MEASURED_SIGNALS, telemetry=measured_telemetry,
                            loop_signals=LOOP_SIGNALS, flush_every_s=0.25)
    summary["logged"] = True
    loop = Loop(flight, env, controller, driver, supervisor, logger, config, period_s,
                kill_file(root, experiment_id, flight["task_id"]), summary, race_fn, every)
    live = _live_server(flight.get("live") or {}, logger, env.track.spec, loop.session_ns)
    try:
        hover = float(quad0.command_history[0, 0, 0])
        driver.start_offboard(hover, stream_s=drone.get("setpoint_stream_s", 0.5),
                              timeout_s=drone.get("offboard_timeout_s", 5.0))
        with cpu_latency(flight.get("cpu_latency_us")) as latency, \
                realtime(int(flight.get("realtime_priority", 0))) as scheduling:  # the loop and its watchdog
            summary["scheduling"], summary["cpu_latency"] = scheduling, latency
            loop.run(quad, race, obs)
    finally:
        logger.close()
        if live is not None:
            live.stop()
    return summary


def inference_copy(fields: tuple) -> tuple:
    """A NamedTuple of tensors as inference tensors (made under inference_mode, as the loop's are):
    a compiled step guards on the difference, and would recompile in the loop's first cycles."""
    with torch.inference_mode():
        return type(fields)(*(t.clone() for t in fields))


def warm_up(race_fn: object, controller: object, params: object, quad0: QuadState, race: object, calls: int) -> None:
    """The loop's sequence on a still vehicle: measured states as the loop builds them, the race
    step, the controller on its observation, its clipped action into the next step."""
    hold = VehicleState(*(t[0].double().numpy() for t in quad0[:4]))
    command = newest_command(quad0)
    with torch.inference_mode():
        quad0, race, action = inference_copy(quad0), inference_copy(race), torch.zeros(1, 4)
        quad, command = measured_quad(hold, quad0, command), command.clone()
        for _ in range(max(calls, 3)):
            out = race_fn(params, quad, race, action, measurement(hold, quad.p_world_m.dtype), command)
            action = controller.act(ControllerInput(out.observation, out.quad, out.race.next_gate, out.race.t_s)).clamp(-1, 1)
            quad, race = out.quad, out.race


def _observe(env: RacingEnv, quad: QuadState, race: object) -> torch.Tensor:
    from sim.race import observe

    return observe(env.rules, quad, race)


def _live_server(live: dict[str, Any], logger: object, track: object, now_ns: Callable[[], int]) -> object | None:
    """foxglove-sdk's WebSocket server on the session file's context: the same channels, live.

    foxglove-sdk sends a client only what is logged after it subscribed (0.30 keeps no backlog of
    past messages), and the file logs the static gate scene once, before the flight. So the view
    has its own ``/track/gates`` channel (datasets.writer.LIVE_ONLY: never written to the file),
    and logs the scene on it each time a client subscribes to it (the server's listener), whenever
    that client connected, at the session's time (``now_ns``: the file's clock)."""
    if not live.get("enabled", False):
        return None
    import foxglove
    from foxglove.websocket import ServerListener

    from datasets.contract import TOPICS
    from datasets.writer import LIVE_ONLY, gate_scene

    context = logger.writer.context(0)
    scene = gate_scene(track)
    gates = foxglove.channels.SceneUpdateChannel(TOPICS["gates"], context=context, metadata=LIVE_ONLY)

    class GatesOnSubscribe(ServerListener):
        def on_subscribe(self, client: object, channel: object) -> None:
            if channel.id == gates.id():
                gates.log(scene, log_time=now_ns())

    # the listener (which holds the channel) lives as long as the server
    return foxglove.start_server(name="drone-racing flight", host=live.get("host", "127.0.0.1"),
                                 port=int(live.get("port", 8765)), context=context, server_listener=GatesOnSubscribe())


class Loop:
    """The real-time loop and the failsafe phase of one session (fields: its parts)."""

    def __init__(self, flight: dict[str, Any], env: RacingEnv, controller: object, driver: MavlinkDriver,
                 supervisor: Supervisor, logger: object, config: SafetyConfig, period_s: float, kill_path: Path,
                 summary: dict[str, Any], race_fn: object, every: int = 1) -> None:
        self.race_fn = race_fn
        self.every = every
        """The controller is evaluated every ``every``-th cycle, its command held in between (a policy
        trained at loop rate / every, workers.flight.rates); 1: every cycle."""
        self.flight, self.env, self.controller, self.driver = flight, env, controller, driver
        self.supervisor, self.logger, self.config, self.period_s = supervisor, logger, config, period_s
        self.kill_path, self.summary = kill_path, summary
        self.params = env.params
        self.busy_since: float | None = None
        self.started: float | None = None
        self.interrupted_s: float | None = None
        """When Ctrl-C (SIGINT, or Ray's cancellation) last came."""
        self.response_sent_s: float | None = None
        self.laps: list[float] = []
        self.present = getattr(controller, "present", None)
        """A human pilot's view (controllers.human): drawn after each command is sent, never before."""

    def session_ns(self) -> int:
        """The session's time now, as the file's rows count it (0 before the loop starts)."""
        return 0 if self.started is None else int((time.monotonic() - self.started) * 1e9)

    # -- Ctrl-C and job cancellation: a flag the loop reads, never an exception in the middle of a cycle --

    def _catch_sigint(self) -> object:
        def on_sigint(signum: int, frame: object) -> None:
            self.interrupted_s = time.monotonic()

        try:
            return signal.signal(signal.SIGINT, on_sigint)
        except ValueError:  # not the main thread: KeyboardInterrupt is caught where it lands instead
            return None

    @staticmethod
    def _restore_sigint(previous: object) -> None:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)

    # -- the watchdog's response, from its thread ------------------------------------------------------

    def _respond_now(self, trigger: Trigger) -> None:
        try:
            first = "hold" if trigger.response == "hover_land" else trigger.response
            if first == "disarm":
                self.driver.disarm(wait=False)
            else:
                self.driver.set_mode(first, wait=False)
            self.response_sent_s = time.monotonic()
        except Exception:  # noqa: BLE001 - the loop's own response follows
            log.exception("watchdog response failed")

    def run(self, quad: QuadState, race: object, obs: torch.Tensor) -> None:
        driver, supervisor = self.driver, self.supervisor
        period, params = self.period_s, self.params
        started = time.monotonic()
        self.started = started
        deadline = started
        max_time_s = float(self.flight["max_time_s"])
        misses = consecutive = cycles = calls = 0
        log_s = math.nan  # the previous cycle's logging (after its loop time was taken), logged in this row
        every = self.every
        outcome = None
        supervisor.start_watchdog(lambda: self.busy_since, self._respond_now)
        previous_handler = self._catch_sigint()
        grad = torch.inference_mode()  # no autograd bookkeeping: a third of an eager step's overhead
        grad.__enter__()
        quad, race = inference_copy(quad), inference_copy(race)
        last_action, command = torch.zeros(1, 4), newest_command(quad)
        dtype = quad.p_world_m.dtype
        try:
            while outcome is None:
                info = None
                cycle_start = jitter_s = 0.0
                evaluated = 0
                try:
                    now = time.monotonic()
                    if now < deadline:
                        time.sleep(deadline - now)
                    cycle_start = time.monotonic()
                    jitter_s = cycle_start - deadline
                    state = driver.poll()
                    polled = time.monotonic()
                    out = self.race_fn(params, quad, race, last_action, measurement(state, dtype), command)
                    quad, race, obs, info = out.quad, out.race, out.observation, out.info
                    if bool(info.lap_completed[0] & info.lap_timed[0]):
                        self.laps.append(float(info.lap_time_s[0]))
                    trigger = supervisor.check(cycle_start, p_world_m=state.p_world_m, v_world_mps=state.v_world_mps,
                                               state_rx_s=state.state_rx_s, state_time_s=state.state_time_s,
                                               last_rx_s=driver.last_rx_s,
                                               battery_v=state.battery_voltage_v, consecutive_misses=consecutive,
                                               omega_body_radps=state.omega_body_radps,
                                               rates_cmd_radps=command[0, 1:].double().numpy())
                    crash = int(info.crash_reason[0])
                    if crash and trigger is None:
                        trigger = supervisor.trip("crash", CrashReason(crash).label, cycle_start)
                    if self.interrupted_s is not None:
                        trigger = supervisor.trip("kill", "Ctrl-C or job cancellation", self.interrupted_s)
                    if cycles % 5 == 0 and self.kill_path.exists():
                        trigger = supervisor.trip("kill", f"kill command ({self.kill_path.name})", cycle_start)
                    action = None
                    flying = trigger is None and not bool(info.success[0])
                    if flying and cycles % every == 0:  # the controller's cycle (a slower policy: every k-th)
                        evaluated = 1
                        calls += 1
                        self.busy_since = time.monotonic()
                        try:
                            action = self.controller.act(ControllerInput(obs, quad, race.next_gate, race.t_s))
                        except StickLostError as lost:  # a human pilot's sticks: unplugged, frozen, garbage, ended
                            trigger = supervisor.trip("stick_lost", lost.reason)
                        except Exception as exc:  # noqa: BLE001 - any controller failure is the supervisor's
                            trigger = supervisor.trip("controller_error", f"{type(exc).__name__}: {exc}")
                        finally:
                            self.busy_since = None
                        trigger = supervisor.tripped or trigger  # the watchdog may have tripped meanwhile
                        if trigger is None:
                            trigger = supervisor.check_command(action.detach().numpy()[0], time.monotonic())
                        if trigger is None:
                            # held until the controller's next cycle: the command the vehicle flies, and
                            # the observation's last_action, are the policy's own, as in training
                            last_action = action.clamp(-1, 1)
                            command = clip_command(params, task.action_to_command(params, last_action))
                    if flying and trigger is None:  # every cycle: the new command or the held one
                        c = command[0].double().numpy()
                        driver.send_rates(float(c[0]), c[1:])
                        if self.present is not None:  # a human pilot's view, drawn after the command is sent
                            try:
                                self.present(ControllerInput(obs, quad, race.next_gate, race.t_s))
                            except StickLostError as lost:  # the pilot closed the view
                                trigger = supervisor.trip("stick_lost", lost.reason)
                except KeyboardInterrupt:  # where no handler could be installed (not the main thread)
                    trigger = supervisor.trip("kill", "Ctrl-C or job cancellation")
                    info = None
                    cycle_start = cycle_start or time.monotonic()
                done = time.monotonic()
                missed = int(done - deadline > period)
                misses += missed
                consecutive = consecutive + 1 if missed else 0
                cycles += 1
                if info is not None:
                    loop = {"loop_time_ms": (done - cycle_start) * 1e3, "loop_jitter_ms": jitter_s * 1e3,
                            "link_latency_ms": driver.latency_s * 1e3, "state_age_ms": (polled - state.state_time_s) * 1e3,
                            "deadline_missed": missed, "controller_evaluated": evaluated, "log_time_ms": log_s * 1e3}
                    self._log(quad, command, out.reward, info, loop, cycle_start)
                    log_s = time.monotonic() - done
                if trigger is not None:
                    outcome = f"failsafe: {trigger.reason}"
                elif bool(info.success[0]):
                    outcome = "finished"
                elif cycle_start - started >= max_time_s:
                    outcome = "time_limit"
                deadline += period
                if deadline < time.monotonic() - period:  # overran by more than a period: the next slot
                    deadline = time.monotonic()
        finally:
            grad.__exit__(None, None, None)
            self._restore_sigint(previous_handler)
            supervisor.stop_watchdog()
        self.summary.update(steps=cycles, controller_calls=calls, deadline_misses=misses, laps_s=self.laps, outcome=outcome,
                            wall_s=time.monotonic() - started, missed_per_1000=1000.0 * misses / max(cycles, 1))
        trigger = supervisor.tripped
        if trigger is not None:
            if trigger.reason != "crash":  # a crash is its own race event already
                self.logger.event(0, "failsafe", int((trigger.t_monotonic_s - started) * 1e9), reason=trigger.reason,
                                  response=trigger.response, detail=trigger.detail)
            self.summary["failsafe"] = trigger.as_dict(started)
            self.summary["stop_reason"] = f"{trigger.reason}: {trigger.detail}"
            self.respond(trigger.response, quad, command)
        else:
            self.respond(self.flight.get("safety", {}).get("on_end", "hover_land"), quad, command)
        if outcome in ("time_limit",) or (outcome or "").startswith("failsafe"):
            self.logger.end([0], outcome=["timeout"] if outcome == "time_limit" else [""])

    # -- after the loop: the autopilot flies the response; we log it --------------------------------------

    def _log(self, quad: QuadState, command: torch.Tensor, reward: torch.Tensor, info: object, loop: dict, now: float) -> None:
        state = self.driver.state
        diagnostics = dict(getattr(self.controller, "diagnostics", None) or {})
        diagnostics.update({k: np.array([v]) for k, v in loop.items()})
        self.logger.log_step(Sample(quad, state.battery_voltage_v, state.battery_current_a), self.params, command, reward,
                             info, diagnostics, t_ns=int((now - self.started) * 1e9))

    def respond(self, response: str, quad: QuadState, command: torch.Tensor) -> None:
        """Command ``response`` (hover_land: hold for hover_s, then land) and log until the vehicle
        is down and disarmed, or land_timeout_s has passed."""
        driver, config = self.driver, self.config
        safety = self.flight.get("safety", {})
        steps = [("hold", 0.0), ("land", config.hover_s)] if response == "hover_land" else [(response, 0.0)]
        began = time.monotonic()
        timeout_s = float(safety.get("land_timeout_s", 20.0))
        acknowledged: list[str] = []
        previous_handler = self._catch_sigint()
        interrupted_before = self.interrupted_s
        while True:
            if self.interrupted_s != interrupted_before and (not steps or steps[0][0] != "disarm"):
                steps[:] = [("disarm", 0.0)]  # Ctrl-C while the response flies: cut the motors
                interrupted_before = self.interrupted_s
            try:
                if self._respond_step(steps, began, acknowledged):
                    break
            except KeyboardInterrupt:  # a second Ctrl-C while the response flies: cut the motors
                steps[:] = [("disarm", 0.0)]
                self._respond_step(steps, began, acknowledged)
                break
            now = time.monotonic()
            state = driver.state
            down = (not state.armed and driver.last_heartbeat_rx_s > began) or (
                state.p_world_m[2] < 0.05 and float(np.linalg.norm(state.v_world_mps)) < 0.2)
            if (not steps and down) or now - began > timeout_s:
                break
            quad = measured_quad(state, quad, command)
            if state.complete:
                self._log_quiet(quad, command, now)
            time.sleep(self.period_s)
        self._restore_sigint(previous_handler)
        if driver.state.armed and driver.state.p_world_m[2] < 0.05:
            try:
                acknowledged.append("disarm" if driver.disarm() else "disarm refused")
            except CommandFailed:
                acknowledged.append("disarm unacknowledged")
        self.summary["response"] = {"kind": response, "commands": acknowledged,
                                    "sent_t_s": None if self.response_sent_s is None else self.response_sent_s - self.started,
                                    "sent_monotonic_s": self.response_sent_s, "duration_s": time.monotonic() - began,
                                    "landed": bool(driver.state.p_world_m[2] < 0.05), "armed_at_end": driver.state.armed}

    def _respond_step(self, steps: list[tuple[str, float]], began: float, acknowledged: list[str]) -> bool:
        """Command the response's steps that are due, then read the link; False: go on."""
        driver = self.driver
        now = time.monotonic()
        while steps and now - began >= steps[0][1]:
            what = steps.pop(0)[0]
            try:
                ok = driver.disarm() if what == "disarm" else driver.set_mode(what)
                acknowledged.append(what if ok else f"{what} refused")
            except CommandFailed as exc:
                acknowledged.append(f"{what} unacknowledged")
                log.warning("failsafe %s: %s", what, exc)
            if self.response_sent_s is None:
                self.response_sent_s = time.monotonic()
        driver.poll()
        return False

    def _log_quiet(self, quad: QuadState, command: torch.Tensor, now: float) -> None:
        """A row of the failsafe phase: the state as measured, no race events, no controller cycle."""
        n = torch.zeros(1, dtype=torch.long)
        nan = torch.full((1,), math.nan)
        false = torch.zeros(1, dtype=torch.bool)
        from sim.race import StepInfo

        info = StepInfo(nan, n - 1, n, n, false, n - 1, nan, nan, nan, false, nan, false, n, false)
        loop = {"loop_time_ms": math.nan, "loop_jitter_ms": math.nan, "link_latency_ms": self.driver.latency_s * 1e3,
                "state_age_ms": (now - self.driver.state.state_time_s) * 1e3, "deadline_missed": 0,
                "controller_evaluated": 0, "log_time_ms": math.nan}
        self._log(quad, command, torch.zeros(1), info, loop, now)
