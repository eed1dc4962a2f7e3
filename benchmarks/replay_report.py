"""Replay and report speed: ``python -m benchmarks.replay_report --json``.

Builds an experiment of N logged rollouts (baseline pilot on the tiny loop, one lap each, full
telemetry) in a temporary storage root, indexes it, then times

- ``replay``: one lap into a Rerun recording (``platform.replay --lap ID --save``), in process and
  as a fresh ``python -m`` command (interpreter start and imports included);
- ``report``: ``platform.report EXPERIMENT --out DIR`` over all N rollouts, the same two ways.

One JSON object per line.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.context import emit

REPO = Path(__file__).resolve().parents[1]


def build(root: Path, rollouts: int, batch: int) -> str:
    from controllers.baseline import BaselinePilot
    from datasets.indexer import index
    from datasets.sim_source import RolloutLogger
    from datasets.writer import RolloutInfo, rollout_path
    from sim.config import RacingConfig
    from sim.env import RacingEnv
    from workers.race import fly_races

    track = str(REPO / "tests" / "data" / "tiny_loop.yaml")
    config = RacingConfig(track=track, laps=1, max_time_s=20.0, initial_state={"race_start_noise_m": 0.3})
    for first in range(0, rollouts, batch):
        n = min(batch, rollouts - first)
        env = RacingEnv(config, num_envs=n, seed=first)
        infos = [RolloutInfo("bench", f"run{first:04d}", f"r{first + i:04d}", controller="baseline", pilot="baseline",
                             pilot_kind="scripted", track="tiny", drone="race_4s") for i in range(n)]
        logger = RolloutLogger([rollout_path(root, "bench", i.run_id, i.rollout_id) for i in infos], infos, env.track.spec,
                               control_dt_s=env.control_dt_s, attachments={"track.yaml": ("text/yaml", Path(track).read_bytes())})
        fly_races(env, BaselinePilot(env.track, env.drone), seed=first, logger=logger)
    index(root)
    return "bench"


def timed(fn) -> float:
    t0 = time.perf_counter()
    assert fn() == 0
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="JSON lines (the default output)")
    parser.add_argument("--rollouts", type=int, default=300)
    args = parser.parse_args(argv)
    from datasets.catalog import connect, run_query
    from platform import replay, report

    work = Path(tempfile.mkdtemp(prefix="bench-replay-"))
    try:
        t0 = time.perf_counter()
        exp = build(work, args.rollouts, 100)
        build_s = time.perf_counter() - t0
        lap = run_query(connect(work), "SELECT lap_id FROM laps WHERE complete LIMIT 1").column("lap_id")[0].as_py()
        rrd = work / "lap.rrd"
        replay_in = timed(lambda: replay.main(["--storage", str(work), "--lap", lap, "--save", str(rrd)]))
        command = [sys.executable, "-m", "platform.replay", "--storage", str(work), "--lap", lap, "--save", str(rrd)]
        replay_cmd = timed(lambda: subprocess.run(command, cwd=REPO, capture_output=True).returncode)
        emit({"benchmark": "replay", "laps": 1, "in_process_s": round(replay_in, 2), "command_s": round(replay_cmd, 2)})
        out = work / "report"
        report_in = timed(lambda: report.main([exp, "--storage", str(work), "--out", str(out)]))
        command = [sys.executable, "-m", "platform.report", exp, "--storage", str(work), "--out", str(out)]
        report_cmd = timed(lambda: subprocess.run(command, cwd=REPO, capture_output=True).returncode)
        emit({"benchmark": "report", "rollouts": args.rollouts, "in_process_s": round(report_in, 2),
              "command_s": round(report_cmd, 2), "build_experiment_s": round(build_s, 1)})
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
