"""Optimal control figures: ``python -m benchmarks.optimal_control --json``.

One JSON object per line:

* ``kind: planner`` per track: ``wall_s`` and ``cpu_s`` of the time-optimal planner (from the
  reference's metadata when it came from the cache, ``cache_hit`` says which), iterations,
  ``first_lap_s`` and ``lap_s`` of the plan;
* ``kind: controller`` per track and controller (mpc, mpcc): ``solve_ms_p50`` / ``solve_ms_p99``
  over every control step of every race, ``fail_frac`` (failed solves), ``success`` (races
  finished of ``starts``), ``lap_s_mean`` / ``lap_s_best`` (timed laps), in the nominal sim with
  the 40 ms delay from ``--starts`` seeded race starts (Gaussian position noise ``--noise-m``).

Every line carries ``git_sha`` and ``machine`` (CPU model, cores).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _git_sha() -> str:
    done = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False,
                          cwd=Path(__file__).resolve().parents[1])
    return done.stdout.strip()


def _machine() -> dict:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count()}


class _Recorder:
    """Wraps a controller and keeps the per-step diagnostics of the envs still racing."""

    def __init__(self, controller) -> None:
        self.controller = controller
        self.name = controller.name
        self.solve_ms: list[np.ndarray] = []
        self.failed = 0
        self.steps = 0

    def reset(self, mask=None) -> None:
        self.controller.reset(mask)

    def act(self, inputs):
        action = self.controller.act(inputs)
        d = self.controller.diagnostics
        self.solve_ms.append(d["solve_ms"])
        self.failed += int((~d["success"]).sum())
        self.steps += len(d["solve_ms"])
        return action


def run(track: str, controllers: list[str], starts: int, noise_m: float, laps: int, cache_dir: Path,
        max_time_s: float) -> list[dict]:
    import torch

    from controllers.oc.config import MPCCConfig, MPCConfig
    from controllers.oc.mpc import ContouringMPC, TrackingMPC
    from controllers.oc.planner import plan_for_env
    from sim.config import InitialStateConfig, RacingConfig
    from sim.env import RacingEnv
    from workers.race import fly_races

    torch.set_num_threads(1)
    config = RacingConfig(track=track, laps=laps, max_time_s=max_time_s,
                          initial_state=InitialStateConfig(race_start_noise_m=noise_m))
    started, cpu = time.perf_counter(), time.process_time()
    ref = plan_for_env(config, cache_dir)
    lines = [{
        "kind": "planner", "track": track, "cache_hit": ref.meta.get("cache_hit"),
        "wall_s": round(ref.meta.get("wall_s", time.perf_counter() - started), 1),
        "cpu_s": round(ref.meta.get("solver", {}).get("solve_cpu_s", time.process_time() - cpu), 1),
        "iterations": ref.meta.get("solver", {}).get("iterations"), "first_lap_s": round(ref.first_lap_time_s, 3),
        "lap_s": round(ref.lap_time_s, 3), "nodes": len(ref.t_s),
    }]
    for name in controllers:
        env = RacingEnv(config, num_envs=starts, seed=7, dtype=torch.float64)
        kwargs = {"control_dt_s": env.control_dt_s, "delay_s": config.physics.delay_s}
        ctrl = (TrackingMPC(env.track, env.drone, ref, MPCConfig(), **kwargs) if name == "mpc"
                else ContouringMPC(env.track, env.drone, ref, MPCCConfig(), **kwargs))
        recorder = _Recorder(ctrl)
        t0 = time.perf_counter()
        summaries = fly_races(env, recorder, seed=7)
        solve = np.concatenate(recorder.solve_ms) if recorder.solve_ms else np.array([np.nan])
        laps_s = [t for s in summaries for t in s.lap_times_s]
        crashes: dict[str, int] = {}
        for s in summaries:
            if not s.success:
                crashes[s.outcome] = crashes.get(s.outcome, 0) + 1
        lines.append({
            "kind": "controller", "track": track, "controller": name, "starts": starts, "noise_m": noise_m,
            "solver": ctrl.config.solver, "solve_ms_p50": round(float(np.percentile(solve, 50)), 2),
            "solve_ms_p99": round(float(np.percentile(solve, 99)), 2), "fail_frac": round(recorder.failed / max(recorder.steps, 1), 4),
            "success": sum(s.success for s in summaries), "lap_s_mean": round(float(np.mean(laps_s)), 3) if laps_s else None,
            "lap_s_best": round(float(np.min(laps_s)), 3) if laps_s else None, "outcomes": crashes,
            "wall_s": round(time.perf_counter() - t0, 1),
        })
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.optimal_control", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON lines only (the default prints them too)")
    parser.add_argument("--tracks", nargs="+", default=["split_s", "marv_like"])
    parser.add_argument("--controllers", nargs="*", default=["mpc", "mpcc"], choices=["mpc", "mpcc"])
    parser.add_argument("--starts", type=int, default=50)
    parser.add_argument("--noise-m", type=float, default=0.3, help="race-start position noise, per axis")
    parser.add_argument("--laps", type=int, default=2)
    parser.add_argument("--max-time-s", type=float, default=30.0)
    parser.add_argument("--cache-dir", type=Path,
                        default=Path(os.environ.get("RACING_STORAGE", "runs")) / "references")
    args = parser.parse_args(argv)
    extra = {"git_sha": _git_sha(), "machine": _machine()}
    for track in args.tracks:
        for line in run(track, args.controllers, args.starts, args.noise_m, args.laps, args.cache_dir, args.max_time_s):
            print(json.dumps({**line, **extra}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
