"""Compiled cost of the realistic step's parts: ``python -m benchmarks.realistic_parts --json``.

The realistic physics is compiled alone (``sim.compiled.jit``, as the env compiles it) once whole
and once with one part replaced by a stub, each in a fresh subprocess; the difference of CPU time
per control step is that part's cost. Variants: ``full``; ``newton0`` / ``newton1`` (0 or 1 of the
3 warm-started Newton steps of the induced velocity); ``no_battery`` (the open-circuit polynomial
and the terminal-voltage root replaced by the polynomial's constant term); ``no_rotor`` (the BEM
rotor replaced by a static T = k w^2 rotor); and ``nominal`` (the nominal model's step). One JSON
line per variant: ``cpu_ms_min`` / ``cpu_ms_median`` (process CPU time per control step over 5
batches of 50 steps, one thread), ``compile_s``.
"""

from __future__ import annotations

import argparse
import functools
import subprocess
import sys
import time

from benchmarks.context import emit

VARIANTS = ("full", "newton0", "newton1", "no_battery", "no_rotor", "nominal")


def _measure(variant: str, num_envs: int, substeps: int) -> dict:
    import torch

    from sim import realistic
    from sim.compiled import jit
    from sim.config import RacingConfig
    from sim.env import RacingEnv

    torch.set_num_threads(1)
    if variant in ("newton0", "newton1"):
        realistic.NEWTON_ITERATIONS = int(variant[-1])
    elif variant == "no_battery":
        realistic._open_circuit_v = lambda c, charge: c.cells * c.ocv[0]  # noqa: SLF001
        realistic._terminal = lambda c, v_oc, v1, p: (v_oc - v1, p / (v_oc - v1))  # noqa: SLF001
    elif variant == "no_rotor":
        def static_rotor(c, speed, induced, vbx, vby, vbz, iterations):  # noqa: ANN001, ANN202
            t = c.rho_a * c.b * speed * speed * 1e-4
            return realistic._Rotor(t, t * speed * 0.01, t * 0.01, t * 0.0, induced)  # noqa: SLF001

        realistic._rotor = static_rotor  # noqa: SLF001
    model = "nominal" if variant == "nominal" else "realistic"
    env = RacingEnv(RacingConfig(model=model, physics={"substeps": substeps}), num_envs=num_envs)
    env.reset(seed=0)
    hover = env.state.command_history[:, 0].clone()
    step = jit(functools.partial(env.model.step, control_dt_s=env.control_dt_s, substeps=substeps, integrator="euler"))
    state = env.state
    t0 = time.perf_counter()
    state = step(env.params, state, hover)
    compile_s = time.perf_counter() - t0
    batches = []
    for _ in range(5):
        c0 = time.process_time()
        for _ in range(50):
            state = step(env.params, state, hover)
        batches.append((time.process_time() - c0) / 50 * 1e3)
    batches.sort()
    return {"benchmark": "realistic_parts", "variant": variant, "num_envs": num_envs, "substeps": substeps,
            "cpu_ms_min": round(batches[0], 3), "cpu_ms_median": round(batches[2], 3), "compile_s": round(compile_s, 1)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.realistic_parts", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON lines only (the default prints them too)")
    parser.add_argument("--num-envs", type=int, default=4096)
    parser.add_argument("--substeps", type=int, default=1, help="per control step (1: the cost of one substep)")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one:
        emit(_measure(args.one, args.num_envs, args.substeps))
        return 0
    failed = 0
    for variant in args.variants:
        done = subprocess.run([sys.executable, "-m", "benchmarks.realistic_parts", "--one", variant,
                               "--num-envs", str(args.num_envs), "--substeps", str(args.substeps)],
                              capture_output=True, text=True, check=False)
        if done.returncode != 0:
            failed += 1
            emit({"benchmark": "realistic_parts", "variant": variant, "error": done.stderr.strip().splitlines()[-1:]})
        else:
            print(done.stdout.strip(), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
