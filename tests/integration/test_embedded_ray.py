"""The embedded Ray of ``platform.submit`` (``start_ray`` without an address), as its processes really
run: every listener on loopback, token authentication whatever the environment says, a private temp
dir, and always an instance of its own.

Each run is a fresh process (tests/integration/embedded_probe.py): Ray reads its settings from the
environment when it is imported, so the probe's environment is the user's environment under test.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil
import pytest

from tests.conftest import REPO_ROOT
from tests.processes import descendants, kill

pytestmark = [pytest.mark.ray, pytest.mark.slow]

UNIX_SOCKET_PATH_MAX = 107  # sun_path is 108 bytes on Linux, NUL included


def _short_tmp() -> Path:
    """A short base dir like /tmp, sticky and open to all (pytest's tmp_path is too long for Ray's Unix
    sockets under it, and private already)."""
    path = Path(tempfile.mkdtemp(prefix="rt-", dir="/tmp"))
    path.chmod(0o1777)
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_probe(storage: Path, env: dict[str, str]) -> tuple[subprocess.CompletedProcess, dict | None]:
    done = subprocess.run([sys.executable, "-m", "tests.integration.embedded_probe", str(storage)], cwd=REPO_ROOT,
                          env={**os.environ, **env}, capture_output=True, text=True, timeout=400)
    line = next((ln for ln in done.stdout.splitlines() if ln.startswith("PROBE ")), None)
    return done, (json.loads(line.removeprefix("PROBE ")) if line else None)


def is_loopback(ip: str) -> bool:
    address = ipaddress.ip_address(ip.split("%")[0])
    mapped = getattr(address, "ipv4_mapped", None)
    return address.is_loopback or (mapped is not None and mapped.is_loopback)


@pytest.fixture(scope="module")
def embedded(tmp_path_factory):
    """One embedded run in a hostile environment: the user's shell says ``RAY_AUTH_MODE=disabled``."""
    base, beside_base = _short_tmp(), _short_tmp()
    beside = None
    try:
        # a second embedded run beside it at the same time (another user, another terminal): each has
        # its own ports, the dashboard agent's HTTP server too (Ray's fixed default 52365 is not used)
        beside = subprocess.Popen([sys.executable, "-m", "tests.integration.embedded_probe",
                                   str(tmp_path_factory.mktemp("beside"))], cwd=REPO_ROOT, text=True,
                                  env={**os.environ, "RAY_TMPDIR": str(beside_base)}, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT)
        done, report = run_probe(tmp_path_factory.mktemp("storage"), {"RAY_AUTH_MODE": "disabled", "RAY_TMPDIR": str(base)})
        beside_out = beside.communicate(timeout=400)[0]
        line = next((ln for ln in beside_out.splitlines() if ln.startswith("PROBE ")), None)
        assert line is not None, beside_out[-3000:]
        report = None if report is None else {**report, "beside": json.loads(line.removeprefix("PROBE "))}
        assert report is not None, done.stdout[-3000:] + done.stderr[-3000:]
        gone = not any(psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
                       for pid in report["pids"])
        yield {**report, "base": str(base), "rc": done.returncode, "all_gone": gone}
    finally:
        if beside is not None and beside.poll() is None:  # only the probe this fixture started, and what it started
            kill([*descendants(beside.pid), psutil.Process(beside.pid)])
        shutil.rmtree(base, ignore_errors=True)
        shutil.rmtree(beside_base, ignore_errors=True)


def test_every_process_of_the_embedded_ray_listens_on_loopback_only(embedded):
    sockets = embedded["sockets"]
    processes = {s["process"] for s in sockets}
    assert {"gcs_server", "raylet", "ray::DashboardAgent", "ray::RuntimeEnvAgent"} <= processes, sockets
    assert any(s["process"].startswith("ray::IDLE") or s["process"] == "default_worker.py" for s in sockets), sockets
    exposed = [s for s in sockets if not is_loopback(s["ip"])]
    assert exposed == [], f"listening beyond loopback: {exposed}"
    assert is_loopback(embedded["node_ip"]) and is_loopback(embedded["gcs_address"].rsplit(":", 1)[0])
    assert embedded["rc"] == 0 and embedded["all_gone"]


