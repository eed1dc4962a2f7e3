"""Real-time scheduling of the flight loop (Linux SCHED_FIFO), best effort.

On the project's 2-core machine the 100 Hz loop shares its cores with the virtual drone and whatever
else runs: under the normal scheduler a cycle is preempted now and then, and the loop's P99 was
7.4-7.7 ms against a 5 ms budget; under SCHED_FIFO it was 4.9 ms with 0 missed deadlines, at the same
load (BENCHMARKS.md, flight loop). The priority applies to the calling thread and the threads it
starts afterwards (the supervisor's watchdog): the MCAP writer's thread, started before, keeps the
normal scheduler, so logging never preempts a cycle. The kernel's real-time throttling
(``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by default) keeps a hung loop from starving the machine.

SCHED_FIFO needs CAP_SYS_NICE or an rtprio limit (``ulimit -r``; ``/etc/security/limits.conf``:
``@arena - rtprio 20``); refused, the loop flies on the normal scheduler and says so.

:func:`cpu_latency` asks the kernel's PM QoS for a bound on how long an idle core may take to wake
(``/dev/cpu_dma_latency``, what ``cyclictest`` holds while it measures): at 0 an idle core polls
instead of halting. On a virtual machine a halted vCPU is the host's to deschedule, and the loop's
every sleep between cycles lets it halt (BENCHMARKS.md, flight loop: the loop was slower idle than
with training on both cores). The bound holds while the file is open, for the whole machine, and
ends with the process however it ends; it needs root (the file is ``crw------- root``).
"""

from __future__ import annotations

import contextlib
import os
import struct
from collections.abc import Iterator
from pathlib import Path

CPU_DMA_LATENCY = Path("/dev/cpu_dma_latency")


@contextlib.contextmanager
def realtime(priority: int) -> Iterator[str]:
    """SCHED_FIFO at ``priority`` (1-99) for the calling thread while inside, then its scheduler as
    before; yields what was got: ``"SCHED_FIFO <priority>"``, ``"off"`` (priority 0) or ``"refused: <why>"``."""
    if priority <= 0:
        yield "off"
        return
    if not hasattr(os, "sched_setscheduler"):
        yield "refused: no SCHED_FIFO on this platform"
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:  # PermissionError without CAP_SYS_NICE / rtprio limit
        yield f"refused: {exc.strerror or exc}"
        return
    try:
        yield f"SCHED_FIFO {priority}"
    finally:
        os.sched_setscheduler(0, policy, param)


def set_realtime(priority: int) -> str:
    """SCHED_FIFO for the calling thread for good (a process that only flies: the virtual drone)."""
    if priority <= 0:
        return "off"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f"refused: {getattr(exc, 'strerror', None) or exc}"
    return f"SCHED_FIFO {priority}"


@contextlib.contextmanager
def cpu_latency(limit_us: int | None, device: Path = CPU_DMA_LATENCY) -> Iterator[str]:
    """Hold a PM QoS bound of ``limit_us`` on the cores' wake-up latency while inside; yields what
    was got: ``"<limit> us"``, ``"off"`` (None) or ``"refused: <why>"`` (no such file, not root)."""
    if limit_us is None:
        yield "off"
        return
    try:
        fd = os.open(device, os.O_WRONLY)
    except OSError as exc:
        yield f"refused: {exc.strerror or exc} ({device})"
        return
    try:
        try:
            os.write(fd, struct.pack("i", int(limit_us)))  # the binary form; the kernel also takes hex text
            got = f"{int(limit_us)} us"
        except OSError as exc:
            got = f"refused: {exc.strerror or exc} ({device})"
        yield got
    finally:
        os.close(fd)  # the request ends here
