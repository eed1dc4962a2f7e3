"""A two-node cluster started with ``ray start`` (deploy/local-cluster.sh): flights only on the arena
node and one at a time, evaluations over both nodes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT
from tests.processes import free_ports

pytestmark = [pytest.mark.ray, pytest.mark.slow]

STARTED: dict[str, str] = {}  # what local-cluster.sh start printed
SPEC = """\
experiment: {name}
track: tests/data/tiny_loop.yaml
jobs:
  - kind: evaluate
    name: mc
    controllers: [{{name: baseline, type: baseline}}]
    initial_states: {{count: 4, seed: 1}}
    laps: 1
    max_time_s: 4  # where tasks run is what is tested, not the lap (the baseline's takes 10.4 s)
    rollouts_per_task: 1
  - kind: flight
    name: session
    controller: {{name: baseline, type: baseline}}
    laps: 1
    safety: {{max_time_s: 3}}
"""


@dataclass
class Cluster:
    address: str  # GCS, for --address
    jobs: str  # the Jobs API (dashboard), for --detach


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """The two nodes of deploy/local-cluster.sh on free ports, stopped by the PIDs the script recorded."""
    gcs, dashboard, client, agent_head, agent_arena = free_ports(5)
    env = {**os.environ, "RAY_PORT": str(gcs), "RAY_DASHBOARD_PORT": str(dashboard), "RAY_CLIENT_PORT": str(client),
           "RAY_AGENT_PORT_HEAD": str(agent_head), "RAY_AGENT_PORT_ARENA": str(agent_arena),
           "STATE_DIR": str(tmp_path_factory.mktemp("cluster-state")), "RAY": str(Path(sys.executable).parent / "ray")}
    env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)  # set by an embedded run in this process: no second node
    script = REPO_ROOT / "deploy" / "local-cluster.sh"
    started = subprocess.run([str(script), "start"], env=env, capture_output=True, text=True, timeout=300)
    STARTED["stdout"] = started.stdout
    try:
        assert started.returncode == 0, started.stdout + started.stderr
        yield Cluster(f"127.0.0.1:{gcs}", f"http://127.0.0.1:{dashboard}")
    finally:
        stopped = subprocess.run([str(script), "stop"], env=env, capture_output=True, text=True, timeout=120)
        assert stopped.returncode == 0, stopped.stdout + stopped.stderr


def _without_auth_env() -> dict[str, str]:
    """The environment of a fresh shell: nothing says token auth (a printed command must say it itself)."""
    return {k: v for k, v in os.environ.items() if k not in ("RAY_AUTH_MODE", "RAY_ADDRESS")}


def test_the_status_command_printed_by_local_cluster_works_as_printed(cluster):
    (line,) = [ln for ln in STARTED["stdout"].splitlines() if ln.startswith("status:")]
    for _ in range(30):  # the autoscaler's view lists the second node a few seconds after it started
        status = subprocess.run(["bash", "-c", line.removeprefix("status:").strip()], cwd=REPO_ROOT,
                                env=_without_auth_env(), capture_output=True, text=True, timeout=120)
        assert status.returncode == 0, line + "\n" + status.stdout + status.stderr
        if "arena" in status.stdout:
            break
        time.sleep(2)
    assert "arena" in status.stdout and "Active:" in status.stdout, status.stdout


def test_flights_hold_the_arena_and_evaluations_spread(cluster, tmp_path):
    storage = tmp_path / "storage"
    procs = []
    for name in ("one", "two"):
        spec = tmp_path / f"{name}.yaml"
        spec.write_text(SPEC.format(name=name))
        procs.append(subprocess.Popen([sys.executable, "-m", "platform.submit", str(spec), "--address", cluster.address,
                                       "--storage", str(storage)], cwd=REPO_ROOT, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True))
    outputs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(outputs)

    # a fresh process: ray reads RAY_AUTH_MODE when it is imported
    probe = (f"import json, ray; ray.init(address={cluster.address!r}, log_to_driver=False); "
             "print(json.dumps([[n['NodeID'], bool(n['Resources'].get('arena'))] for n in ray.nodes() if n['Alive']]))")
    listed = subprocess.run([sys.executable, "-c", probe], env={**os.environ, "RAY_AUTH_MODE": "token"}, cwd=tmp_path,
                            capture_output=True, text=True, timeout=120)
    alive = json.loads(listed.stdout.strip().splitlines()[-1])
    arena = {node for node, has_arena in alive if has_arena}
    nodes = {node for node, _ in alive}
    assert len(nodes) == 2 and len(arena) == 1
    done = [json.loads(p.read_text()) for p in storage.glob("experiments/*/done/*.json")]
    flights = sorted((d for d in done if d["kind"] == "flight"), key=lambda d: d["started_unix_s"])
    evaluations = [d for d in done if d["kind"] == "evaluate"]
    assert len(flights) == 2 and len(evaluations) == 8
    assert {f["node_id"] for f in flights} == arena
    assert flights[0]["ended_unix_s"] <= flights[1]["started_unix_s"]  # never two at once
    # each flew its own virtual drone process over UDP (the default driver), which ended with its session
    assert [f["driver"] for f in flights] == ["virtual", "virtual"] and all(f.get("virtual_drone_pid") for f in flights)
    # each ended as a session may: its time limit, a supervisor stop, or its pre-flight check refusing
    # to fly. On this shared 2-core machine the evaluations beside them starve a 100 Hz loop: runs
    # saw 91 missed deadlines in 171 cycles, a deadline_misses stop, and a controller call of 14.8 ms
    # refused before take-off (more than half the period)
    assert all(f["outcome"] in ("time_limit", "preflight_failed") or f["outcome"].startswith("failsafe: ")
               for f in flights), [(f["outcome"], f["steps"], f["deadline_misses"], f.get("preflight")) for f in flights]
    assert {e["node_id"] for e in evaluations} == nodes  # both nodes did evaluation work


def test_detach_submits_through_the_jobs_api(cluster, tmp_path):
    spec = tmp_path / "detached.yaml"
    spec.write_text(SPEC.format(name="detached").split("  - kind: flight")[0].replace("count: 4", "count: 2"))
    storage = tmp_path / "storage"
    submitted = subprocess.run([sys.executable, "-m", "platform.submit", str(spec), "--address", cluster.jobs,
                                "--storage", str(storage), "--detach", "--set", "jobs.mc.laps=1"],
                               cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert submitted.returncode == 0, submitted.stdout + submitted.stderr
    (exp,) = [p.name for p in (storage / "experiments").iterdir()]
    assert f"submitted job {exp}" in submitted.stdout
    wait = ("import sys, time\nfrom ray.job_submission import JobSubmissionClient, JobStatus\n"
            f"c = JobSubmissionClient({cluster.jobs!r})\n"
            f"for _ in range(600):\n    s = c.get_job_status({exp!r})\n"
            "    if s in (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.STOPPED): break\n    time.sleep(0.5)\n"
            f"print(s); print(c.get_job_logs({exp!r})[-3000:])\n")
    status = subprocess.run([sys.executable, "-c", wait], env={**os.environ, "RAY_AUTH_MODE": "token"}, cwd=tmp_path,
                            capture_output=True, text=True, timeout=400)
    assert status.stdout.startswith("SUCCEEDED"), status.stdout + status.stderr
    # the follow-up command it printed works as printed, in a shell that says nothing of token auth
    (line,) = [ln for ln in submitted.stdout.splitlines() if "follow it with:" in ln]
    printed = line.split("follow it with:", 1)[1].strip()
    assert printed.startswith("RAY_AUTH_MODE=token ")
    logs = subprocess.run(["bash", "-c", printed], cwd=REPO_ROOT, env=_without_auth_env(), capture_output=True,
                          text=True, timeout=120)
    assert logs.returncode == 0, printed + "\n" + logs.stdout + logs.stderr
    assert f"experiment {exp}" in logs.stdout
    done = sorted(p.stem for p in (storage / "experiments" / exp / "done").glob("*.json"))
    assert done == ["mc-baseline-nominal-000", "mc-baseline-nominal-001"]
