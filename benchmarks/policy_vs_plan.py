"""How a policy flies against the time-optimal plan: ``python -m benchmarks.policy_vs_plan --json``.

Flies a kept policy (default ``examples/policies/split_s_race_4s.pt``) deterministically from the
exact race start of its track (nominal model, the policy's own control rate, the env's 40 ms
delay) and prints one JSON line for it and one for the planner's time-optimal plan of the same
track and drone (controllers.oc.planner, cached under ``--cache-dir``): ``laps_s``, mean / max
collective thrust (m/s^2, and as a fraction of the drone's maximum), mean / max speed, the largest
body-rate commands, and for the policy ``saturated_fraction`` (per action component, the share of
steps at >= 0.98 of its bound), and ``gate_times_s`` (the time of each gate passage, both laps) with
``splits_s`` (the time from the passage before, the race start for the first) for both, and for the
policy its ``pass_margins_m`` (how far inside the opening's edge it crossed) and ``split_ratios`` (its
split over the plan's, gate by gate); a race that crashed says where (``crash``, ``crash_gate``,
``crash_offset_gate_m``: along, left, up of the gate's centre). ``--model`` and ``--delay-s`` fly
the policy on another model or delay than the nominal 40 ms (the plan stays the nominal model's). It answers "is the policy held back by its action range or by what
it was trained to want" (BENCHMARKS.md, PPO: at the limit?).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch

from benchmarks.context import emit

POLICY = "examples/policies/split_s_race_4s.pt"


def fly_policy(path: str, track: str, laps: int, max_time_s: float, *, model: str = "nominal",
               delay_s: float | None = None) -> tuple[dict, object]:
    from controllers.base import ControllerInput
    from controllers.rl.controller import RLController
    from sim import task
    from sim.config import RacingConfig
    from sim.env import RacingEnv

    controller = RLController.from_checkpoint(path)
    physics = {} if delay_s is None else {"delay_s": delay_s}
    config = controller.fly_config(RacingConfig(track=track, laps=laps, max_time_s=max_time_s, model=model, physics=physics))
    env = RacingEnv(config, num_envs=1, seed=0)
    obs = env.reset(seed=0)
    commands, actions, speeds, lap_times, passes, margins = [], [], [], [], [], []
    outcome, crash = "time_limit", {}
    with torch.no_grad():
        for _ in range(int(max_time_s * config.physics.control_hz) + 1):
            action = controller.act(ControllerInput(obs, env.state, env.race.next_gate, env.race.t_s)).clamp(-1, 1)
            commands.append(task.action_to_command(env.params, action)[0].double().numpy())
            actions.append(action[0].double().numpy())
            step = env.step(action)
            speeds.append(float(env.state.v_world_mps[0].norm()))
            obs = step.observation
            if bool(step.info.gate_passed[0]):
                passes.append(float(step.info.pass_time_s[0]))
                margins.append(round(float(step.info.pass_margin_m[0]), 3))
            if bool(step.info.lap_completed[0]):
                lap_times.append(round(float(step.info.lap_time_s[0]), 3))
            if bool(step.terminated[0] | step.truncated[0]):
                reason = int(step.info.crash_reason[0])
                outcome = "finished" if bool(step.info.success[0]) else f"crash {reason}" if reason else "truncated"
                if reason:
                    crash = _crash_point(env, step.info)
                break
    c, a = np.array(commands), np.array(actions)
    line = {"benchmark": "policy_vs_plan", "who": "policy", "policy": path, "track": track, "outcome": outcome,
            "laps_s": lap_times, "control_hz": config.physics.control_hz,
            **_figures(c, np.array(speeds), float(env.params.collective_max_mps2[0])),
            "saturated_fraction": [round(float(v), 4) for v in (np.abs(a) >= 0.98).mean(0)],
            **_gate_times(np.array(passes)), "pass_margins_m": margins, **crash}
    return line, config


def _crash_point(env: object, info: object) -> dict:
    """Where a race ended against its next gate: the crash reason's label, the gate, and the drone's
    position in that gate's frame (m: along its passing direction, to its left, up from its centre)."""
    from sim.task import CrashReason

    gate = int(env.race.next_gate[0])
    offset = env.track.world_from_gate[gate].T @ (env.state.p_world_m[0] - env.track.center_world_m[gate])
    return {"crash": CrashReason(int(info.crash_reason[0])).label, "crash_gate": f"g{gate + 1}",
            "crash_offset_gate_m": [round(float(v), 3) for v in offset]}


def plan_line(config: object, cache_dir: Path) -> dict:
    from controllers.oc.model import command_model
    from controllers.oc.planner import plan_for_env
    from sim.drone import load_drone

    ref = plan_for_env(config, cache_dir)
    collective_max = float(command_model(load_drone(config.drone)).collective_max_mps2)
    return {"benchmark": "policy_vs_plan", "who": "plan", "track": config.track if isinstance(config.track, str) else str(config.track),
            "laps_s": [round(ref.first_lap_time_s, 3), round(ref.lap_time_s, 3)], "cache_key": ref.meta.get("cache_key"),
            **_figures(ref.command, np.linalg.norm(ref.v_world_mps, axis=1), collective_max),
            **_gate_times(ref.t_s[ref.gate_node])}


def _gate_times(times_s: np.ndarray) -> dict:
    """Each gate passage's time and its split (from the passage before; the first from the start)."""
    return {"gate_times_s": [round(float(t), 3) for t in times_s],
            "splits_s": [round(float(t), 3) for t in np.diff(times_s, prepend=0.0)]}


def _figures(command: np.ndarray, speed: np.ndarray, collective_max: float) -> dict:
    return {"collective_mean_mps2": round(float(command[:, 0].mean()), 2), "collective_max_mps2": round(float(command[:, 0].max()), 2),
            "collective_mean_fraction": round(float(command[:, 0].mean()) / collective_max, 3),
            "speed_mean_mps": round(float(speed.mean()), 2), "speed_max_mps": round(float(speed.max()), 2),
            "rate_command_max_radps": [round(float(v), 2) for v in np.abs(command[:, 1:]).max(0)]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.policy_vs_plan", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="JSON lines (the default output too)")
    parser.add_argument("--policy", default=POLICY)
    parser.add_argument("--track", default="split_s")
    parser.add_argument("--laps", type=int, default=2)
    parser.add_argument("--max-time-s", type=float, default=30.0)
    parser.add_argument("--model", default="nominal", help="the model the policy flies (the plan is the nominal model's)")
    parser.add_argument("--delay-s", type=float, default=None, help="the actuation delay (default: the env's, 40 ms)")
    parser.add_argument("--cache-dir", type=Path, default=Path(os.environ.get("RACING_STORAGE", "runs")) / "references",
                        help="planned references (shared with benchmarks.optimal_control)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    line, config = fly_policy(args.policy, args.track, args.laps, args.max_time_s, model=args.model, delay_s=args.delay_s)
    line.update(model=args.model, delay_s=config.physics.delay_s)
    plan = plan_line(config.model_copy(update={"model": "nominal"}), args.cache_dir)
    k = min(len(line["splits_s"]), len(plan["splits_s"]))
    line["split_ratios"] = [round(a / b, 3) for a, b in zip(line["splits_s"][:k], plan["splits_s"][:k], strict=True)]
    emit(line)
    emit(plan)
    return 0


if __name__ == "__main__":
    sys.exit(main())
