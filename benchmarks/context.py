"""What every benchmark line carries: the code that was measured and the machine it ran on.

    emit({"benchmark": "indexing", "rows_per_s": ...})   # prints one JSON line with the context added

``git_sha``, ``git_dirty``, ``git_diff_sha256`` (see :mod:`datasets.provenance`), ``cpu_model``,
``cpu_cores`` (logical CPUs of the machine), ``cpu_cores_usable`` (those this process may run
on) and ``load_avg_1m`` (the machine's load average when the line is printed: on a shared machine
a figure means little without it), so a figure in BENCHMARKS.md can be traced to a commit and
compared only with figures from the same kind of machine under a similar load.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path
from typing import Any

from datasets.provenance import code_version


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo; "" where it cannot be read)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("model name", "Model", "cpu model"):
                return value.strip()
    except OSError:
        pass
    return ""


@functools.lru_cache(maxsize=1)
def run_code_version() -> dict[str, Any]:
    """The code version of this process, read once: every line (and a checkpoint a benchmark writes)
    names the code as it was at the first call, even if a commit lands during a long run."""
    return code_version().as_dict()


@functools.lru_cache(maxsize=1)
def context() -> dict[str, Any]:
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {**run_code_version(), "cpu_model": cpu_model(), "cpu_cores": os.cpu_count(),
            "cpu_cores_usable": usable}


def load_average() -> float | None:
    """The 1-minute load average (None where the platform has none)."""
    try:
        return round(os.getloadavg()[0], 2)
    except (AttributeError, OSError):
        return None


def with_context(line: dict[str, Any]) -> dict[str, Any]:
    return {**line, **context(), "load_avg_1m": load_average()}


def emit(line: dict[str, Any]) -> None:
    """Print ``line`` as one JSON line, with the code version and the machine added."""
    print(json.dumps(with_context(line)), flush=True)
