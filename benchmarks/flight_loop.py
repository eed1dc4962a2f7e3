"""The flight loop in real time: ``python -m benchmarks.flight_loop --json``.

Flies whole sessions (workers.flight.session.fly_session, no Ray) against the virtual drone over
real UDP on 127.0.0.1, at ``--rate-hz`` (100), with the kept PPO policy (examples/policies/; the
loop runs at ``--rate-hz`` and the policy at the rate it was trained at, 50 Hz, every k-th cycle with
its command held in between: ``rate_hz`` is the loop's, ``controller_rate_hz`` the policy's),
the scripted baseline, and with the tracking MPC (controllers/oc, rti, jit; its reference of split_s planned once and cached
under ``--cache-dir``, 1-2 minutes the first time), and prints one JSON line per controller (with
the code version, the machine and its load, benchmarks.context):

``cycles``, ``controller_calls``, ``loop_ms_p50`` / ``loop_ms_p99`` / ``loop_ms_max`` (the signal ``loop_time_ms``:
read the state, race bookkeeping, compute, send), ``log_ms_p99`` (logging the cycle's row, after its loop time
was taken) and ``work_ms_p99`` (the two together, the whole cycle's work), ``jitter_ms_p50`` / ``jitter_ms_p99`` (how late cycles
began), ``missed_per_1000`` (cycles that overran their period), ``link_latency_ms_p50`` (half the
TIMESYNC round trip), ``outcome``, ``laps_s``, ``scheduling`` (SCHED_FIFO or why not,
workers.flight.realtime), ``cpu_latency`` (the wake-up latency bound held, or why not), ``load_avg_before`` (the machine's 1-minute load
when the session began: the figures mean little without it). Targets: P99 loop time under half the
period, fewer than 1 missed deadline per 1,000 cycles with nothing else running.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.context import load_average, with_context
from platform.spec import FlightJob

POLICY = "examples/policies/split_s_race_4s.pt"
CONTROLLERS = {
    "ppo": {"name": "kept-policy", "type": "rl", "policy": {"checkpoint": POLICY}},
    "baseline": {"name": "baseline", "type": "baseline"},
    "mpc": {"name": "tt", "type": "mpc",
            "params": {"jit": True, "planner": {"thrust_fraction": 0.9}}},
}


def controller(which: str, args: argparse.Namespace) -> dict:
    """The controller entry of ``which``; the MPC's horizon from ``--mpc-horizon``."""
    entry = copy.deepcopy(CONTROLLERS[which])
    if which == "mpc":
        nodes, node_dt_s = args.mpc_horizon
        entry["params"].update(horizon_nodes=int(nodes), node_dt_s=float(node_dt_s))
    return entry


