"""``python -m platform.index`` and ``python -m platform.query`` from the repository root."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from tests.conftest import REPO_ROOT


def _run(module, *args):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, cwd=REPO_ROOT,
                          check=False, timeout=300)


@pytest.fixture(scope="module")
def storage(logged_storage, tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    shutil.copytree(logged_storage[0] / "logs", root / "logs")
    done = _run("platform.index", "--storage", str(root))
    assert done.returncode == 0, done.stderr
    assert "5 rollout(s)" in done.stdout
    return root


def test_query_formats(storage, tmp_path):
    sql = "SELECT rollout_id, lap_index, lap_time_s FROM lap_times ORDER BY rollout_id, lap_index"
    table = _run("platform.query", "--storage", str(storage), sql)
    assert table.returncode == 0 and "r000" in table.stdout and "lap_time_s" in table.stdout
    csv = _run("platform.query", "--storage", str(storage), "--format", "csv", sql)
    assert csv.stdout.splitlines()[0] == '"rollout_id","lap_index","lap_time_s"' and len(csv.stdout.splitlines()) == 10
    rows = [json.loads(line) for line in _run("platform.query", "--storage", str(storage), "--format", "jsonl", sql).stdout.splitlines()]
    assert len(rows) == 9 and rows[0]["rollout_id"] == "r000"
    out = tmp_path / "laps.parquet"
    assert _run("platform.query", "--storage", str(storage), "--format", "parquet", "--out", str(out), sql).returncode == 0
    assert pq.read_table(out).num_rows == 9
    query_file = tmp_path / "q.sql"
    query_file.write_text("SELECT count(*) AS n FROM rollouts")
    assert _run("platform.query", "--storage", str(storage), "--file", str(query_file), "--format", "json").stdout.strip() == '[{"n": 5}]'


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["SELEC 1"], "Parser Error"),
        (["SELECT * FROM nope"], "Catalog Error"),
        (["COPY (SELECT 1) TO 'x.csv'"], "statement 1 is COPY"),
        (["SELECT * FROM read_csv('/etc/passwd')"], "Permission Error"),
        ([], "give the SQL"),
        (["--file", "/nonexistent.sql"], "cannot read"),
    ],
)
def test_query_errors_exit_2(storage, args, message):
    done = _run("platform.query", "--storage", str(storage), *args)
    assert done.returncode == 2
    assert message in done.stderr


def test_query_without_a_catalog_exits_2(tmp_path):
    done = _run("platform.query", "--storage", str(tmp_path), "SELECT 1")
    assert done.returncode == 2 and "no catalog" in done.stderr
    assert _run("platform.index", "--storage", str(tmp_path)).returncode == 2


def test_index_rebuild(storage):
    done = _run("platform.index", "--storage", str(storage), "--rebuild")
    assert done.returncode == 0 and "5 rollout(s)" in done.stdout


def test_index_compact(storage, tmp_path):
    work = tmp_path / "store"
    shutil.copytree(storage / "logs", work / "logs")
    done = _run("platform.index", "--storage", str(work), "--compact", "exp-a")
    assert done.returncode == 0 and "compacted exp-a" in done.stdout
    count = _run("platform.query", "--storage", str(work), "--format", "json", "SELECT count(*) AS n FROM lap_times")
    assert count.stdout.strip() == '[{"n": 9}]'
    assert _run("platform.index", "--storage", str(work), "--compact", "nope").returncode == 2
    fresh = tmp_path / "fresh"
    shutil.copytree(storage / "logs", fresh / "logs")
    refused = _run("platform.index", "--storage", str(fresh), "--compact", "nope")
    assert refused.returncode == 2 and "no experiment 'nope'" in refused.stderr
    assert not (fresh / "index").exists() and not (fresh / "catalog.duckdb").exists()  # nothing ran


def test_index_lists_references_and_names_a_damaged_one(storage, tmp_path):
    from tests.unit.test_reference_laps import FIRST_A, KEY_A, LAP_A, make_reference

    work = tmp_path / "store"
    shutil.copytree(storage / "logs", work / "logs")
    make_reference(FIRST_A, LAP_A).save(work / "references" / f"{KEY_A}.npz")
    (work / "references" / "bad.npz").write_bytes(b"PK\x03\x04 half a file")
    done = _run("platform.index", "--storage", str(work))
    assert done.returncode == 0, done.stderr
    assert "1 reference(s) into reference_laps (1 unreadable, skipped)" in done.stdout
    assert "skipped reference:" in done.stdout and "bad.npz" in done.stdout
    sql = ("SELECT reference_lap, count(*) AS n, min(optimal_lap_s) AS optimal FROM lap_time_to_limit "
           "GROUP BY ALL ORDER BY ALL")
    rows = json.loads(_run("platform.query", "--storage", str(work), "--format", "json", sql).stdout)
    assert rows == [{"reference_lap": "first", "n": 3, "optimal": FIRST_A}, {"reference_lap": "periodic", "n": 6, "optimal": LAP_A}]
    only_references = tmp_path / "planned"  # a root where only the planner ran yet
    shutil.copytree(work / "references", only_references / "references")
    assert _run("platform.index", "--storage", str(only_references)).returncode == 0
