"""Provenance: the driver captures the code version once; workers (no .git) get it from the task."""

from __future__ import annotations

import json
import subprocess

import pytest

from datasets.provenance import ENV_VAR, CodeVersion, capture, code_version
from datasets.reader import read_rollout
from tests.logged import TINY_TRACK

GIT = ["git", "-c", "user.email=t@example.com", "-c", "user.name=t", "-c", "commit.gpgsign=false"]


@pytest.fixture
def repo(tmp_path):
    root = tmp_path / "repo"
    root.mkdir()
    subprocess.run([*GIT, "init", "-q"], cwd=root, check=True)
    (root / "a.py").write_text("x = 1\n")
    (root / ".gitignore").write_text("runs/\n")
    subprocess.run([*GIT, "add", "-A"], cwd=root, check=True)
    subprocess.run([*GIT, "commit", "-qm", "one"], cwd=root, check=True)
    return root


def test_capture_names_the_commit_whether_it_is_dirty_and_a_hash_of_the_diff(repo, tmp_path):
    sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True, text=True).stdout.strip()
    assert capture(repo) == CodeVersion(sha, False, "")
    (repo / "runs").mkdir()
    (repo / "runs" / "big.mcap").write_bytes(b"ignored")  # ignored files do not make the tree dirty
    assert capture(repo) == CodeVersion(sha, False, "")
    (repo / "a.py").write_text("x = 2\n")
    first = capture(repo)
    assert first.git_sha == sha and first.git_dirty is True and len(first.git_diff_sha256) == 64
    (repo / "a.py").write_text("x = 3\n")
    assert capture(repo).git_diff_sha256 != first.git_diff_sha256  # another change, another hash
    (repo / "a.py").write_text("x = 2\n")
    assert capture(repo) == first  # the same change, the same hash
    (repo / "new.py").write_text("y = 1\n")  # an untracked file counts too
    assert capture(repo).git_diff_sha256 not in ("", first.git_diff_sha256)
    assert capture(tmp_path / "nowhere") == CodeVersion()  # no repository: unknown, not an error
    (tmp_path / "nogit").mkdir()
    assert capture(tmp_path / "nogit") == CodeVersion()


def test_workers_take_the_tasks_version_then_the_environment(monkeypatch):
    given = CodeVersion("abc1234", True, "d" * 64)
    monkeypatch.setenv(ENV_VAR, json.dumps(CodeVersion("env0001", False, "").as_dict()))
    assert code_version({"code_version": given.as_dict()}) == given
    assert code_version({}) == CodeVersion("env0001", False, "")
    assert given.metadata() == {"git_dirty": "true", "git_diff_sha256": "d" * 64}
    assert CodeVersion.from_dict(json.loads(given.to_json())) == given


def test_an_evaluation_task_logs_and_indexes_the_plans_code_version(tmp_path, monkeypatch):
    """As on a Ray worker: no git to ask (PATH without git), the version comes with the task."""
    from datasets import connect, run_query
    from sim.config import RacingConfig
    from workers.evaluate import run_eval_task

    monkeypatch.setenv("PATH", str(tmp_path / "no-bin"))
    monkeypatch.delenv(ENV_VAR, raising=False)
    version = CodeVersion("abc1234", True, "e" * 64)
    task = {"task_id": "mc-baseline-nominal-000", "job": "mc", "controller": {"name": "baseline", "type": "baseline"},
            "model": "nominal", "delay_s": 0.0, "start_seed": 7, "first_start": 0, "count": 2, "log_telemetry": True,
            "env": RacingConfig(track=str(TINY_TRACK), laps=1, max_time_s=1.0).model_dump(mode="json"),
            "code_version": version.as_dict()}
    run_eval_task(task, str(tmp_path), "exp-p", {})
    for path in sorted((tmp_path / "logs/exp-p/mc-baseline-nominal-000").glob("*.mcap")):
        meta = read_rollout(path, telemetry=False).metadata
        assert (meta["git_sha"], meta["git_dirty"], meta["git_diff_sha256"]) == ("abc1234", "true", "e" * 64)
    from datasets.indexer import index

    index(tmp_path)
    rows = run_query(connect(tmp_path), "SELECT git_sha, json_extract_string(metadata_json, '$.git_dirty') AS dirty, "
                                        "json_extract_string(metadata_json, '$.git_diff_sha256') AS diff FROM rollouts")
    assert rows.to_pylist() == [{"git_sha": "abc1234", "dirty": "true", "diff": "e" * 64}] * 2


def test_training_logs_and_checkpoints_carry_the_code_version(tmp_path):
    from controllers.rl import checkpoint as ckpt
    from tests.unit.test_rl import tiny_config
    from workers.train import TrainOutputs, run_training

    version = CodeVersion("abc1234", False, "")
    outputs = TrainOutputs(tmp_path, "exp-t", "trial-0", checkpoint_every=1, code_version=version)
    run_training(tiny_config(**{"total_env_steps": 64 * 8, "eval.every_iterations": 1}), outputs)
    assert read_rollout(outputs.log_path, telemetry=False).metadata["git_sha"] == "abc1234"
    assert ckpt.load(outputs.checkpoint_dir)["code_version"] == version.as_dict()
    assert ckpt.load(outputs.checkpoint_dir / "best.pt")["code_version"] == version.as_dict()


def test_the_plan_keeps_the_code_version_and_older_plans_still_load(tmp_path):
    from platform.plan import Plan, load_plan, save_plan

    plan = Plan(experiment_id="e", spec={}, code_version=CodeVersion("abc1234", True, "f" * 64).as_dict())
    save_plan(plan, tmp_path)
    assert load_plan(tmp_path).code_version == plan.code_version
    older = json.loads((tmp_path / "plan.json").read_text())
    del older["code_version"]
    (tmp_path / "plan.json").write_text(json.dumps(older))
    assert load_plan(tmp_path).code_version == {}


def test_benchmark_lines_name_the_code_and_the_machine(capsys):
    from benchmarks.context import emit

    emit({"benchmark": "x", "value": 1})
    line = json.loads(capsys.readouterr().out)
    assert line["benchmark"] == "x" and line["git_sha"] == capture().git_sha
    assert {"git_dirty", "git_diff_sha256"} <= set(line)
    assert line["cpu_cores"] >= 1 and line["cpu_cores_usable"] >= 1 and isinstance(line["cpu_model"], str)
    assert line["load_avg_1m"] is None or line["load_avg_1m"] >= 0
