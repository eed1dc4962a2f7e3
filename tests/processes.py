"""Processes and ports of the tests: only what a test started is ever signalled.

Tests share their machine with other users' Ray clusters, so nothing here selects processes by a
name or a command-line pattern: a test records the processes it started (its own subprocess and
that subprocess's descendants) and signals those PIDs only.
"""

from __future__ import annotations

import signal
import socket
import time

import psutil


def free_ports(n: int) -> list[int]:
    """``n`` distinct TCP ports free on 127.0.0.1 now (held open together, so never the same twice)."""
    sockets = [socket.socket() for _ in range(n)]
    try:
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


def descendants(pid: int) -> list[psutil.Process]:
    """Every live process below ``pid`` (children, grandchildren, ...)."""
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def titled(processes: list[psutil.Process], text: str) -> list[psutil.Process]:
    """The processes whose command line (a Ray worker's title, e.g. ``ray::run_eval_task``) holds ``text``."""
    out = []
    for p in processes:
        try:
            if text in " ".join(p.cmdline()):
                out.append(p)
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    return out


def kill(processes: list[psutil.Process], *, timeout_s: float = 30.0) -> None:
    """SIGKILL exactly these processes and wait until they are gone."""
    for p in processes:
        try:
            p.send_signal(signal.SIGKILL)
        except psutil.NoSuchProcess:
            continue
    psutil.wait_procs(processes, timeout=timeout_s)


def wait_gone(processes: list[psutil.Process], timeout_s: float = 60.0) -> list[psutil.Process]:
    """Wait for the processes to end by themselves; returns those still alive after ``timeout_s``."""
    end = time.monotonic() + timeout_s
    alive = list(processes)
    while alive and time.monotonic() < end:
        alive = [p for p in alive if _alive(p)]
        time.sleep(0.2)
    return alive


def _alive(process: psutil.Process) -> bool:
    try:
        return process.is_running() and process.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def like_a_terminal() -> None:
    """``preexec_fn`` of a child that a test Ctrl-C's: SIGINT at its default and unblocked, as a
    shell leaves it for a program it starts in the foreground. A child inherits an ignored or blocked
    SIGINT from the test's process (a pytest-xdist worker that has run other suites' code), and
    Python then installs no KeyboardInterrupt handler: the Ctrl-C would be lost."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def sigint_disposition(pid: int) -> str:
    """How process ``pid`` takes SIGINT now (Linux /proc): ``caught`` (Python's KeyboardInterrupt
    handler, or another), ``ignored``, ``blocked`` (by its main thread) or ``default``."""
    fields = {}
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            key, _, value = line.partition(":")
            fields[key] = value.strip()
    bit = 1 << (signal.SIGINT - 1)
    for key, name in (("SigBlk", "blocked"), ("SigIgn", "ignored"), ("SigCgt", "caught")):
        if int(fields.get(key, "0"), 16) & bit:
            return name
    return "default"


def settled_sigint_disposition(pid: int, timeout_s: float = 5.0) -> str:
    """:func:`sigint_disposition` once it is not ``blocked``: a main thread blocks every signal for
    a moment around starting a thread (one CI run read it in that moment), and a SIGINT sent then
    is pending, taken when it unblocks; ``blocked`` for ``timeout_s`` is returned as it is."""
    deadline = time.monotonic() + timeout_s
    state = sigint_disposition(pid)
    while state == "blocked" and time.monotonic() < deadline:
        time.sleep(0.05)
        state = sigint_disposition(pid)
    return state
