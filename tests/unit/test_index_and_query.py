"""The Parquet index and the DuckDB catalog: tables, views, idempotent re-indexing, the sandbox."""

from __future__ import annotations

import random
import shutil
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from datasets import connect, run_query
from datasets.catalog import QueryRefusedError
from datasets.indexer import index
from sim.errors import BadInputError


def _query(root, sql):
    return run_query(connect(root), sql).to_pylist()


@pytest.fixture(scope="module")
def indexed(logged_storage, tmp_path_factory):
    root = tmp_path_factory.mktemp("indexed")
    shutil.copytree(logged_storage[0] / "logs", root / "logs")
    report = index(root)
    return root, logged_storage[1], report


def test_tables_hold_every_rollout_lap_and_gate(indexed):
    root, summaries, report = indexed
    assert report.rollouts == 5 and report.errors == 0
    rollouts = _query(root, "SELECT run_id, rollout_id, outcome, crash_reason, success, gates_passed FROM rollouts ORDER BY ALL")
    assert [(r["run_id"], r["outcome"]) for r in rollouts] == [("baseline", "finished")] * 3 + [("drop", "crash")] * 2
    assert all(r["crash_reason"] == "ground" for r in rollouts if r["outcome"] == "crash")
    laps = _query(root, "SELECT rollout_id, lap_index, lap_time_s FROM lap_times ORDER BY rollout_id, lap_index")
    expected = [(f"r{i:03d}", k, t) for i, s in enumerate(summaries["laps"]) for k, t in enumerate(s.lap_times_s)]
    assert [(r["rollout_id"], r["lap_index"]) for r in laps] == [(a, b) for a, b, _ in expected]
    assert [r["lap_time_s"] for r in laps] == pytest.approx([t for _, _, t in expected], abs=1e-5)
    gates = _query(root, "SELECT count(*) AS n, min(margin_m) AS m FROM gate_passes WHERE run_id = 'baseline'")[0]
    assert gates["n"] == 3 * 3 * 4 and 0.15 <= gates["m"] <= 0.75
    n_rows = _query(root, "SELECT count(*) AS n FROM telemetry")[0]["n"]
    assert n_rows == report.telemetry_rows == sum(
        r["n"] for r in _query(root, "SELECT n_telemetry_rows AS n FROM rollouts"))
    every = _query(root, "SELECT DISTINCT experiment_id, controller, pilot, pilot_kind, model, track FROM laps ORDER BY ALL")
    assert every == [{"experiment_id": "exp-a", "controller": name, "pilot": name, "pilot_kind": "scripted",
                      "model": "nominal", "track": "tiny"} for name in ("baseline", "drop")]


def test_lap_metrics(indexed):
    root, summaries, _ = indexed
    lap = _query(root, "SELECT * FROM laps WHERE complete ORDER BY lap_id LIMIT 1")[0]
    assert lap["lap_id"] == "exp-a/baseline/r000/0"
    max_speed = max(s.max_speed_mps for s in summaries["laps"]) * 3.6
    assert 0 < lap["max_speed_kmh"] <= max_speed + 1e-6
    assert 0 < lap["max_accel_g"] < 5
    assert 0 <= lap["throttle_saturation_frac"] <= 1
    assert lap["min_voltage_v"] is None and lap["voltage_drop_v"] is None  # the nominal model has no battery
    # a crash: the drop pilot's free fall saturates nothing, its lap is incomplete
    crash = _query(root, "SELECT complete, lap_time_s, throttle_saturation_frac FROM laps WHERE run_id = 'drop'")
    assert all(not r["complete"] and r["lap_time_s"] is None for r in crash)
    sat = _query(root, "SELECT * FROM throttle_saturation WHERE run_id = 'drop'")
    assert len(sat) == 2


