"""Logging and query figures: ``python -m benchmarks.logging --json`` (one JSON object per line).

1. ``eval_logging``: an evaluation rollout loop (baseline pilot, batched env) with full MCAP logging
   against none; ``logged_over_unlogged`` is the throughput ratio (target >= 0.95).
2. ``training_blocks``: block logging of training batches (one message per batch step, all envs),
   env-steps/s on one core (target >= 2,000,000).
3. ``indexing``: MCAP -> Parquet, telemetry rows/s (target >= 1,000,000).
4. ``lap_times_view``: the ``lap_times`` view over 1,000,000 laps (target <= 0.5 s).
5. ``per_lap_aggregate``: a per-lap aggregate over 10,000,000 telemetry rows (target <= 3 s).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from benchmarks.context import emit


def _emit(row: dict) -> None:
    emit(row)


def bench_eval_logging(tmp: Path, num_envs: int, steps: int, compile_mode: bool | str, repeats: int) -> dict:
    """The same evaluation loop without and with logging, alternated ``repeats`` times in one process.

    Each pair runs back to back on the same env (reset to the same seed), in alternating order, so
    a noisy neighbour slows both halves alike; the figure is the median of the pairs' ratios (CPU
    time agrees). ``logging_share`` is the time spent inside the logger's calls over the logged
    loop's time, a second, less noisy view of the same cost (it misses what logging does to the
    simulator's caches).
    """
    from controllers.baseline import BaselinePilot
    from datasets.sim_source import RolloutLogger
    from datasets.writer import RolloutInfo, rollout_path
    from sim.config import RacingConfig
    from sim.env import RacingEnv
    from workers.race import fly_races

    config = RacingConfig(laps=5, max_time_s=steps * 0.01, initial_state={"race_start_noise_m": 0.3})
    env = RacingEnv(config, num_envs=num_envs, seed=0, compile=compile_mode)
    pilot = BaselinePilot(env.track, env.drone)
    fly_races(env, pilot, seed=0)  # warm-up (and compilation)
    infos = [RolloutInfo("bench", "eval", f"r{i:04d}", controller="baseline") for i in range(num_envs)]

    inside = [0.0]

    def timed(method):
        def call(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                inside[0] += time.perf_counter() - t0
        return call

    def run(root: Path | None) -> tuple[float, float]:
        logger = None
        if root is not None:
            logger = RolloutLogger([rollout_path(root, "bench", "eval", i.rollout_id) for i in infos], infos,
                                   env.track.spec, control_dt_s=env.control_dt_s)
            for name in ("log_reset", "log_step", "end", "close"):
                setattr(logger, name, timed(getattr(logger, name)))
        started, cpu_started = time.perf_counter(), time.process_time()
        fly_races(env, pilot, seed=0, logger=logger)
        return time.perf_counter() - started, time.process_time() - cpu_started

    pairs, shares = [], []
    for r in range(repeats):
        root = tmp / f"eval{r}"
        inside[0] = 0.0
        if r % 2 == 0:
            plain, logged = run(None), run(root)
        else:
            logged, plain = run(root), run(None)
        shares.append(inside[0] / logged[0])
        shutil.rmtree(root, ignore_errors=True)
        pairs.append((plain, logged))
    ratios = sorted(p[0] / q[0] for p, q in pairs)
    cpu_ratios = sorted(p[1] / q[1] for p, q in pairs)
    median = ratios[len(ratios) // 2]
    return {"benchmark": "eval_logging", "num_envs": num_envs, "steps": steps, "env_mode": str(compile_mode or "eager"),
            "pairs": repeats, "unlogged_s": round(min(p[0] for p, _ in pairs), 3),
            "logged_s": round(min(q[0] for _, q in pairs), 3),
            "logged_over_unlogged": round(median, 3), "ratio_range": [round(ratios[0], 3), round(ratios[-1], 3)],
            "logged_over_unlogged_cpu": round(cpu_ratios[len(cpu_ratios) // 2], 3),
            "logging_share": round(sorted(shares)[len(shares) // 2], 4), "target": 0.95}


def bench_training_blocks(tmp: Path, num_envs: int, steps: int) -> dict:
    from datasets.training_log import TrainingLogger, TrainingLogPolicy
    from datasets.writer import RolloutInfo

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)

    def batch() -> dict[str, np.ndarray]:  # random state-like data: compresses about as badly as real states
        arrays = {"p_world_m": rng.normal(size=(num_envs, 3)) * 5, "v_world_mps": rng.normal(size=(num_envs, 3)) * 10,
                  "q_world_from_body_xyzw": rng.normal(size=(num_envs, 4)), "omega_body_radps": rng.normal(size=(num_envs, 3)),
                  "action": rng.uniform(-1, 1, (num_envs, 4)), "reward": rng.normal(size=num_envs)}
        arrays = {k: v.astype(np.float32) for k, v in arrays.items()}
        return arrays | {"done": rng.random(num_envs) < 0.01, "next_gate": rng.integers(0, 7, num_envs).astype(np.int8)}

    pool = [batch() for _ in range(24)]  # 24 distinct batches (~7 MB): more than a 4 MB chunk, so no free repeats
    path = tmp / "train.mcap"
    info = RolloutInfo("bench", "train", "worker-0", kind="train")
    started = time.perf_counter()
    with TrainingLogger(path, info, policy=TrainingLogPolicy()) as log:
        for step in range(steps):
            log.log_batch(step, pool[step % len(pool)])
    elapsed = time.perf_counter() - started
    bytes_per_step = sum(v.nbytes for v in pool[0].values()) / num_envs
    size = path.stat().st_size
    path.unlink()
    return {"benchmark": "training_blocks", "num_envs": num_envs, "batch_steps": steps,
            "env_steps_per_s": round(num_envs * steps / elapsed), "bytes_per_env_step": bytes_per_step,
            "file_mb": round(size / 2**20, 1), "compression": "zstd", "target": 2_000_000}


def _synthetic_rollouts(root: Path, rollouts: int, steps: int) -> None:
    from datasets.sim_source import RolloutLogger
    from datasets.writer import RolloutInfo, rollout_path
    from sim.drone import load_drone
    from sim.quadrotor import QuadState, make_params
    from sim.race import StepInfo
    from sim.track import load_track

    track = load_track("split_s")
    infos = [RolloutInfo("bench", "index", f"r{i:04d}", controller="synthetic", track="split_s") for i in range(rollouts)]
    logger = RolloutLogger([rollout_path(root, "bench", "index", i.rollout_id) for i in infos], infos, track, control_dt_s=0.01)
    params = make_params(load_drone("race_4s"), rollouts)
    n = rollouts
    gen = torch.Generator().manual_seed(0)
    p = torch.zeros(n, 3)
    false = torch.zeros(n, dtype=torch.bool)
    logger.log_reset(QuadState(p, p, torch.tensor([[0, 0, 0, 1.0]]).repeat(n, 1), p, torch.full((n, 4), 2.0),
                               torch.zeros(n, 2, 4)), params)
    for step in range(steps):
        p = p + torch.randn(n, 3, generator=gen) * 0.01
        state = QuadState(p, p, torch.tensor([[0, 0, 0, 1.0]]).repeat(n, 1), p, torch.full((n, 4), 2.0), torch.zeros(n, 2, 4))
        lap = torch.full((n,), step > 0 and step % 1000 == 0)
        info = StepInfo(t_s=torch.full((n,), step * 0.01), next_gate=torch.zeros(n, dtype=torch.long),
                        gates_passed=torch.zeros(n, dtype=torch.long), laps_completed=torch.zeros(n, dtype=torch.long),
                        gate_passed=lap, passed_gate=torch.full((n,), 6), pass_time_s=torch.full((n,), step * 0.01),
                        pass_speed_mps=torch.ones(n), pass_margin_m=torch.full((n,), 0.5), lap_completed=lap,
                        lap_time_s=torch.full((n,), 10.0), lap_timed=lap, crash_reason=torch.zeros(n, dtype=torch.long),
                        success=false)
        logger.log_step(state, params, torch.zeros(n, 4), torch.zeros(n), info)
    logger.close()


def bench_indexing(tmp: Path, rollouts: int, steps: int) -> dict:
    from datasets.indexer import index_run

    root = tmp / "indexing"
    _synthetic_rollouts(root, rollouts, steps)
    best = None
    for _ in range(2):
        started = time.perf_counter()
        report = index_run(root, "bench", "index")
        elapsed = time.perf_counter() - started
        best = elapsed if best is None else min(best, elapsed)
    mb = sum(p.stat().st_size for p in (root / "logs").rglob("*.mcap")) / 2**20
    shutil.rmtree(root, ignore_errors=True)
    return {"benchmark": "indexing", "files": rollouts, "telemetry_rows": report.telemetry_rows, "mcap_mb": round(mb, 1),
            "seconds": round(best, 3), "telemetry_rows_per_s": round(report.telemetry_rows / best), "target": 1_000_000}


def _constant(value: str, n: int) -> pa.Array:
    return pa.DictionaryArray.from_arrays(pa.array(np.zeros(n, dtype=np.int32)), pa.array([value])).cast(pa.string())


def _write_synthetic_table(root: Path, table: str, total_rows: int, fragments: int, make) -> None:
    from datasets.tables import SCHEMAS

    schema = SCHEMAS[table]
    per = total_rows // fragments
    for f in range(fragments):
        columns = make(f, per)
        arrays = [columns[field.name] if field.name in columns else pa.nulls(per, field.type) for field in schema]
        out = root / "index" / table / "experiment_id=bench" / f"run-{f:03d}.parquet"
        out.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_arrays(arrays, schema=schema), out, compression="zstd")


def _timed_query(root: Path, sql: str, repeats: int = 3) -> float:
    from datasets import connect, run_query

    con = connect(root)
    run_query(con, sql)  # warm the OS cache and the metadata
    best = None
    for _ in range(repeats):
        started = time.perf_counter()
        run_query(con, sql)
        elapsed = time.perf_counter() - started
        best = elapsed if best is None else min(best, elapsed)
    return best


def bench_lap_view(tmp: Path, laps: int) -> list[dict]:
    from datasets.catalog import build_catalog

    root = tmp / "laps"
    rng = np.random.default_rng(0)

    def make(f: int, n: int) -> dict:
        return {"rollout_id": pa.array([f"r{f:03d}-{i // 5}" for i in range(n)]), "run_id": _constant(f"run-{f:03d}", n),
                "controller": _constant(["rl", "mpc", "mpcc", "human"][f % 4], n), "pilot": _constant(f"pilot{f % 7}", n),
                "pilot_kind": _constant("policy", n), "model": _constant(["nominal", "realistic"][f % 2], n),
                "track": _constant("split_s", n), "lap_id": pa.array([f"bench/{f}/{i}" for i in range(n)]),
                "lap_index": pa.array(np.arange(n) % 5), "complete": pa.array(rng.random(n) > 0.05),
                "lap_time_s": pa.array(rng.normal(5.5, 0.4, n)), "max_speed_kmh": pa.array(rng.normal(90, 10, n)),
                "max_accel_g": pa.array(rng.normal(8, 1, n)), "throttle_saturation_frac": pa.array(rng.random(n) * 0.3),
                "min_gate_margin_m": pa.array(rng.random(n) * 0.6)}

    _write_synthetic_table(root, "laps", laps, 10, make)
    build_catalog(root)
    rows = []
    for label, sql in (
        ("group_by_controller_model", "SELECT controller, model, count(*) AS n, min(lap_time_s) AS best, avg(lap_time_s) AS mean "
                                      "FROM lap_times GROUP BY ALL"),
        ("top_10", "SELECT * FROM lap_times ORDER BY lap_time_s LIMIT 10"),
        ("pilot_comparison", "SELECT * FROM pilot_comparison"),
    ):
        rows.append({"benchmark": "lap_times_view", "query": label, "laps": laps, "seconds": round(_timed_query(root, sql), 3),
                     "target_s": 0.5 if label != "pilot_comparison" else None})
    shutil.rmtree(root, ignore_errors=True)
    return rows


def bench_per_lap_aggregate(tmp: Path, rows: int) -> dict:
    from datasets.catalog import build_catalog

    root = tmp / "telemetry"
    rng = np.random.default_rng(0)
    steps_per_rollout = 10_000

    def make(f: int, n: int) -> dict:
        index = np.arange(n)
        rollout = index // steps_per_rollout
        return {"rollout_id": pa.DictionaryArray.from_arrays(pa.array(rollout.astype(np.int32)),
                                                            pa.array([f"r{f:03d}-{k}" for k in range(n // steps_per_rollout + 1)])).cast(pa.string()),
                "run_id": _constant(f"run-{f:03d}", n), "controller": _constant("rl", n), "pilot": _constant("p", n),
                "pilot_kind": _constant("policy", n), "model": _constant("realistic", n), "track": _constant("split_s", n),
                "lap_index": pa.array((index % steps_per_rollout) // 500), "t_ns": pa.array((index % steps_per_rollout) * 10_000_000),
                "step": pa.array(index % steps_per_rollout), "speed_mps": pa.array(rng.random(n) * 30),
                "throttle0": pa.array(rng.random(n)), "throttle1": pa.array(rng.random(n)),
                "throttle2": pa.array(rng.random(n)), "throttle3": pa.array(rng.random(n)),
                "voltage_v": pa.array(16.8 - rng.random(n) * 2)}

    _write_synthetic_table(root, "telemetry", rows, 10, make)
    build_catalog(root)
    sql = ("SELECT run_id, rollout_id, lap_index, (max(t_ns) - min(t_ns)) / 1e9 AS lap_time_s, max(speed_mps) * 3.6 AS max_speed_kmh, "
           "avg((greatest(throttle0, throttle1, throttle2, throttle3) >= 0.99)::INT) AS saturation, "
           "min(voltage_v) AS min_v, max(voltage_v) - min(voltage_v) AS drop_v FROM telemetry GROUP BY ALL")
    seconds = _timed_query(root, sql)
    shutil.rmtree(root, ignore_errors=True)
    return {"benchmark": "per_lap_aggregate", "telemetry_rows": rows, "seconds": round(seconds, 3), "target_s": 3.0}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.logging", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="JSON lines (the only output format)")
    parser.add_argument("--quick", action="store_true", help="small sizes, to check the script runs")
    parser.add_argument("--only", nargs="+", choices=["eval", "blocks", "indexing", "laps", "telemetry"])
    args = parser.parse_args(argv)
    q = args.quick
    chosen = set(args.only or ["eval", "blocks", "indexing", "laps", "telemetry"])
    with tempfile.TemporaryDirectory(prefix="bench-logging-") as tmp_name:
        tmp = Path(tmp_name)
        if "eval" in chosen:
            _emit(bench_eval_logging(tmp, 4 if q else 16, 50 if q else 1000, False, 1 if q else 9))
        if "blocks" in chosen:
            _emit(bench_training_blocks(tmp, 256 if q else 4096, 10 if q else 300))
        if "indexing" in chosen:
            _emit(bench_indexing(tmp, 2 if q else 50, 200 if q else 20_000))
        if "laps" in chosen:
            for row in bench_lap_view(tmp, 10_000 if q else 1_000_000):
                _emit(row)
        if "telemetry" in chosen:
            _emit(bench_per_lap_aggregate(tmp, 100_000 if q else 10_000_000))
    return 0


if __name__ == "__main__":
    sys.exit(main())
