"""Optimal control figures: ``python -m benchmarks.optimal_control --json``.

One JSON object per line (each with the code version and the machine, benchmarks.context):

* ``kind: planner`` per track: ``wall_s`` and ``cpu_s`` of the time-optimal planner (from the
  reference's metadata when it came from the cache, ``cache_hit`` says which), iterations,
  ``first_lap_s`` and ``lap_s`` of the plan, ``frame_hits`` (where the path cuts another gate's
  frame: a race along it crashes there; controllers.oc.planner.frame_hits);
* ``kind: controller`` per track and controller (mpc, mpcc) with their default configs (the rti
  method): ``solve_ms_p50`` / ``solve_ms_p99`` (wall) and ``solve_cpu_ms_*`` (process CPU) over
  every control step of every race, ``act_ms_p50`` / ``act_ms_p99`` (the whole ``act`` per env:
  delay prediction, reference sampling, solve), ``fail_frac`` (failed solves), ``success`` (races
  finished of ``starts``), ``lap_s_mean`` / ``lap_s_best`` (timed laps), in the nominal sim with the
  40 ms delay from ``--starts`` seeded race starts (Gaussian position noise ``--noise-m``);
* with ``--compare-solvers``, ``kind: solver`` per tracking-MPC variant (rti with each QP solver,
  nlp with fatrop and ipopt, not compiled): one race from the exact race start, the same figures
  (nlp variants stop after ``--nlp-steps`` control steps: each of their steps costs 50-1000 ms).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.context import with_context

_OUT = sys.stdout


def emit(line: dict) -> None:
    """One JSON line (with the code version and the machine) on the benchmark's own output."""
    print(json.dumps(with_context(line)), file=_OUT, flush=True)


class _Recorder:
    """Wraps a controller and keeps the per-step diagnostics (all envs) and the act time per env."""

    def __init__(self, controller, max_steps: int | None = None) -> None:
        self.controller = controller
        self.name = controller.name
        self.solve_ms: list[np.ndarray] = []
        self.solve_cpu_ms: list[np.ndarray] = []
        self.act_ms: list[float] = []
        self.failed = 0
        self.steps = 0
        self.max_steps = max_steps

    def reset(self, mask=None) -> None:
        self.controller.reset(mask)

    def act(self, inputs):
        if self.max_steps is not None and len(self.act_ms) >= self.max_steps:
            raise _Enough
        started = time.perf_counter()
        action = self.controller.act(inputs)
        self.act_ms.append((time.perf_counter() - started) * 1e3 / action.shape[0])
        d = self.controller.diagnostics
        self.solve_ms.append(d["solve_ms"])
        self.solve_cpu_ms.append(d["solve_cpu_ms"])
        self.failed += int((~d["success"]).sum())
        self.steps += len(d["solve_ms"])
        return action

    def figures(self) -> dict:
        solve = np.concatenate(self.solve_ms) if self.solve_ms else np.array([np.nan])
        cpu = np.concatenate(self.solve_cpu_ms) if self.solve_cpu_ms else np.array([np.nan])
        act = np.asarray(self.act_ms) if self.act_ms else np.array([np.nan])

        def pct(values: np.ndarray, q: float) -> float:
            return round(float(np.percentile(values, q)), 2)

        return {"solve_ms_p50": pct(solve, 50), "solve_ms_p99": pct(solve, 99), "solve_cpu_ms_p50": pct(cpu, 50),
                "solve_cpu_ms_p99": pct(cpu, 99), "act_ms_p50": pct(act, 50), "act_ms_p99": pct(act, 99),
                "fail_frac": round(self.failed / max(self.steps, 1), 4), "steps": self.steps}


class _Enough(Exception):
    pass


def _race(config, reference, controller_type: str, mpc_config, starts: int, max_steps: int | None = None) -> dict:
    import torch

    from controllers.oc.mpc import ContouringMPC, TrackingMPC
    from sim.env import RacingEnv
    from workers.race import fly_races

    env = RacingEnv(config, num_envs=starts, seed=7, dtype=torch.float64)
    cls = TrackingMPC if controller_type == "mpc" else ContouringMPC
    recorder = _Recorder(cls(env.track, env.drone, reference, mpc_config, control_dt_s=env.control_dt_s,
                             delay_s=config.physics.delay_s), max_steps)
    started = time.perf_counter()
    try:
        summaries = fly_races(env, recorder, seed=7)
    except _Enough:
        summaries = []
    laps = [t for s in summaries for t in s.lap_times_s]
    outcomes: dict[str, int] = {}
    for s in summaries:
        if not s.success:
            outcomes[s.outcome] = outcomes.get(s.outcome, 0) + 1
    return {**recorder.figures(), "success": sum(s.success for s in summaries), "starts": starts,
            "lap_s_mean": round(float(np.mean(laps)), 3) if laps else None,
            "lap_s_best": round(float(np.min(laps)), 3) if laps else None, "outcomes": outcomes,
            "wall_s": round(time.perf_counter() - started, 1)}