def test_token_auth_cannot_be_switched_off_from_the_environment(embedded):
    client = embedded["unauthenticated_client"]
    assert not client["ran_task"], client["tail"]
    assert embedded["agent_jobs_api_status"] == 401  # the Jobs API of the dashboard agent wants the token
    # ... also that of the embedded run started beside it, on a port of its own
    assert embedded["beside"]["agent_jobs_api_status"] == 401
    assert embedded["auth_mode_env"] == "token"


def test_the_embedded_ray_keeps_its_files_in_a_private_temp_dir(embedded):
    """Ray makes its own dirs mode 0777: what keeps other users out is a private dir above them."""
    temp_dir = Path(embedded["temp_dir"])
    assert Path(embedded["session_dir"]).parent == temp_dir
    private = [d for d in (temp_dir, *temp_dir.parents) if d.exists() and d.lstat().st_uid == os.getuid()
               and stat.S_ISDIR(d.lstat().st_mode) and stat.S_IMODE(d.lstat().st_mode) == 0o700]
    assert private, f"no directory of mode 0700 owned by uid {os.getuid()} above {temp_dir}"
    assert Path(embedded["base"]) in private[0].parents  # below the base the user chose (RAY_TMPDIR)
    for d in (temp_dir, *temp_dir.parents):  # and nothing between it and the session is replaceable by others
        if d == private[0]:
            break
        assert d.lstat().st_uid == os.getuid() and not stat.S_ISLNK(d.lstat().st_mode)
    assert len(str(Path(embedded["session_dir"]) / "sockets" / "plasma_store")) < UNIX_SOCKET_PATH_MAX


def test_the_embedded_ray_starts_its_own_instance_despite_a_stale_address_file(tmp_path):
    """A Ray that died left ``ray_current_cluster`` behind (in Ray's default temp dir for this base and in
    the platform's own): the embedded run neither reads it nor fails; it starts a fresh instance."""
    base = _short_tmp()
    try:
        stale = f"127.0.0.1:{_free_port()}"  # nothing listens there
        for directory in (base / "ray", base / f"racing-ray-{os.getuid()}" / "ray"):
            directory.mkdir(mode=0o700, parents=True)
            (directory / "ray_current_cluster").write_text(stale)
        done, report = run_probe(tmp_path / "storage", {"RAY_TMPDIR": str(base)})
        assert done.returncode == 0 and report is not None, done.stdout[-3000:] + done.stderr[-3000:]
        assert report["gcs_address"].rsplit(":", 1)[1] != stale.rsplit(":", 1)[1]
        assert "Traceback" not in done.stderr
    finally:
        shutil.rmtree(base, ignore_errors=True)


def test_the_embedded_ray_starts_its_own_instance_beside_a_ray_started_on_this_machine(tmp_path):
    """A ``ray start --head`` on this machine (free ports) recorded its address where Ray looks by default
    (``<RAY_TMPDIR>/ray/ray_current_cluster``): the embedded run does not attach to it."""
    base = _short_tmp()
    ray_cli = str(Path(sys.executable).parent / "ray")
    port = _free_port()
    env = {**os.environ, "RAY_TMPDIR": str(base), "RAY_AUTH_MODE": "token"}
    log = (base / "ray-start.log").open("w")
    # --block: the CLI stays up as the parent of every process of that Ray, so the test knows their
    # PIDs (its descendants) and signals only those, never processes picked by name
    head = subprocess.Popen([ray_cli, "start", "--head", "--block", f"--port={port}", "--num-cpus=0",
                             "--include-dashboard=false", f"--dashboard-agent-listen-port={_free_port()}",
                             "--disable-usage-stats", f"--temp-dir={base / 'ray'}"], env=env, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    try:
        address_file = base / "ray" / "ray_current_cluster"
        deadline = time.monotonic() + 240
        while not (address_file.is_file() and address_file.read_text().strip().endswith(f":{port}")):
            assert head.poll() is None and time.monotonic() < deadline, (base / "ray-start.log").read_text()[-3000:]
            time.sleep(0.5)
        done, report = run_probe(tmp_path / "storage", {"RAY_TMPDIR": str(base)})
        assert done.returncode == 0 and report is not None, done.stdout[-3000:] + done.stderr[-3000:]
        assert report["gcs_address"].rsplit(":", 1)[1] != str(port)
    finally:  # the head CLI and what it started, by PID
        started = descendants(head.pid)
        with contextlib.suppress(psutil.Error):
            started.append(psutil.Process(head.pid))
        kill(started)
        log.close()
        shutil.rmtree(base, ignore_errors=True)
