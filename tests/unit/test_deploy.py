"""deploy/: the manifests parse and carry what matters (arena resource, token auth, a head without trials)."""

from __future__ import annotations

import json
import subprocess

import yaml

from tests.conftest import REPO_ROOT

DEPLOY = REPO_ROOT / "deploy"


def test_ray_up_config_passes_rays_validation():
    from ray.autoscaler._private.util import prepare_config, validate_config

    config = yaml.safe_load((DEPLOY / "ray-up-onprem.yaml").read_text())
    validate_config(prepare_config(config))
    commands = " ".join(config["head_start_ray_commands"] + config["worker_start_ray_commands"])
    assert commands.count("RAY_AUTH_MODE=token") == 2 and "--num-cpus=0" in commands
    assert "~/.ray/auth_token" in config["file_mounts"]


def test_kuberay_cluster_has_an_arena_group_token_auth_and_an_idle_head():
    cluster = yaml.safe_load((DEPLOY / "kuberay" / "raycluster.yaml").read_text())
    assert cluster["kind"] == "RayCluster" and cluster["spec"]["authOptions"]["mode"] == "token"
    assert cluster["spec"]["headGroupSpec"]["rayStartParams"]["num-cpus"] == "0"
    groups = {g["groupName"]: g for g in cluster["spec"]["workerGroupSpecs"]}
    arena = groups["arena"]
    assert arena["replicas"] == arena["maxReplicas"] == 1
    assert json.loads(json.loads(arena["rayStartParams"]["resources"])) == {"arena": 1}
    assert "arena" not in groups["sim"]["rayStartParams"].get("resources", "")
    job = yaml.safe_load((DEPLOY / "kuberay" / "rayjob.yaml").read_text())
    assert job["kind"] == "RayJob" and "platform.submit" in job["spec"]["entrypoint"]
    runtime_env = yaml.safe_load(job["spec"]["runtimeEnvYAML"])
    assert "/platform/" in runtime_env["excludes"] and runtime_env["env_vars"]["RAY_AUTH_MODE"] == "token"


def test_local_cluster_script_and_container_file():
    script = (DEPLOY / "local-cluster.sh").read_text()
    assert '"arena": 1' in script and "RAY_AUTH_MODE=token" in script and "--dashboard-host=127.0.0.1" in script
    assert subprocess.run(["bash", "-n", str(DEPLOY / "local-cluster.sh")]).returncode == 0
    usage = subprocess.run(["bash", str(DEPLOY / "local-cluster.sh")], capture_output=True, text=True)
    assert usage.returncode == 2 and "usage" in usage.stderr
    container = (DEPLOY / "Containerfile").read_text()
    assert container.startswith("# ") and "FROM python:3.11" in container and "make install" in container
