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


def test_kuberay_job_entrypoint_can_import_platform_and_its_workers_cannot():
    """The entrypoint (``python -m platform.submit``) runs in the job's runtime env, so that one keeps
    platform/; the workers run in the env the driver passes to ray.init, which excludes it (the name
    trap) and wins over the job's (RAY_OVERRIDE_JOB_RUNTIME_ENV=1)."""
    import fnmatch

    from platform.runner import SHIP_EXCLUDES

    job = yaml.safe_load((DEPLOY / "kuberay" / "rayjob.yaml").read_text())
    assert job["kind"] == "RayJob" and "python -m platform.submit " in job["spec"]["entrypoint"]
    assert "--address auto" in job["spec"]["entrypoint"]
    job_env = yaml.safe_load(job["spec"]["runtimeEnvYAML"])
    assert job_env["working_dir"] == "/app"  # the image's checkout (deploy/Containerfile: WORKDIR /app)
    assert "WORKDIR /app" in (DEPLOY / "Containerfile").read_text()

    def shipped(path: str, excludes: list[str]) -> bool:  # gitignore-style, as Ray's excludes (enough for these)
        for pattern in excludes:
            anchored = pattern.startswith("/")
            bare = pattern.strip("/")
            parts = path.split("/")
            if anchored and (path == bare or path.startswith(bare + "/")):
                return False
            if not anchored and any(fnmatch.fnmatch(part, bare) for part in parts):
                return False
        return True

    assert shipped("platform/submit.py", job_env["excludes"]), "the entrypoint could not import platform.submit"
    assert shipped("workers/tune_trial.py", job_env["excludes"])
    assert not shipped(".venv/bin/python", job_env["excludes"]) and not shipped(".git/HEAD", job_env["excludes"])
    assert not shipped("platform/submit.py", SHIP_EXCLUDES), "the workers' env must not ship platform/"
    assert shipped("workers/tune_trial.py", SHIP_EXCLUDES)
    assert job_env["env_vars"]["RAY_AUTH_MODE"] == "token"
    assert job_env["env_vars"]["RAY_OVERRIDE_JOB_RUNTIME_ENV"] == "1"


def test_local_cluster_script_and_container_file():
    script = (DEPLOY / "local-cluster.sh").read_text()
    assert '"arena": 1' in script and "RAY_AUTH_MODE=token" in script and "--dashboard-host=127.0.0.1" in script
    # `ray stop` ends every Ray on the machine (other users', embedded runs'): stop ends this cluster's only
    commands = [line.split("#")[0] for line in script.splitlines()]
    assert not any('"$RAY" stop' in c or "ray stop" in c for c in commands)
    assert script.count('--temp-dir="$TEMP_DIR"') == 2 and 'pgrep -f -- "$TEMP_DIR/"' in script
    assert subprocess.run(["bash", "-n", str(DEPLOY / "local-cluster.sh")]).returncode == 0
    usage = subprocess.run(["bash", str(DEPLOY / "local-cluster.sh")], capture_output=True, text=True)
    assert usage.returncode == 2 and "usage" in usage.stderr
    container = (DEPLOY / "Containerfile").read_text()
    assert container.startswith("# ") and "FROM python:3.11" in container and "make install" in container