def test_pilot_comparison(indexed):
    root, summaries, _ = indexed
    (row,) = _query(root, "SELECT * FROM pilot_comparison")
    lap_times = [s.lap_times_s for s in summaries["laps"]]
    assert row["best_lap_s"] == pytest.approx(min(min(t) for t in lap_times), abs=1e-5)
    assert row["best_three_consecutive_s"] == pytest.approx(min(sum(t) for t in lap_times), abs=1e-4)
    assert row["laps"] == 9 and row["pilot"] == "baseline"


def test_reindexing_yields_identical_tables(indexed, tmp_path):
    root, _, _ = indexed
    tables = ("rollouts", "laps", "gate_passes", "telemetry", "runs")
    before = {t: _query(root, f"SELECT * FROM {t} ORDER BY ALL") for t in tables}
    index(root, rebuild=True)
    index(root, rebuild=True)
    after = {t: _query(root, f"SELECT * FROM {t} ORDER BY ALL") for t in tables}
    assert before == after
    fragments = sorted(p.relative_to(root / "index").as_posix() for p in (root / "index").rglob("*.parquet"))
    assert "telemetry/experiment_id=exp-a/run-baseline.parquet" in fragments
    assert not any(".tmp" in f for f in fragments)


def test_a_rewritten_rollout_is_indexed_once(indexed, tmp_path):
    root, _, _ = indexed
    work = tmp_path / "store"
    shutil.copytree(root / "logs", work / "logs")
    index(work)
    # a retried task rewrites the same deterministic file name
    path = work / "logs/exp-a/baseline/r001.mcap"
    path.write_bytes(path.read_bytes())
    index(work)
    assert _query(work, "SELECT count(*) AS n FROM rollouts")[0]["n"] == 5
    assert _query(work, "SELECT count(*) AS n FROM laps WHERE rollout_id = 'r001' AND complete")[0]["n"] == 3


def test_damaged_files_never_stop_the_indexer(indexed, tmp_path):
    root, _, _ = indexed
    work = tmp_path / "store"
    good = (root / "logs/exp-a/baseline/r000.mcap").read_bytes()
    rng = random.Random(0)
    run = work / "logs/exp-bad/damaged"
    run.mkdir(parents=True)
    for i in range(12):
        data = bytearray(good[: rng.randrange(1, len(good))] if i % 2 == 0 else good)
        for _ in range(0 if i % 2 == 0 else 20):  # flipped bytes
            data[rng.randrange(len(data))] ^= 0xFF
        (run / f"f{i:02d}.mcap").write_bytes(bytes(data))
    (run / "empty.mcap").write_bytes(b"")
    (run / "text.mcap").write_bytes(b"not an mcap file at all")
    report = index(work)
    assert report.rollouts + report.errors == 14
    errors = _query(work, "SELECT path, error FROM index_errors")
    assert {e["path"].rsplit("/", 1)[-1] for e in errors} >= {"empty.mcap", "text.mcap"}
    assert all(e["error"] for e in errors)
    incomplete = _query(work, "SELECT count(*) AS n FROM rollouts WHERE NOT complete_file")[0]["n"]
    assert incomplete >= 1


@pytest.mark.parametrize(
    "sql",
    [
        "COPY (SELECT 1) TO '{root}/pwned.csv'",
        "EXPLAIN ANALYZE COPY (SELECT 1) TO '{root}/pwned.csv'",
        "ATTACH '{root}/other.duckdb'",
        "INSTALL httpfs",
        "LOAD httpfs",
        "SET threads = 1",
        "CREATE TABLE t AS SELECT 1",
        "SELECT 1; DROP VIEW laps",
    ],
)
def test_the_sandbox_refuses_writes_and_settings(indexed, sql):
    root, _, _ = indexed
    with pytest.raises(QueryRefusedError, match="only read statements"):
        run_query(connect(root), sql.format(root=root))
    assert not (root / "pwned.csv").exists()


