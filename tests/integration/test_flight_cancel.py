"""Ctrl-C of ``platform.submit`` while a flight flies: submit cancels the flight's Ray task
(ray.cancel), which the session turns into its supervisor's kill trigger: the vehicle is disarmed,
the session's file and index name the trigger, and the driver prints the session's summary before
it exits 130. Real processes throughout: the driver, its embedded Ray, the flight task and the
virtual drone over UDP; only the driver is signalled, by its PID."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from tests.conftest import REPO_ROOT
from tests.integration.test_flight_link import read_events
from tests.integration.test_interrupt import Output, _alive, _wait_for
from tests.processes import descendants, kill, like_a_terminal, settled_sigint_disposition, sigint_disposition

pytestmark = [pytest.mark.ray, pytest.mark.slow, pytest.mark.realtime]  # the kill must beat the flight's other triggers (tests/host.py)

SPEC = """\
experiment: cancel
track: tests/data/tiny_loop.yaml
jobs:
  - kind: flight
    name: session
    controller: {name: baseline, type: baseline}
    laps: 5
    rate_hz: 50
    safety: {max_time_s: 60, land_timeout_s: 2.0}
"""


def test_ctrl_c_of_submit_cancels_the_flight_task_which_trips_the_kill_trigger_and_disarms(tmp_path):
    import duckdb

    from datasets.reader import read_rollout

    spec = tmp_path / "flight.yaml"
    spec.write_text(SPEC)
    storage = tmp_path / "storage"
    proc = subprocess.Popen([sys.executable, "-m", "platform.submit", str(spec), "--storage", str(storage),
                             "--num-cpus", "2"], cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True, env={**os.environ, "COLUMNS": "200"},
                            preexec_fn=like_a_terminal)
    output = Output(proc)
    started: list[psutil.Process] = []
    try:
        def flying() -> bool:
            return any(e["kind"] == "armed" for path in storage.glob("logs/*/*/virtual_drone.jsonl")
                       for e in read_events(path)) or proc.poll() is not None

        assert _wait_for(flying, 120), output.join()
        assert proc.poll() is None, output.join()
        time.sleep(1.0)  # flying its laps (5 laps, 60 s: it would fly on long after the test)
        started = descendants(proc.pid)
        assert settled_sigint_disposition(proc.pid) == "caught", sigint_disposition(proc.pid)  # KeyboardInterrupt's handler
        sent = time.monotonic()
        os.kill(proc.pid, signal.SIGINT)  # submit's Ctrl-C: SIGINT to the driver, which cancels the task
        rc = proc.wait(timeout=90)
    finally:
        if proc.poll() is None:
            kill([psutil.Process(proc.pid), *descendants(proc.pid)])
    text = output.join()
    assert rc == 130 and "interrupted" in text and "Traceback" not in text, text[-4000:]
    # the driver printed the session's summary: the kill trigger and its response
    line = next((x for x in text.splitlines() if x.startswith("flight session-000:")), None)
    assert line is not None and "failsafe: kill" in line and "-> disarm" in line, text[-4000:]
    (run,) = storage.glob("logs/*/session-000")
    experiment = run.parent.name
    drone = read_events(run / "virtual_drone.jsonl")
    disarmed = next(e for e in drone if e["kind"] == "disarmed")
    assert "forced" in disarmed["why"]  # in the air: the kill response's forced disarm
    assert disarmed["t_monotonic_s"] - sent < 5.0, disarmed["t_monotonic_s"] - sent  # Ray's cancel, then 1 cycle
    # the file and the index name the trigger; the done marker keeps a resume from flying it again over the same names
    (failsafe,) = [e for e in read_rollout(run / "session.mcap", telemetry=False).events if e["kind"] == "failsafe"]
    assert failsafe["reason"] == "kill" and failsafe["response"] == "disarm"
    rows = duckdb.sql(f"SELECT failsafe_reason, outcome FROM read_parquet('{storage}/index/rollouts/*/*.parquet') "
                      f"WHERE experiment_id = '{experiment}'").fetchall()
    assert rows == [("kill", rows[0][1])], rows
    done = json.loads((storage / "experiments" / experiment / "done" / "session-000.json").read_text())
    assert done["outcome"] == "failsafe: kill" and done["failsafe"]["reason"] == "kill"
    # the driver's Ray and the session's virtual drone are gone
    assert _wait_for(lambda: not _alive({p.pid for p in started}), 60), _alive({p.pid for p in started})
