"""Flight sessions: a controller flies laps paced to the wall clock (a virtual drone for now).

    summary = run_flight(flight, storage_root, experiment_id, policies)

The loop runs at ``rate_hz`` against wall-clock deadlines, as the real flight worker will against
a MAVLink drone; the virtual drone is the simulator with one env. The session is logged like
any rollout (kind ``flight``) and ends on finishing the laps, a crash, the safety speed limit or
the session time limit. Deadline misses are counted. Run as a Ray task holding ``{"arena": 1}``
and never retried.

A human pilot's lost stick (``controllers.human.sticks.StickLostError`` raised by ``act``: the device
removed, frozen or reading garbage, the recording ended, the view closed) ends the session with
outcome ``safety: stick lost`` and the reason in ``stop_reason``: a stand-in for the safety
supervisor's failsafe (issue 18), which will hover and land instead of stopping the simulation.
A controller may also have ``present(inputs)`` (called after each command is sent, with the new
state: a human pilot's view), ``save_recording(path)`` (a human pilot's sticks, written beside the
session's MCAP file as ``session.sticks.csv``) and ``close()``.
"""

from __future__ import annotations

import json
import time
from typing import Any

import torch

from controllers.base import ControllerInput
from controllers.human.sticks import StickLostError
from controllers.registry import CONTROLLERS
from datasets.indexer import index_run, publish_run
from datasets.provenance import code_version
from datasets.storage import Storage
from datasets.writer import rollout_path
from sim.config import RacingConfig
from sim.env import RacingEnv
from sim.task import CrashReason
from workers.evaluate import controller_type, local_policies, make_controller, node_id, rollout_logger


def run_flight(flight: dict[str, Any], storage_root: str, experiment_id: str, policies: dict[str, str]) -> dict[str, Any]:
    torch.set_num_threads(1)
    store = Storage.open(storage_root)
    root = store.local
    if store.remote and CONTROLLERS.get(controller_type(flight["controller"])).plan_ahead is not None:
        store.pull("references")  # what the job's plan-ahead step made (workers.planning)
    env_config = RacingConfig.model_validate(flight["env"])
    build, env_config = make_controller(flight["controller"], env_config, local_policies(store, policies), root / "references")
    env = RacingEnv(env_config, num_envs=1, seed=flight["seed"])
    controller = build(env)
    logger = rollout_logger(root, experiment_id, flight["task_id"], ["session"], env, controller, kind="flight",
                            controller_type=controller_type(flight["controller"]), seeds=[flight["seed"]],
                            attachments_json=json.dumps(flight, indent=1), code=code_version(flight))
    period_s = env.control_dt_s  # the flight's rate_hz, or the rate a trained policy flies at
    obs = env.reset(seed=flight["seed"])
    controller.reset()
    logger.log_reset(env.state, env.params)
    outcome, laps, misses, worst_late_s, stop_reason = "time_limit", [], 0, 0.0, ""
    started = time.monotonic()
    started_unix_s = time.time()
    deadline = started
    steps = 0
    present = getattr(controller, "present", None)
    try:
        while True:
            try:
                action = controller.act(ControllerInput(obs, env.state, env.next_gate, env.t_s))
            except StickLostError as lost:  # the failsafe trigger (the supervisor's, once issue 18 lands)
                outcome, stop_reason = "safety: stick lost", str(lost)
                break
            result = env.step(action)
            logger.log_step(env.state, env.params, result.command, result.reward, result.info,
                            getattr(controller, "diagnostics", None))
            obs, info = result.observation, result.info
            if present is not None:  # a human pilot's view, drawn after the command is sent
                try:
                    present(ControllerInput(obs, env.state, env.next_gate, env.t_s))
                except StickLostError as lost:
                    outcome, stop_reason = "safety: stick lost", str(lost)
                    break
            steps += 1
            if bool(info.lap_completed[0] & info.lap_timed[0]):
                laps.append(float(info.lap_time_s[0]))
            if bool(info.success[0]):
                outcome = "finished"
            elif int(info.crash_reason[0]):
                outcome = f"crash: {CrashReason(int(info.crash_reason[0])).label}"
            elif float(env.state.v_world_mps[0].norm()) > flight["max_speed_mps"]:
                outcome = "safety: speed limit"
            elif bool(result.truncated[0]) or time.monotonic() - started >= flight["max_time_s"]:
                outcome = "time_limit"
            else:
                deadline += period_s
                late = time.monotonic() - deadline
                if late > 0:
                    misses += 1
                    worst_late_s = max(worst_late_s, late)
                else:
                    time.sleep(-late)
                continue
            break
    finally:
        # crashes and the finish are race events already; a stopped session ends with a timeout event
        logger.end([0], outcome=["" if outcome.startswith(("finished", "crash")) else "timeout"])
        logger.close()
        save_recording = getattr(controller, "save_recording", None)  # a human pilot's sticks, beside the MCAP
        sticks_file = None if save_recording is None else save_recording(
            rollout_path(root, experiment_id, flight["task_id"], "session").with_suffix(".sticks.csv"))
        close = getattr(controller, "close", None)  # a human pilot's window and device
        if close is not None:
            close()
    rows = index_run(root, experiment_id, flight["task_id"]).telemetry_rows
    publish_run(store, experiment_id, flight["task_id"])
    return {
        "task_id": flight["task_id"], "job": flight["job"], "controller": controller.name, "outcome": outcome,
        "stop_reason": stop_reason, "sticks_file": "" if sticks_file is None else str(sticks_file),
        "laps_s": laps, "steps": steps, "wall_s": time.monotonic() - started, "deadline_misses": misses,
        "worst_late_ms": worst_late_s * 1e3, "rows_indexed": rows, "node_id": node_id(),
        "started_unix_s": started_unix_s, "ended_unix_s": time.time(),
    }
