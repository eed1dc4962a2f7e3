"""Commands the CLIs print for later use carry what they need to work as printed (the integration
tests run them: tests/integration/test_interrupt.py, test_cluster.py)."""

from __future__ import annotations

import argparse
import shlex

from datasets.storage import Storage
from platform import submit


def test_the_ray_command_carries_token_auth_and_the_token_path_but_never_the_token(monkeypatch):
    monkeypatch.setenv("RAY_AUTH_TOKEN", "s3cret")
    monkeypatch.delenv("RAY_AUTH_TOKEN_PATH", raising=False)
    printed = submit.ray_command(["job", "logs", "--address", "http://127.0.0.1:8265", "--follow", "exp-1"])
    words = shlex.split(printed)
    assert words[0] == "RAY_AUTH_MODE=token" and words[1].endswith("ray")
    assert words[2:] == ["job", "logs", "--address", "http://127.0.0.1:8265", "--follow", "exp-1"]
    assert "s3cret" not in printed
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", "/home/me/my token")
    words = shlex.split(submit.ray_command(["status"]))
    assert words[:2] == ["RAY_AUTH_MODE=token", "RAY_AUTH_TOKEN_PATH=/home/me/my token"]


def test_the_resume_command_names_the_stored_spec_the_storage_and_the_cluster(tmp_path):
    args = argparse.Namespace(address="127.0.0.1:6390", num_cpus=None)
    words = shlex.split(submit.resume_command(args, Storage.of(tmp_path), "quickstart-1"))
    assert words[1:3] == ["-m", "platform.submit"] and words[0].endswith("python")
    assert words[3] == str(tmp_path / "experiments" / "quickstart-1" / "spec.yaml")
    assert words[4:] == ["--storage", Storage.of(tmp_path).uri, "--resume", "quickstart-1", "--address", "127.0.0.1:6390"]
