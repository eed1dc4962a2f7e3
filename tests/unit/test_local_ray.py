"""platform/local_ray.py without starting Ray: the embedded Ray's private temp dir."""

from __future__ import annotations

import os
import shutil
import stat
import tempfile
from pathlib import Path

import pytest

from platform import local_ray
from sim.errors import InfrastructureError


@pytest.fixture
def base(monkeypatch):
    path = Path(tempfile.mkdtemp(prefix="rt-", dir="/tmp"))  # short: tmp_path is too long for Ray's sockets
    path.chmod(0o1777)
    monkeypatch.setenv("RAY_TMPDIR", str(path))
    yield path
    shutil.rmtree(path, ignore_errors=True)


def test_the_private_dir_is_created_mode_0700_whatever_the_umask(base):
    old = os.umask(0)
    try:
        temp = local_ray.ray_temp_dir()
    finally:
        os.umask(old)
    private = base / f"racing-ray-{os.getuid()}"
    assert temp == private / "ray"
    assert stat.S_IMODE(private.stat().st_mode) == 0o700 and private.stat().st_uid == os.getuid()


def test_an_existing_private_dir_of_ours_is_made_private_again(base):
    private = base / f"racing-ray-{os.getuid()}"
    private.mkdir(mode=0o777)
    private.chmod(0o777)
    local_ray.private_dir()
    assert stat.S_IMODE(private.stat().st_mode) == 0o700


def test_a_dir_planted_by_someone_else_or_a_symlink_is_refused(base):
    private = base / f"racing-ray-{os.getuid()}"
    elsewhere = base / "elsewhere"
    elsewhere.mkdir(mode=0o700)
    private.symlink_to(elsewhere)
    with pytest.raises(InfrastructureError, match="not a directory owned by you"):
        local_ray.private_dir()
    if os.getuid() == 0:  # root can plant a dir owned by another user
        private.unlink()
        private.mkdir(mode=0o700)
        os.chown(private, 54321, -1)
        with pytest.raises(InfrastructureError, match="not a directory owned by you"):
            local_ray.private_dir()


def test_a_base_too_long_for_rays_unix_sockets_falls_back_to_tmp(monkeypatch, tmp_path):
    monkeypatch.setenv("RAY_TMPDIR", str(tmp_path / ("x" * 60)))
    assert local_ray.private_dir_path() == Path("/tmp") / f"racing-ray-{os.getuid()}"
    monkeypatch.setenv("RAY_TMPDIR", "/var/tmp")
    assert local_ray.private_dir_path() == Path("/var/tmp") / f"racing-ray-{os.getuid()}"


def test_token_auth_and_loopback_are_forced_even_after_ray_was_imported():
    """Ray caches both at import (torchrl may import it before start_ray runs): they are refreshed."""
    import subprocess
    import sys

    from tests.conftest import REPO_ROOT

    script = ("import ray\nfrom ray._private import services\n"
              "from ray._private.authentication.authentication_utils import is_token_auth_enabled as on\n"
              "assert not on()\nfrom platform import local_ray\nlocal_ray.prepare_environment()\n"
              "local_ray.check_token_auth()\nprint(on(), services.get_node_ip_address())\n")
    env = {**os.environ, "RAY_AUTH_MODE": "disabled"}
    env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["True", "127.0.0.1"]
    assert "RAY_AUTH_MODE=disabled ignored" in done.stderr


def test_an_embedded_ray_that_does_not_start_is_a_failure_not_a_traceback(base, monkeypatch, tmp_path):
    import ray

    from platform.runner import RunSettings, start_ray

    def timed_out(**kwargs):  # noqa: ANN003, ARG001
        raise Exception("The current node timed out during startup.")  # noqa: TRY002 - what Ray raises

    monkeypatch.setattr(ray, "init", timed_out)
    # what they set lasts for the process (test_token_auth_... covers them in one of its own)
    monkeypatch.setattr(local_ray, "prepare_environment", lambda: None)
    monkeypatch.setattr(local_ray, "check_token_auth", lambda: None)
    with pytest.raises(InfrastructureError, match="the embedded Ray did not start: The current node timed out"):
        start_ray(RunSettings(root=tmp_path / "storage", num_cpus=1))
