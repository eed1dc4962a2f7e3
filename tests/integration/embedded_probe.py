"""Run by tests/integration/test_embedded_ray.py in a fresh process (``python -m``, from the repository
root): start the embedded Ray exactly as ``platform.submit`` does (``start_ray``), then report what
it exposes as one JSON line ``PROBE {...}``: every listening socket of every process it started (the
driver, GCS, raylet, dashboard and its agents, workers), its temp and session dirs, and whether a
client without the token got in (the GCS over gRPC, the dashboard agent's Jobs API over HTTP).

    python -m tests.integration.embedded_probe STORAGE_ROOT
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request

import psutil

from platform.runner import RunSettings, start_ray

# a client that sends no token: auth mode off on its side and no token anywhere it looks
UNAUTHENTICATED_CLIENT = """
import sys, ray
ray.init(address=sys.argv[1], log_to_driver=False)
print("UNAUTHENTICATED-TASK-RAN", ray.get(ray.remote(lambda: 41 + 1).remote()))
"""


def listening_sockets(processes: list[psutil.Process]) -> list[dict]:
    found = []
    for proc in processes:
        try:
            name = os.path.basename(proc.cmdline()[0]) if proc.cmdline() else proc.name()
            connections = proc.net_connections(kind="inet")
        except psutil.Error:
            continue
        for c in connections:
            if c.status == psutil.CONN_LISTEN or (c.type == socket.SOCK_DGRAM and not c.raddr):
                found.append({"pid": proc.pid, "process": name, "ip": c.laddr.ip, "port": c.laddr.port})
    return found


def unauthenticated_client(gcs_address: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH")}
    env.update(RAY_AUTH_MODE="disabled", HOME="/nonexistent-home", RAY_gcs_rpc_server_reconnect_timeout_s="5")
    try:
        done = subprocess.run([sys.executable, "-c", UNAUTHENTICATED_CLIENT, gcs_address], env=env, cwd="/",
                              capture_output=True, text=True, timeout=90)
    except subprocess.TimeoutExpired:
        return {"ran_task": False, "rc": None, "tail": "timed out"}
    return {"ran_task": "UNAUTHENTICATED-TASK-RAN 42" in done.stdout, "rc": done.returncode,
            "tail": (done.stdout + done.stderr)[-1500:]}


def http_status(url: str, wait_s: float = 60.0) -> int | None:
    """The HTTP status of ``url``; None if nothing answered within ``wait_s`` (the dashboard agent
    starts its HTTP server some seconds after ``ray.init`` returns, later still on a loaded machine)."""
    end = time.monotonic() + wait_s
    while True:
        try:
            with urllib.request.urlopen(url, timeout=10) as response:  # noqa: S310 - loopback only
                return response.status
        except urllib.error.HTTPError as exc:
            return exc.code
        except OSError:
            if time.monotonic() > end:
                return None
            time.sleep(0.5)


def _worker_pid() -> int:
    return os.getpid()


def main() -> int:
    start_ray(RunSettings(root=sys.argv[1], num_cpus=1))
    import ray

    ray.get(ray.remote(num_cpus=0)(_worker_pid).remote())  # a worker process is up
    node = ray._private.worker._global_node
    me = psutil.Process()
    processes = [me, *me.children(recursive=True)]
    agent_port = node.dashboard_agent_listen_port
    report = {
        "sockets": listening_sockets(processes),
        "pids": [p.pid for p in processes],
        "temp_dir": node.get_temp_dir_path(),
        "session_dir": node.get_session_dir_path(),
        "gcs_address": node.gcs_address,
        "node_ip": node.node_ip_address,
        "auth_mode_env": os.environ.get("RAY_AUTH_MODE"),
        "agent_jobs_api_status": http_status(f"http://127.0.0.1:{agent_port}/api/job_agent/jobs/x/logs"),
        # over loopback only, whatever address the node advertises
        "unauthenticated_client": unauthenticated_client(f"127.0.0.1:{node.gcs_address.rsplit(':', 1)[1]}"),
    }
    print("PROBE " + json.dumps(report), flush=True)
    ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