@pytest.mark.parametrize("path", ["/etc/passwd", "{root}/../outside.csv"])
def test_the_sandbox_refuses_files_outside_the_storage_root(indexed, path):
    root, _, _ = indexed
    with pytest.raises(BadInputError, match="Permission Error"):
        run_query(connect(root), f"SELECT * FROM read_csv('{path.format(root=root)}')")


def test_the_sandbox_allows_reads_and_times_out(indexed):
    root, _, _ = indexed
    con = connect(root)
    assert run_query(con, "WITH x AS (SELECT 1 AS a) SELECT a FROM x").to_pylist() == [{"a": 1}]
    assert run_query(con, "DESCRIBE laps").num_rows > 10
    assert run_query(con, "SHOW TABLES").num_rows >= 11
    with pytest.raises(BadInputError, match="timeout"):
        run_query(con, "SELECT count(*) FROM range(100000000000) a", timeout_s=0.5)


def test_the_catalog_opens_in_plain_duckdb_without_our_code(indexed):
    root, _, _ = indexed
    code = (f"import duckdb; c = duckdb.connect({str(root / 'catalog.duckdb')!r}, read_only=True); "
            "print(c.sql('SELECT count(*) FROM lap_times').fetchall()[0][0])")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd="/", check=True)
    assert done.stdout.strip() == "9"


def test_fragments_are_hive_partitioned_parquet(indexed):
    root, _, _ = indexed
    table = pq.read_table(root / "index/laps/experiment_id=exp-a/run-baseline.parquet")
    assert table.num_rows == 9 and "experiment_id" not in table.column_names  # it lives in the path


def test_removed_runs_leave_the_index_and_partial_rebuilds_keep_other_experiments(indexed, tmp_path):
    root, _, _ = indexed
    work = tmp_path / "store"
    shutil.copytree(root / "logs", work / "logs")
    shutil.copytree(root / "logs/exp-a", work / "logs/exp-b")
    index(work)
    assert _query(work, "SELECT count(*) AS n FROM rollouts")[0]["n"] == 10
    index(work, experiments=["exp-b"], rebuild=True)  # only exp-b is recreated; exp-a stays
    assert _query(work, "SELECT experiment_id, count(*) AS n FROM rollouts GROUP BY ALL ORDER BY ALL") == [
        {"experiment_id": "exp-a", "n": 5}, {"experiment_id": "exp-b", "n": 5}]
    shutil.rmtree(work / "logs/exp-b/drop")
    index(work)
    assert _query(work, "SELECT count(*) AS n FROM rollouts WHERE experiment_id = 'exp-b'")[0]["n"] == 3
    shutil.rmtree(work / "logs/exp-b")
    index(work)
    assert _query(work, "SELECT DISTINCT experiment_id FROM laps") == [{"experiment_id": "exp-a"}]


def test_compaction_keeps_every_row_once_through_reindex_and_deletion(indexed, tmp_path):
    from datasets.catalog import build_catalog
    from datasets.compaction import compact

    root, _, _ = indexed
    work = tmp_path / "store"
    shutil.copytree(root / "logs", work / "logs")
    index(work)
    tables = ("rollouts", "laps", "gate_passes", "telemetry", "runs", "experiments")
    before = {t: _query(work, f"SELECT * FROM {t} ORDER BY ALL") for t in tables}
    assert compact(work, "exp-a") > 6
    build_catalog(work)
    files = sorted(p.name for p in (work / "index").glob("*/experiment_id=exp-a/*.parquet"))
    assert set(files) == {"compacted.parquet", "experiment.parquet"}
    assert {t: _query(work, f"SELECT * FROM {t} ORDER BY ALL") for t in tables} == before
    index(work)  # nothing changed: nothing is re-indexed
    assert {t: _query(work, f"SELECT * FROM {t} ORDER BY ALL") for t in tables if t != "experiments"} == {
        t: before[t] for t in tables if t != "experiments"}
    path = work / "logs/exp-a/baseline/r001.mcap"  # a retried task rewrites one file of a compacted run
    path.write_bytes(path.read_bytes())
    index(work)
    assert _query(work, "SELECT count(*) AS n FROM rollouts")[0]["n"] == 5
    assert _query(work, "SELECT count(*) AS n FROM laps WHERE run_id = 'baseline' AND complete")[0]["n"] == 9
    shutil.rmtree(work / "logs/exp-a/drop")
    index(work)
    assert _query(work, "SELECT DISTINCT run_id FROM rollouts") == [{"run_id": "baseline"}]


