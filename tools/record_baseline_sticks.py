"""Make a stick file from the baseline pilot: its commands turned back into stick positions.

    python -m tools.record_baseline_sticks examples/human_flight.yaml --job session \
        --out tests/data/tiny_loop_sticks.csv

Plans the spec's flight job (its env: track, drone, laps, control rate, start), flies the scripted
baseline pilot through it unpaced, and converts each command (collective thrust, body rates)
through the inverse of the job's pilot profile (the ``human`` controller's params): the inverse
Betaflight rate curve per axis and the inverse throttle curve. A human controller replaying the file
on the same env then sends the same commands, so it flies the baseline's laps. It checks that it
does before writing (exit 1 otherwise).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

from controllers.base import ControllerInput
from controllers.baseline import BaselineConfig, BaselinePilot
from controllers.human.autopilot import sticks_of_command
from controllers.human.controller import HumanPilot
from controllers.human.profile import load_profile
from controllers.human.sticks import ScriptedSticks, save_sticks
from platform.plan import make_plan
from platform.spec import load_spec
from sim.config import RacingConfig
from sim.env import RacingEnv


def fly(env: RacingEnv, controller, seed: int, steps: int) -> tuple[list[float], list[np.ndarray]]:
    """Fly unpaced like workers.flight; returns the lap times and the commands sent."""
    obs = env.reset(seed=seed)
    controller.reset()
    laps, commands = [], []
    for _ in range(steps):
        t_s = float(env.t_s[0])
        action = controller.act(ControllerInput(obs, env.state, env.next_gate, env.t_s))
        result = env.step(action)
        commands.append((t_s, result.command[0].double().numpy().copy()))
        obs, info = result.observation, result.info
        if bool(info.lap_completed[0] & info.lap_timed[0]):
            laps.append(float(info.lap_time_s[0]))
        if bool(result.terminated[0] | result.truncated[0]):
            break
    return laps, commands


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("spec")
    parser.add_argument("--job", required=True, help="the flight job (its controller: a human type entry)")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--lookahead-m", type=float, default=2.5, help="the baseline's carrot lookahead")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    spec, data = load_spec(args.spec, overrides=[f"jobs.{args.job}.controller.params.view=null"])
    plan = make_plan(spec, "sticks", data=data, source=args.spec)
    (flight,) = [f for f in plan.flights if f.job == args.job]
    profile = load_profile(flight.controller["params"]["profile"])
    env = RacingEnv(RacingConfig.model_validate(flight.env), num_envs=1, seed=flight.seed)
    steps = int(math.ceil(flight.max_time_s * flight.rate_hz))
    laps, commands = fly(env, BaselinePilot(env.track, env.drone, BaselineConfig(lookahead_m=args.lookahead_m)),
                         flight.seed, steps)
    collective_max = float(env.params.collective_max_mps2[0])
    samples = [sticks_of_command(t, c, profile, collective_max) for t, c in commands]
    save_sticks(args.out, samples)
    replay = HumanPilot(env, profile, ScriptedSticks(args.out))
    replayed, _ = fly(env, replay, flight.seed, steps)
    print(f"baseline laps {laps}; the sticks replayed by the human controller: laps {replayed}")
    if len(replayed) < spec.job(args.job).laps:
        print(f"the replay did not complete {spec.job(args.job).laps} lap(s); not keeping {args.out}", file=sys.stderr)
        args.out.unlink()
        return 1
    print(f"wrote {args.out} ({len(samples)} samples, {samples[-1].t_s:.2f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
