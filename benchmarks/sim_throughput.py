"""Throughput of the batched quadrotor step: ``python -m benchmarks.sim_throughput --json``.

One JSON object per line: ``model``, ``num_envs``, ``env_steps_per_s`` (a step = one 10 ms control
step with its 4 substeps), plus ``mode`` (eager | jit | aot), ``scope`` (physics = the pure
step; env = RacingEnv.step with task, reward and observation), ``step_us`` (one batched step),
``cpu_step_us`` (the process's CPU time per step, all threads: steadier than the wall clock on a
shared machine; up to twice ``step_us`` when two threads are busy), ``warmup_s`` (compile time),
``peak_rss_mb`` (the measuring process) and ``state_mb`` (params + state tensors). Each
configuration runs in a fresh subprocess, so memory and compile caches do not leak between them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

from benchmarks.context import emit

DEFAULT_ENVS = (1, 64, 1024, 4096, 16384)


def _measure(model: str, num_envs: int, mode: str, scope: str, seconds: float, threads: int,
             inductor: dict[str, object]) -> dict:
    import torch

    from sim import compiled

    compiled.INDUCTOR_OPTIONS.update(inductor)  # the jit paths read it when they compile

    from sim.config import RacingConfig
    from sim.env import RacingEnv

    torch.set_num_threads(threads)
    started = time.perf_counter()
    env = RacingEnv(RacingConfig(model=model), num_envs=num_envs, compile={"eager": False}.get(mode, mode))
    env.reset(seed=0)
    hover = env.state.command_history[:, 0].clone()
    if scope == "physics":
        step = env._physics_step  # noqa: SLF001 - the benchmark measures the bare step (eager or AOT)
        if mode == "jit":  # the env compiles it fused into its race step; here it is compiled alone
            from sim.compiled import jit

            step = jit(step)
        params = env.params
        state = step(params, env.state, hover)

        def run() -> None:
            nonlocal state
            state = step(params, state, hover)
    else:
        from sim.task import command_to_action

        action = command_to_action(env.params, hover)
        env.step(action)

        def run() -> None:
            env.step(action)

    for _ in range(3):
        run()
    warmup_s = time.perf_counter() - started
    reps, elapsed = 1, 0.0
    while True:  # grow the batch of calls until one measurement lasts long enough
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(reps):
            run()
        elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
        if elapsed >= seconds:
            break
        reps = max(reps * 2, int(reps * seconds / max(elapsed, 1e-6) * 1.1))
    step_s = elapsed / reps
    state_bytes = sum(t.numel() * t.element_size() for t in (*env.params, *env.state))
    return {
        "model": model,
        "num_envs": num_envs,
        "env_steps_per_s": round(num_envs / step_s),
        "step_us": round(step_s * 1e6, 2),
        "cpu_step_us": round(cpu / reps * 1e6, 2),
        "mode": mode,
        "scope": scope,
        "threads": threads,
        "warmup_s": round(warmup_s, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "state_mb": round(state_bytes / 2**20, 2),
        "inductor_options": dict(compiled.INDUCTOR_OPTIONS) if mode == "jit" else {},
    }


def _configs(envs: list[int], modes: list[str], scopes: list[str]) -> list[tuple[int, str, str]]:
    out = []
    for scope in scopes:
        for n in envs:
            for mode in modes:
                if mode == "aot" and (n > 64 or scope != "physics"):
                    continue  # the one-env path; batches use jit
                out.append((n, mode, scope))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.sim_throughput", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON lines only (the default prints them too)")
    parser.add_argument("--model", default="nominal")
    parser.add_argument("--num-envs", type=int, nargs="+", default=list(DEFAULT_ENVS))
    parser.add_argument("--modes", nargs="+", default=["jit", "aot", "eager"], choices=["eager", "jit", "aot"])
    parser.add_argument("--scopes", nargs="+", default=["physics", "env"], choices=["physics", "env"])
    parser.add_argument("--seconds", type=float, default=2.0, help="length of each measurement")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--inductor", action="append", default=[], metavar="KEY=VALUE",
                        help="override an inductor option of the jit paths (sim.compiled.INDUCTOR_OPTIONS) for an A/B, "
                             "e.g. cpp.enable_tiling_heuristics=true (the scalar code of before 2026-12-18); repeatable")
    parser.add_argument("--one", nargs=3, metavar=("N", "MODE", "SCOPE"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    inductor = {}
    for item in args.inductor:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--inductor takes KEY=VALUE, got {item!r}")
        inductor[key] = json.loads(value)  # true, false, numbers; strings in quotes
    if args.one:
        n, mode, scope = int(args.one[0]), args.one[1], args.one[2]
        threads = 1 if n <= 64 else args.threads  # thread start-up costs more than it gives on tiny batches
        emit(_measure(args.model, n, mode, scope, args.seconds, threads, inductor))
        return 0
    failed = 0
    for n, mode, scope in _configs(args.num_envs, args.modes, args.scopes):
        command = [sys.executable, "-m", "benchmarks.sim_throughput", "--one", str(n), mode, scope,
                   "--model", args.model, "--seconds", str(args.seconds), "--threads", str(args.threads),
                   *(f"--inductor={item}" for item in args.inductor)]
        done = subprocess.run(command, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            failed += 1
            emit({"model": args.model, "num_envs": n, "mode": mode, "scope": scope,
                  "error": done.stderr.strip().splitlines()[-1:]})
        else:
            print(done.stdout.strip(), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
