"""Ctrl-C of ``platform.submit`` during training: exit 130, an "interrupted" message (not a failure), what
finished kept, a resume command that works as printed, and no Ray process of the run left behind."""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from tests.conftest import REPO_ROOT
from tests.integration.test_embedded_ray import is_loopback
from tests.processes import like_a_terminal, settled_sigint_disposition, sigint_disposition

pytestmark = [pytest.mark.ray, pytest.mark.slow]  # one worker: run beside each other at the end of a loaded CI run, both Ctrl-C drivers once failed to exit in 180 s (not reproduced alone)

# the quickstart, shrunk: a long training of small batches that checkpoints every iteration, then the
# evaluation that depends on it (the one that used to fail with "left no checkpoint")
SHRINK = ["--set", "track=tests/data/tiny_loop.yaml", "--set", "jobs.ppo.total_steps=2000000",
          "--set", "jobs.ppo.config.ppo.num_envs=64", "--set", "jobs.ppo.checkpoint_every=1",
          "--set", "jobs.ppo.config.eval.every_iterations=1000", "--set", "jobs.table.initial_states.count=2"]


class Output:
    """The output of a child, read as it comes."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.text = ""
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            self.text += line

    def join(self) -> str:
        self._thread.join(timeout=30)
        return self.text


def _wait_for(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.5)
    return False


def _listening(pid: int) -> list:
    try:
        return [c for c in psutil.Process(pid).net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]
    except psutil.Error:
        return []


def _alive(pids: set[int]) -> list[str]:
    alive = []
    for pid in pids:
        try:
            p = psutil.Process(pid)
            if p.status() != psutil.STATUS_ZOMBIE:
                alive.append(f"{pid} {' '.join(p.cmdline())[:100]}")
        except psutil.NoSuchProcess:
            pass
    return alive


@pytest.mark.parametrize("to_group", [False, True], ids=["sigint-to-the-driver", "ctrl-c-to-the-process-group"])
def test_ctrl_c_during_training_exits_130_with_a_resume_command_that_works(tmp_path, to_group):
    storage = tmp_path / "storage"
    command = [sys.executable, "-m", "platform.submit", "examples/quickstart.yaml", "--storage", str(storage),
               "--num-cpus", "2", *SHRINK]
    proc = subprocess.Popen(command, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, env={**os.environ, "COLUMNS": "200"}, preexec_fn=like_a_terminal)
    output = Output(proc)
    ray_pids: set[int] = set()
    try:
        checkpoints = storage / "checkpoints"
        assert _wait_for(lambda: any(checkpoints.glob("*/*/checkpoint.pt")) or proc.poll() is not None, 400), \
            "training never checkpointed"
        assert proc.poll() is None, output.join()
        ray_pids = {p.pid for p in psutil.Process(proc.pid).children(recursive=True)}
        assert ray_pids, "no Ray process under the driver"
        # the CLI's own embedded Ray (ray is imported before start_ray runs) also listens on loopback only
        exposed = [(pid, c.laddr) for pid in {proc.pid, *ray_pids} for c in _listening(pid) if not is_loopback(c.laddr.ip)]
        assert exposed == [], exposed
        assert settled_sigint_disposition(proc.pid) == "caught", sigint_disposition(proc.pid)  # KeyboardInterrupt's handler
        if to_group:  # what a terminal does on Ctrl-C: the whole foreground process group
            os.killpg(proc.pid, signal.SIGINT)
        else:
            os.kill(proc.pid, signal.SIGINT)
        try:
            rc = proc.wait(timeout=180)
        except subprocess.TimeoutExpired:
            spy = Path(sys.executable).with_name("py-spy")  # Ray's dependency: where the driver hangs, if it does
            try:
                stacks = subprocess.run([str(spy), "dump", "--pid", str(proc.pid)], capture_output=True, text=True,
                                        timeout=60) if spy.exists() else None
            except subprocess.TimeoutExpired:
                stacks = None
            pytest.fail(f"the driver did not exit within 180 s of SIGINT; its output:\n{output.join()[-4000:]}"
                        + (f"\nits threads:\n{stacks.stdout[-6000:]}{stacks.stderr[-1000:]}" if stacks else ""))
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    text = output.join()
    assert rc == 130, text[-4000:]
    assert "interrupted" in text and "failed" not in text.lower(), text[-4000:]
    assert "Traceback" not in text, text[-4000:]
    (experiment,) = [p.name for p in (storage / "experiments").iterdir()]
    assert any((storage / "checkpoints" / experiment).glob("*/checkpoint.pt"))  # what it did is kept
    # the resume command, exactly as printed (checked with --dry-run: it validates the stored plan and spec)
    hint = [line for line in text.splitlines() if "--resume" in line]
    assert hint, text[-3000:]
    printed = hint[-1].split("continue with:", 1)[-1].strip()
    assert f"--resume {experiment}" in printed
    resumed = subprocess.run(shlex.split(printed) + ["--dry-run"], cwd=REPO_ROOT, capture_output=True, text=True,
                             timeout=300)
    assert resumed.returncode == 0, printed + "\n" + resumed.stdout[-2000:] + resumed.stderr[-2000:]
    assert f"plan of {experiment}" in resumed.stdout
    # its own Ray is shut down: every process that ran under the driver is gone
    assert _wait_for(lambda: not _alive(ray_pids), 60), _alive(ray_pids)