def run(args: argparse.Namespace, track: str) -> None:
    import torch

    from controllers.oc.config import MPCCConfig, MPCConfig
    from controllers.oc.planner import frame_hits, plan_for_env
    from sim.config import InitialStateConfig, RacingConfig
    from sim.drone import load_drone
    from sim.track import load_track

    torch.set_num_threads(1)
    config = RacingConfig(track=track, laps=args.laps, max_time_s=args.max_time_s,
                          initial_state=InitialStateConfig(race_start_noise_m=args.noise_m))
    started, cpu = time.perf_counter(), time.process_time()
    ref = plan_for_env(config, args.cache_dir)
    solver = ref.meta.get("solver", {})
    emit({"benchmark": "optimal_control", "kind": "planner", "track": track, "cache_hit": ref.meta.get("cache_hit"),
          "wall_s": round(ref.meta.get("wall_s", time.perf_counter() - started), 1),
          "cpu_s": round(solver.get("solve_cpu_s", time.process_time() - cpu), 1), "status": solver.get("status"),
          "iterations": solver.get("iterations"), "first_lap_s": round(ref.first_lap_time_s, 3),
          "lap_s": round(ref.lap_time_s, 3), "nodes": len(ref.t_s),
          "frame_hits": frame_hits(ref, load_track(config.track), load_drone(config.drone).collision_radius_m)})
    configs = {"mpc": MPCConfig(jit=args.jit), "mpcc": MPCCConfig(jit=args.jit)}
    for name in args.controllers:
        figures = _race(config, ref, name, configs[name], args.starts)
        emit({"benchmark": "optimal_control", "kind": "controller", "track": track, "controller": name,
              "noise_m": args.noise_m, "method": configs[name].method, "qp_solver": configs[name].qp_solver,
              "jit": args.jit, **figures})
    if args.compare_solvers:
        exact = config.model_copy(update={"initial_state": InitialStateConfig(race_start_noise_m=0.0)})
        variants = [{"method": "rti", "qp_solver": qp} for qp in ("daqp", "qrqp", "osqp", "qpoases")]
        variants += [{"method": "nlp", "solver": nlp} for nlp in ("fatrop", "ipopt")]
        for variant in variants:
            nlp = variant["method"] == "nlp"
            # jit of a whole NLP (CasADi's shell compiler over the full problem) takes many minutes: off
            jit = args.jit and not nlp
            figures = _race(exact, ref, "mpc", MPCConfig(jit=jit, **variant), 1, args.nlp_steps if nlp else None)
            emit({"benchmark": "optimal_control", "kind": "solver", "track": track, "controller": "mpc",
                  "jit": jit, **variant, **figures})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.optimal_control", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON lines only (the default prints them too)")
    parser.add_argument("--tracks", nargs="+", default=["split_s", "marv_like"])
    parser.add_argument("--controllers", nargs="*", default=["mpc", "mpcc"], choices=["mpc", "mpcc"])
    parser.add_argument("--starts", type=int, default=50)
    parser.add_argument("--noise-m", type=float, default=0.3, help="race-start position noise, per axis")
    parser.add_argument("--laps", type=int, default=2)
    parser.add_argument("--max-time-s", type=float, default=30.0)
    parser.add_argument("--jit", action="store_true", help="compile the MPCs' node functions with gcc (cached)")
    parser.add_argument("--compare-solvers", action="store_true", help="also time each QP/NLP solver (kind: solver)")
    parser.add_argument("--nlp-steps", type=int, default=150, help="control steps timed for each nlp solver")
    parser.add_argument("--cache-dir", type=Path,
                        default=Path(os.environ.get("RACING_STORAGE", "runs")) / "references")
    args = parser.parse_args(argv)
    # stdout is JSON lines only: the QP solvers' C code prints banners and notes to file descriptor 1,
    # which goes to stderr from here on; the lines go to a duplicate of the original stdout
    # (CasADi hands its plugins' messages to Python's sys.stdout, so that is pointed at stderr too)
    global _OUT
    sys.stdout.flush()
    _OUT = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    for track in args.tracks:
        run(args, track)
    return 0


if __name__ == "__main__":
    sys.exit(main())
