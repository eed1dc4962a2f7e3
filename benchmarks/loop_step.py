"""The flight loop's per-cycle bookkeeping, piece by piece: ``python -m benchmarks.loop_step --json``.

Times what the loop (workers.flight.session) does each cycle besides the link, the controller and
the log, on one env of ``--track`` at ``--rate-hz``, called as the loop calls it: one call, then a
sleep of ``--sleep-ms`` (on this VM a small torch call right after a sleep costs several times what
a tight loop says). One JSON line per piece (with the code version and the machine, benchmarks.context):
``piece``, ``ms_p50`` / ``ms_p90`` / ``ms_p99`` over ``--calls`` calls:

* ``measurement``: the driver's numpy state packed into the [1, 13] tensor;
* ``observer``: the motor observer's update (the MPCs' rotor thrust estimate), eager;
* ``loop_step`` eager / compiled, with and without the observer: the observer and the race's step
  in one function (``compile: true`` of a flight job compiles it, torch.compile);
* ``separate``: the compiled race step beside the eager observer (what ``compile: true`` compiled
  before the two were one function).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time

import numpy as np
import torch

from benchmarks.context import with_context


def timed(fn, calls: int, sleep_s: float) -> dict[str, float]:
    for _ in range(20):
        fn()
    ms = []
    for _ in range(calls):
        time.sleep(sleep_s)
        started = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - started) * 1e3)
    return {f"ms_p{q}": round(float(np.percentile(ms, q)), 3) for q in (50, 90, 99)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="JSON lines only (the default prints them too)")
    parser.add_argument("--track", default="split_s")
    parser.add_argument("--rate-hz", type=float, default=100.0)
    parser.add_argument("--calls", type=int, default=300)
    parser.add_argument("--sleep-ms", type=float, default=5.0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    from sim.config import RacingConfig
    from sim.env import RacingEnv
    from workers.flight.driver import VehicleState
    from workers.flight.observer import MotorObserver
    from workers.flight.session import (
        inference_copy,
        loop_step,
        measured_quad,
        measured_race_step,
        measurement,
        newest_command,
    )

    env = RacingEnv(RacingConfig.model_validate({"track": args.track, "physics": {"control_hz": args.rate_hz}}),
                    num_envs=1, seed=0)
    env.reset(seed=0)
    period_s = 1.0 / args.rate_hz
    motors = MotorObserver.for_drone(env.drone, delay_s=env.config.physics.delay_s, period_s=period_s)
    params, rules = env.params, env.rules
    with torch.inference_mode():
        quad, race = inference_copy(env.state), inference_copy(env.race)
        state = VehicleState(*(t[0].double().numpy() for t in quad[:4]))
        command, action, dtype = newest_command(quad), torch.zeros(1, 4), quad.p_world_m.dtype
        compiled_race = torch.compile(functools.partial(measured_race_step, rules), dynamic=False)
        pieces = {
            "measurement": lambda: measurement(state, dtype),
            "observer": lambda: motors.update(quad.motor_thrust_n, quad.omega_body_radps, quad.command_history),
            "separate": lambda: compiled_race(params, quad, race, action, measured_quad(state, quad, command, motors)),
        }
        for observer in (False, True):
            for compiled in (False, True):
                fn = functools.partial(loop_step, rules, motors if observer else None)
                if compiled:
                    fn = torch.compile(fn, dynamic=False)
                name = f"loop_step {'compiled' if compiled else 'eager'} {'with' if observer else 'without'} observer"
                pieces[name] = functools.partial(lambda f: f(params, quad, race, action, measurement(state, dtype), command), fn)
        for name, fn in pieces.items():
            line = {"benchmark": "loop_step", "piece": name, "track": args.track, "rate_hz": args.rate_hz,
                    "calls": args.calls, "sleep_ms": args.sleep_ms, **timed(fn, args.calls, args.sleep_ms / 1e3)}
            print(json.dumps(with_context(line)), file=sys.stdout, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