def session(which: str, args: argparse.Namespace, root: Path) -> dict:
    from datasets.reader import read_rollout
    from workers.flight.session import fly_session

    rate = args.rate_hz
    flight = {"task_id": f"{which}-000", "job": which, "seed": 0, "rate_hz": rate, "max_speed_mps": 30,
              "max_time_s": args.cycles / rate, "compile": args.compile, "controller": controller(which, args),
              "realtime_priority": args.realtime_priority, "cpu_latency_us": args.cpu_latency_us,
              "env": {"track": args.track, "laps": args.laps, "max_time_s": 600, "physics": {"control_hz": rate}},
              "drone": {"driver": "virtual", "virtual": {"compile": "aot"}},
              "safety": {"land_timeout_s": 1.0, "hover_s": 0.2, "on_end": "land", "max_consecutive_misses": 10_000,
                         # measured, not refused: the line's first_call_ms says whether the pre-flight check would pass
                         "max_first_call_s": 1.0}}
    references = args.cache_dir
    references.mkdir(parents=True, exist_ok=True)
    link = root / "references"
    if not link.exists():
        link.symlink_to(references.resolve(), target_is_directory=True)
    before = load_average()
    summary = fly_session(flight, root, "bench", {"kept-policy": POLICY})
    line = {"benchmark": "flight_loop", "controller": which, "rate_hz": summary.get("rate_hz", rate),
            "controller_rate_hz": summary.get("controller_rate_hz"), "controller_calls": summary.get("controller_calls"),
            "outcome": summary.get("outcome"),
            "laps_s": summary.get("laps_s"), "first_call_ms": summary.get("first_call_ms"), "load_avg_before": before,
            "compiled_bookkeeping": args.compile, "scheduling": summary.get("scheduling"),
            "cpu_latency": summary.get("cpu_latency"), "failsafe": (summary.get("failsafe") or {}).get("reason"),
            "failsafe_detail": (summary.get("failsafe") or {}).get("detail"),
            "controller_params": {k: v for k, v in flight["controller"].get("params", {}).items() if k != "planner"},
            "preflight_would_pass": summary.get("first_call_ms", 1e9) <= 500.0 / summary.get("rate_hz", rate)}
    if summary.get("logged"):
        tel = read_rollout(root / "logs" / "bench" / f"{which}-000" / "session.mcap").telemetry
        loop = tel["loop_time_ms"]
        flying = np.isfinite(loop)
        loop, jitter = loop[flying], tel["loop_jitter_ms"][flying]
        missed = tel["deadline_missed"][flying]
        latency = tel["link_latency_ms"][flying]
        latency = latency[np.isfinite(latency)]
        # a row's log_time_ms is the previous row's logging: the cycle's whole work is its loop time
        # plus the next row's log time
        logged = np.append(tel["log_time_ms"][1:], np.nan)[flying]
        work = loop + logged
        line.update(cycles=int(flying.sum()), loop_ms_p50=_q(loop, 50), loop_ms_p99=_q(loop, 99),
                    log_ms_p99=_q(logged[np.isfinite(logged)], 99), work_ms_p99=_q(work[np.isfinite(work)], 99),
                    loop_ms_max=round(float(loop.max()), 3), jitter_ms_p50=_q(jitter, 50), jitter_ms_p99=_q(jitter, 99),
                    missed=int(missed.sum()), missed_per_1000=round(1000 * float(missed.sum()) / max(int(flying.sum()), 1), 2),
                    link_latency_ms_p50=_q(latency, 50) if latency.size else None,
                    half_period_ms=500.0 / line["rate_hz"])
    return line


def _q(values: np.ndarray, q: float) -> float:
    return round(float(np.percentile(values, q)), 3)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.flight_loop", description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="JSON lines (the default output too)")
    parser.add_argument("--controllers", nargs="+", default=["ppo", "mpc", "baseline"], choices=sorted(CONTROLLERS))
    parser.add_argument("--rate-hz", type=float, default=100.0)
    parser.add_argument("--cycles", type=int, default=1500, help="the session's length in cycles (its time limit)")
    parser.add_argument("--track", default="split_s")
    parser.add_argument("--laps", type=int, default=2)
    parser.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                        help="compile the race bookkeeping (torch.compile, ~30 s once, cached)")
    parser.add_argument("--realtime-priority", type=int, default=10,
                        help="SCHED_FIFO priority of the loop and the virtual drone, as a flight job's default (0: normal scheduler)")
    parser.add_argument("--cpu-latency-us", type=int, default=FlightJob.model_fields["cpu_latency_us"].default,
                        help="the cores' wake-up latency bound while flying (PM QoS, /dev/cpu_dma_latency), as a "
                             "flight job's default; -1: none (the machine's own idle states)")
    parser.add_argument("--mpc-horizon", nargs=2, type=float, default=(20, 0.05), metavar=("NODES", "NODE_DT_S"),
                        help="the tracking MPC's horizon: nodes and node duration")
    parser.add_argument("--cache-dir", type=Path, default=Path(os.environ.get("RACING_STORAGE", "runs")) / "references",
                        help="planned MPC references (shared with benchmarks.optimal_control)")
    args = parser.parse_args(argv)
    args.cpu_latency_us = None if args.cpu_latency_us < 0 else args.cpu_latency_us
    with tempfile.TemporaryDirectory(prefix="flight-bench-") as tmp:
        for which in args.controllers:
            print(json.dumps(with_context(session(which, args, Path(tmp)))), file=sys.stdout, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
