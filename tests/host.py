"""Was this host fit to run a real-time test? Measured while the test runs, independent of our code.

The flight tests fly a loop against the virtual drone in real time (10-20 ms periods). On a shared
2-vCPU VM the host is sometimes not fit for that: the hypervisor takes the vCPUs away (steal time
9-26 % measured on busy days, MPC solves 4x slower than on a quiet day) or wake-ups come tens of ms
late; the loop then misses its deadlines or the state arrives stale, and the supervisor trips, as it
should. Such a failure says nothing of our code, so a test marked ``realtime`` that fails while the
watch saw an unfit host is reported as skipped, with the figures (tests/conftest.py); one that fails
on a fit host fails. A test that passes passes whatever the host.

The watch: ``/proc/stat``'s steal share of CPU time over the test, and a sleeper subprocess (stdlib
only) that waits 2 ms at a time and records how late each wake-up came. The sleeper runs SCHED_FIFO
at priority 50 where allowed, above the flight's own real-time processes (priority 10: on a quiet
host, beside a flight, a normal-priority sleeper's wake-ups were P99 4.9-5.4 ms late, our load and
not the host's), so its lateness is the host's; elsewhere it runs at normal priority.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

# limits of a fit host, for the 10-20 ms periods of the flight tests and their bounds (a kill within 5
# cycles, stale_state_s 100 ms). Measured on the 2-vCPU AMD VM on 2026-12-21 (evening, MPC solves 4x
# slower than that afternoon): idle, steal 1-7 %, wake-ups P99 2-4 ms, max 10-39 ms; the kept
# policy's 100 Hz lap passed at 14 % steal; the MPC's 50 Hz lap failed at 17-20 % (43-69 % of its
# deadlines missed, wake-ups P99 11-19 ms, max 113-276 ms), the last CI's flight tests at 20-29 %,
# and beside a second busy xdist worker steal reached 35-47 % (the hypervisor gives the two vCPUs
# about one core then).
MAX_STEAL_FRACTION = 0.10
MAX_WAKE_P99_MS = 5.0
MAX_WAKE_MS = 50.0

_SLEEPER = r"""
import json, os, select, sys, time
try:  # above the flight's own SCHED_FIFO processes (priority 10), so their load is not counted
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    fifo = True
except (AttributeError, OSError):
    fifo = False
late = []
while True:
    t = time.perf_counter()
    ready, _, _ = select.select([sys.stdin], [], [], 0.002)
    if ready:
        break
    late.append((time.perf_counter() - t - 0.002) * 1e3)
late.sort()
n = len(late)
print(json.dumps({"wakeups": n, "p99_ms": late[int(0.99 * (n - 1))] if n else 0.0, "max_ms": late[-1] if n else 0.0,
                  "fifo": fifo}), flush=True)
"""


def _cpu_times() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs, or None where there is no /proc/stat."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return None
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


@dataclass(frozen=True)
class HostFigures:
    seconds: float
    steal_fraction: float | None
    wakeups: int
    wake_p99_ms: float
    wake_max_ms: float
    sleeper_fifo: bool = False

    def unfit(self) -> str | None:
        """Why the host was not fit for a real-time loop during the test, or None."""
        why = []
        if self.steal_fraction is not None and self.steal_fraction > MAX_STEAL_FRACTION:
            why.append(f"steal {100 * self.steal_fraction:.0f} % of CPU time (limit {100 * MAX_STEAL_FRACTION:.0f} %)")
        if self.wake_p99_ms > MAX_WAKE_P99_MS:
            why.append(f"wake-ups P99 {self.wake_p99_ms:.1f} ms late (limit {MAX_WAKE_P99_MS} ms)")
        if self.wake_max_ms > MAX_WAKE_MS:
            why.append(f"a wake-up {self.wake_max_ms:.0f} ms late (limit {MAX_WAKE_MS:.0f} ms)")
        return "; ".join(why) or None

    def __str__(self) -> str:
        steal = "n/a" if self.steal_fraction is None else f"{100 * self.steal_fraction:.1f} %"
        return (f"over {self.seconds:.1f} s: steal {steal}, {self.wakeups} wake-ups"
                f"{' (SCHED_FIFO 50)' if self.sleeper_fifo else ''} P99 {self.wake_p99_ms:.2f} ms late, max {self.wake_max_ms:.1f} ms")


class HostWatch:
    """Started before the test, stopped after it (by the process it started, by PID only)."""

    def __init__(self) -> None:
        self._figures: HostFigures | None = None
        self._started = time.monotonic()
        self._cpu = _cpu_times()
        self._proc = subprocess.Popen([sys.executable, "-c", _SLEEPER], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, text=True)

    def stop(self) -> HostFigures:
        """The figures from the start to the first call of stop (later calls return the same)."""
        if self._figures is None:
            self._figures = self._measure()
        return self._figures

    def _measure(self) -> HostFigures:
        seconds = time.monotonic() - self._started
        cpu = _cpu_times()
        steal = None
        if self._cpu is not None and cpu is not None and cpu[1] > self._cpu[1]:
            steal = (cpu[0] - self._cpu[0]) / (cpu[1] - self._cpu[1])
        try:
            out, _ = self._proc.communicate(input="stop\n", timeout=10)
            sleeper = json.loads(out)
        except (subprocess.TimeoutExpired, ValueError):
            self._proc.kill()
            self._proc.wait()
            sleeper = {"wakeups": 0, "p99_ms": float("inf"), "max_ms": float("inf")}
        return HostFigures(seconds=seconds, steal_fraction=steal, wakeups=sleeper["wakeups"],
                           wake_p99_ms=sleeper["p99_ms"], wake_max_ms=sleeper["max_ms"], sleeper_fifo=sleeper.get("fifo", False))
