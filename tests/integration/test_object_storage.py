"""An object-store storage root (s3://) served by a real S3-compatible server (moto's, on 127.0.0.1).

The store round trip (push, pull, deletions, unchanged files not fetched again), then the platform's
end-to-end test: a whole small experiment submitted with ``--storage s3://...`` (the workers publish
logs, index fragments and checkpoints; a reader with an empty cache queries, lists and replays from
the store alone). Local storage roots go through the same submit in tests/integration/test_submit.py.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time

import pytest

from datasets.storage import Storage
from tests.conftest import REPO_ROOT
from tests.integration.test_submit import SPEC

BUCKET = "racing-test"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3_endpoint():
    """A moto S3 server with one bucket; yields the environment that points pyarrow (and Ray workers) at it."""
    pytest.importorskip("moto")
    port = _free_port()
    server = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test",
           "AWS_DEFAULT_REGION": "us-east-1", "AWS_EC2_METADATA_DISABLED": "true"}
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                if time.monotonic() > deadline or server.poll() is not None:
                    raise RuntimeError("the moto S3 server did not start") from None
                time.sleep(0.2)
        import pyarrow.fs as pafs

        pafs.S3FileSystem(endpoint_override=env["AWS_ENDPOINT_URL"], access_key="test", secret_key="test",
                          allow_bucket_creation=True).create_dir(BUCKET)
        saved = {k: os.environ.get(k) for k in env}
        os.environ.update(env)
        yield env
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    finally:
        server.terminate()
        server.wait(timeout=10)


def test_push_and_pull_mirror_the_store(s3_endpoint, tmp_path):
    uri = f"s3://{BUCKET}/roundtrip"
    a = Storage.open(uri, cache=tmp_path / "a")
    b = Storage.open(uri, cache=tmp_path / "b")
    assert a.remote and a.local != b.local and a.local.is_relative_to(tmp_path / "a")
    for name, data in {"logs/e/r1/x.mcap": b"x" * 1000, "logs/e/r1/y.mcap": b"y", "index/t/p.parquet": b"p"}.items():
        (a.local / name).parent.mkdir(parents=True, exist_ok=True)
        (a.local / name).write_bytes(data)
    (a.local / "logs/e/r1/.z.mcap.tmp").write_bytes(b"half")  # a writer's temporary file is never published
    assert a.push("logs", "index") == 3
    assert a.push("logs", "index") == 0  # unchanged: nothing uploaded again
    assert a.pull("logs", "index") == 0  # ... nor fetched back: the pusher's mirror has the store's times
    (a.local / "index/t/p.parquet").write_bytes(b"q")  # rewritten locally, same size: its time differs
    assert a.push("index") == 1 and a.push("index") == 0
    (a.local / "index/t/p.parquet").write_bytes(b"p")
    assert a.push("index/t/p.parquet") == 1
    assert sorted(f.relative for f in b.list("")) == ["index/t/p.parquet", "logs/e/r1/x.mcap", "logs/e/r1/y.mcap"]
    assert b.pull("logs") == 2 and (b.local / "logs/e/r1/x.mcap").read_bytes() == b"x" * 1000
    assert b.pull("logs") == 0  # unchanged: nothing fetched again
    assert not (b.local / "index").exists()
    (a.local / "logs/e/r1/y.mcap").unlink()
    a.push("logs/e", delete=True)
    assert [f.relative for f in a.list("logs")] == ["logs/e/r1/x.mcap"]
    b.pull("logs", delete=True)
    assert not (b.local / "logs/e/r1/y.mcap").exists()
    assert b.fetch(b.uri_of("index/t/p.parquet")).read_bytes() == b"p"
    assert b.exists(f"{uri}/logs/e/r1/x.mcap") and not b.exists(f"{uri}/logs/e/r1/y.mcap")
    # what travels to another process is the URI, and it reopens the same store
    import pickle

    assert pickle.loads(pickle.dumps(a)).uri == uri


@pytest.mark.ray
@pytest.mark.slow
def test_a_small_experiment_end_to_end_on_object_storage(s3_endpoint, tmp_path, host_watch):
    """The whole small experiment (a 2-trial sweep, an evaluation of its best policy beside the
    baseline, a flight session) submitted with ``--storage s3://...``; then, from another machine's
    point of view (an empty cache), every rollout once, the loop figures, the provenance, the status,
    a replayed lap, all from the store alone."""
    import torch

    from datasets.provenance import capture

    uri = f"s3://{BUCKET}/lab"
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.format(steps=2048, count=4, max_time=12, per_task=4))  # one task per controller
    env = {**os.environ, **s3_endpoint}

    def cli(module: str, *args: str, cache: str, timeout: int = 600) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO_ROOT, capture_output=True, text=True,
                              timeout=timeout, env={**env, "RACING_CACHE": str(tmp_path / cache)})

    def query(sql: str) -> list[dict]:
        out = cli("platform.query", "--storage", uri, "--format", "jsonl", sql, cache="reader", timeout=120)
        assert out.returncode == 0, out.stderr
        return [json.loads(line) for line in out.stdout.splitlines() if line.strip()]

    done = cli("platform.submit", str(spec), "--storage", uri, cache="driver")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "evaluation: success rate and lap time" in done.stdout and f"{uri}/logs/" in done.stdout
    store = Storage.open(uri, cache=tmp_path / "probe")
    (exp,) = {f.relative.split("/")[1] for f in store.list("experiments")}
    stored = {f.relative for f in store.list("")}
    for trial in ("ppo-000", "ppo-001"):
        assert f"checkpoints/{exp}/{trial}/checkpoint.pt" in stored
        assert f"logs/{exp}/{trial}/train.mcap" in stored
    assert any(name.startswith(f"index/telemetry/experiment_id={exp}/") for name in stored)
    hidden = [n for n in stored if not n.startswith("tune/") and (".tmp" in n or "/." in n)]
    assert not hidden, hidden  # no temporary file of ours is ever published
    # no Ray left behind by the driver
    leftover = subprocess.run(["pgrep", "-f", f"ray.*{tmp_path.name}"], capture_output=True, text=True)
    assert leftover.stdout.strip() == ""

    # another machine: a reader with an empty cache sees every rollout exactly once, from the store alone
    shutil.rmtree(tmp_path / "driver")
    rows = query(f"SELECT kind, controller, count(*) AS n, count(DISTINCT rollout_id) AS ids, "
                 f"sum(success::int)::BIGINT AS ok FROM rollouts WHERE experiment_id = '{exp}' GROUP BY ALL ORDER BY ALL")
    by = {(r["kind"], r["controller"]): r for r in rows}
    assert by[("evaluate", "baseline")]["n"] == 4 and by[("evaluate", "baseline")]["ok"] == 4
    assert by[("evaluate", "ppo-best")]["n"] == 4
    assert all(r["n"] == r["ids"] for r in rows if r["kind"] != "train")  # (a trial's episodes: ids per run)
    assert by[("flight", "baseline")]["n"] == 1
    runs = {r["run_id"]: r["kind"] for r in query(f"SELECT run_id, kind FROM runs WHERE experiment_id = '{exp}'")}
    assert {"ppo-000": "train", "ppo-001": "train", "session-000": "flight"}.items() <= runs.items()  # trials indexed their logs
    # the flight flew the virtual drone over UDP: its loop figures are in the index, per session
    (loops,) = query(f"SELECT outcome, cycles, loop_time_p50_ms, loop_time_p99_ms, link_latency_p50_ms FROM flight_loops "
                     f"WHERE experiment_id = '{exp}'")
    if loops["outcome"] != "timeout":  # 2 s at 100 Hz (its time limit); a failsafe only where the host starved it
        figures = host_watch.stop()  # the flight session flies in real time (tests/host.py)
        assert loops["outcome"].startswith("failsafe") and figures.unfit(), (loops, str(figures))
    else:
        assert loops["cycles"] >= 150, loops
    assert 0 < loops["loop_time_p50_ms"] <= loops["loop_time_p99_ms"] and loops["link_latency_p50_ms"] > 0, loops
    # provenance: workers run from a copy without .git, yet every rollout, result and checkpoint names the code
    code = capture().as_dict()
    assert code["git_sha"]
    assert json.loads(store.fetch(store.uri_of(f"experiments/{exp}/plan.json")).read_text())["code_version"] == code
    shas = query(f"SELECT DISTINCT kind, git_sha FROM rollouts WHERE experiment_id = '{exp}' ORDER BY ALL")
    assert shas == [{"kind": k, "git_sha": code["git_sha"]} for k in ("evaluate", "flight", "train")]
    dirty = query(f"SELECT DISTINCT json_extract_string(metadata_json, '$.git_dirty') AS dirty, "
                  f"json_extract_string(metadata_json, '$.git_diff_sha256') AS diff FROM rollouts "
                  f"WHERE experiment_id = '{exp}' AND kind <> 'train'")  # (train rows: episode metadata)
    assert dirty == [{"dirty": str(code["git_dirty"]).lower(), "diff": code["git_diff_sha256"]}]
    assert query(f"SELECT n_runs > 0 AND n_rollouts > 0 AS ok FROM experiments WHERE experiment_id = '{exp}'") == [
        {"ok": True}]  # the experiments row, without an index --rebuild
    for trial in ("ppo-000", "ppo-001"):
        result = json.loads(store.fetch(store.uri_of(f"checkpoints/{exp}/{trial}/result.json")).read_text())
        assert result["best_policy"].endswith(f"{trial}/best.pt") and "success_rate" in result["best_eval"]
        assert result["code_version"] == code
        saved = torch.load(store.fetch(store.uri_of(f"checkpoints/{exp}/{trial}/checkpoint.pt")), weights_only=True)
        assert saved["code_version"] == code
    status = cli("platform.status", "--storage", uri, exp, cache="reader", timeout=120)
    assert status.returncode == 0 and "2/2" in status.stdout, status.stdout + status.stderr  # trials, tasks
    rrd = tmp_path / "lap.rrd"
    replay = cli("platform.replay", "--storage", uri, "--save", str(rrd), "--sql",
                 f"SELECT lap_id FROM laps WHERE experiment_id = '{exp}' AND controller = 'baseline' "
                 "AND complete ORDER BY lap_id LIMIT 1", cache="reader", timeout=120)
    assert replay.returncode == 0, replay.stdout + replay.stderr
    assert rrd.stat().st_size > 0
    assert list((tmp_path / "reader").rglob("*.mcap"))  # the lap's file was fetched from the store


def test_references_reach_the_reference_laps_table_of_an_object_store(s3_endpoint, tmp_path):
    """A reference published by a plan-ahead step (another node's mirror) is indexed by the driver's
    finalize and read by a reader with an empty cache (no Ray: the storage path alone)."""
    from datasets import connect, run_query
    from platform.storage import finalize_experiment, sync_index
    from tests.unit.test_reference_laps import FIRST_A, KEY_A, LAP_A, make_reference

    uri = f"s3://{BUCKET}/references"
    worker = Storage.open(uri, cache=tmp_path / "worker")
    make_reference(FIRST_A, LAP_A).save(worker.local / "references" / f"{KEY_A}.npz")
    assert worker.push("references") == 1
    driver = Storage.open(uri, cache=tmp_path / "driver")
    finalize_experiment(driver, "exp-x")
    reader = Storage.open(uri, cache=tmp_path / "reader")
    rows = run_query(connect(sync_index(reader)), "SELECT cache_key, first_lap_s, lap_s FROM reference_laps").to_pylist()
    assert rows == [{"cache_key": KEY_A, "first_lap_s": FIRST_A, "lap_s": LAP_A}]