def test_telemetry_written_in_many_row_groups_is_the_same(indexed, tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    from datasets import indexer

    root, _, _ = indexed
    work = tmp_path / "store"
    shutil.copytree(root / "logs", work / "logs")
    monkeypatch.setattr(indexer, "TELEMETRY_GROUP_ROWS", 100)
    index(work)
    fragment = work / "index/telemetry/experiment_id=exp-a/run-baseline.parquet"
    assert pq.ParquetFile(fragment).num_row_groups == 3  # one per file (the default: one for the run)
    sql = "SELECT * FROM telemetry ORDER BY ALL"
    assert _query(work, sql) == _query(root, sql)
    assert not list((work / "index").rglob("*.tmp*"))


def test_a_compacted_index_reads_as_a_hive_dataset_in_pyarrow_and_polars(indexed, tmp_path):
    """experiment_id lives in the folder name only, so hive readers other than DuckDB read the index too."""
    import pyarrow.dataset as ds

    from datasets.compaction import compact

    root, _, _ = indexed
    work = tmp_path / "store"
    shutil.copytree(root / "logs", work / "logs")
    shutil.copytree(root / "logs/exp-a", work / "logs/exp-b")  # one compacted experiment beside one that is not
    index(work)
    compact(work, "exp-a")
    tables = ("rollouts", "laps", "gate_passes", "telemetry", "runs", "experiments")
    for table in tables:
        data = ds.dataset(str(work / "index" / table), format="parquet", partitioning="hive").to_table()
        assert sorted(set(data["experiment_id"].to_pylist())) == ["exp-a", "exp-b"], table
        counts = data.group_by("experiment_id").aggregate([([], "count_all")]).to_pylist()
        assert len({c["count_all"] for c in counts}) == 1, (table, counts)  # the same rows in both
    polars = pytest.importorskip("polars")
    laps = polars.scan_parquet(str(work / "index/laps/**/*.parquet"), hive_partitioning=True).collect()
    assert laps.group_by("experiment_id").len().sort("experiment_id")["len"].to_list() == [
        _query(work, "SELECT count(*) AS n FROM laps WHERE experiment_id = 'exp-a'")[0]["n"]] * 2


def test_an_experiment_whose_runs_the_workers_indexed_gets_its_row(indexed, tmp_path):
    """As platform.submit runs it (embedded, --address, --detach): every task indexes its own run, then
    the driver finalises the experiment; platform.status reads the experiments table."""
    from datasets.indexer import index_run
    from datasets.storage import Storage
    from platform.storage import finalize_experiment

    root, _, _ = indexed
    work = tmp_path / "store"
    shutil.copytree(root / "logs", work / "logs")
    for run in ("baseline", "drop"):
        index_run(work, "exp-a", run)
    finalize_experiment(Storage.of(work), "exp-a")
    assert _query(work, "SELECT experiment_id, n_runs, n_rollouts, kinds FROM experiments") == [
        {"experiment_id": "exp-a", "n_runs": 2, "n_rollouts": 5, "kinds": "evaluate"}]
    shutil.copytree(root / "logs/exp-a/drop", work / "logs/exp-a/drop2")  # a resumed experiment: one more run
    index_run(work, "exp-a", "drop2")
    finalize_experiment(Storage.of(work), "exp-a")
    assert _query(work, "SELECT n_runs, n_rollouts FROM experiments") == [{"n_runs": 3, "n_rollouts": 7}]
