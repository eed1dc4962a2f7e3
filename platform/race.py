"""``python -m platform.race``: fly a few simulated races with the scripted baseline pilot.

A quick look at the simulator and the data pipeline from the command line, and the demo until the
submission CLI exists. Every race is streamed to MCAP under the storage root (``--no-log`` to
skip), the index and catalog are brought up to date, and one row per race and a summary are
printed.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

from rich.console import Console
from rich.table import Table

from controllers.baseline import BaselinePilot
from datasets.indexer import index, publish_run
from datasets.sim_source import RolloutLogger
from datasets.storage import Storage, check_id
from platform import cli
from platform.storage import finalize_experiment, open_storage
from sim.config import RacingConfig
from sim.env import RacingEnv
from sim.errors import BadInputError
from workers.evaluate import rollout_logger
from workers.race import fly_races


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m platform.race", description=__doc__.splitlines()[0])
    parser.add_argument("--track", default="split_s", help="track name or YAML path (default split_s)")
    parser.add_argument("--drone", default="race_4s", help="drone name or YAML path (default race_4s)")
    parser.add_argument("--races", type=int, default=8, help="number of races flown in parallel (default 8)")
    parser.add_argument("--laps", type=int, default=1, help="laps per race (default 1)")
    parser.add_argument("--noise-m", type=float, default=0.3, help="std of the start position, m (default 0.3)")
    parser.add_argument("--delay-s", type=float, default=0.04, help="actuation delay, s (default 0.04)")
    parser.add_argument("--max-time-s", type=float, default=120.0, help="time limit per race, s (default 120)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--storage", help="storage root (default $RACING_STORAGE or ./runs)")
    parser.add_argument("--experiment", help="experiment id (default race-<UTC time>)")
    parser.add_argument("--no-log", action="store_true", help="do not write MCAP logs")
    return parser


def _python() -> str:
    """How to call this interpreter from the repository root (``.venv/bin/python`` after make)."""
    exe = Path(sys.executable)
    try:
        return str(exe.relative_to(Path.cwd()))
    except ValueError:
        return "python"


def _logger(args: argparse.Namespace, config: RacingConfig, env: RacingEnv, pilot: BaselinePilot
            ) -> tuple[RolloutLogger, Storage, str]:
    store = open_storage(args.storage)
    experiment = args.experiment or datetime.now(UTC).strftime("race-%Y%m%d-%H%M%S")
    logger = rollout_logger(store.local, experiment, f"baseline-{env.track.spec.name}",
                            [f"race{i:03d}" for i in range(env.num_envs)], env, pilot, kind="evaluate",
                            controller_type="baseline", seeds=[args.seed] * env.num_envs,
                            attachments_json=config.model_dump_json(indent=2))
    return logger, store, experiment


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    console = cli.console()
    return cli.run(lambda: _main(args, console), console)


def _main(args: argparse.Namespace, console: Console) -> int:
    try:
        if args.races < 1:
            raise BadInputError("--races must be at least 1")
        if args.experiment is not None:
            check_id(args.experiment, "--experiment")
        config = RacingConfig.model_validate(
            {
                "track": args.track,
                "drone": args.drone,
                "laps": args.laps,
                "max_time_s": args.max_time_s,
                "physics": {"delay_s": args.delay_s},
                "initial_state": {"race_start_noise_m": args.noise_m},
            }
        )
        env = RacingEnv(config, num_envs=args.races, seed=args.seed)
    except BadInputError:
        raise
    except ValueError as exc:  # pydantic's ValidationError of the config
        raise BadInputError(str(exc)) from None
    pilot = BaselinePilot(env.track, env.drone)
    logger, store, experiment = (None, None, None) if args.no_log else _logger(args, config, env, pilot)
    started = time.perf_counter()
    summaries = fly_races(env, pilot, seed=args.seed, logger=logger)
    wall_s = time.perf_counter() - started

    table = Table(title=f"{args.races} races on {config.track} with {config.drone}, baseline pilot, {config.laps} lap(s)")
    for column in ("race", "outcome", "gates", "lap times (s)", "max speed (km/h)", "min gate margin (m)"):
        table.add_column(column, justify="right")
    for s in summaries:
        table.add_row(
            str(s.index),
            s.outcome,
            str(s.gates_passed),
            ", ".join(f"{t:.2f}" for t in s.lap_times_s) or "-",
            f"{s.max_speed_mps * 3.6:.1f}",
            f"{s.min_gate_margin_m:.2f}" if s.gates_passed else "-",
        )
    console.print(table)
    laps = [t for s in summaries for t in s.lap_times_s]
    finished = sum(s.success for s in summaries)
    simulated_s = sum(s.duration_s for s in summaries)
    console.print(
        f"finished {finished}/{len(summaries)}"
        + (f", lap time {statistics.mean(laps):.2f} ± {statistics.pstdev(laps):.2f} s over {len(laps)} laps" if laps else "")
        + f"; {simulated_s:.0f} s of flight simulated in {wall_s:.1f} s of wall clock",
        highlight=False,
    )
    if store is not None:
        report = index(store.local, experiments=[experiment])
        if store.remote:  # publish the run and its index
            publish_run(store, experiment, f"baseline-{env.track.spec.name}")
            finalize_experiment(store, experiment)
        console.print(
            f"logged {len(summaries)} rollouts to {store.uri_of(f'logs/{experiment}')} ({report.telemetry_rows} telemetry rows"
            f" indexed); query them:\n  {_python()} -m platform.query --storage {args.storage or store.uri} "
            f"\"SELECT rollout_id, lap_time_s, max_speed_kmh FROM lap_times WHERE experiment_id = '{experiment}'\"",
            highlight=False,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
