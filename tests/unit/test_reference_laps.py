"""The limit in SQL: planned references -> ``reference_laps``, every lap beside it in ``lap_time_to_limit``.

The reference files here are written by the real ``controllers.oc.reference.Reference.save`` with
made-up trajectories of known lap times (planning even the tiny track takes 10-60 s of CPU; the
one test that plans for real is marked slow). The laps are real: the baseline pilot flown and
logged on the tiny track, under two controller names.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from controllers.oc.config import PlannerConfig
from controllers.oc.reference import Reference
from datasets import connect, run_query
from datasets.catalog import NAMED_VIEWS, build_catalog
from datasets.indexer import index
from datasets.provenance import CodeVersion
from datasets.reference_laps import reference_row
from tests.logged import TINY_TRACK, fly_logged
from tests.unit.test_catalog_cli import duckdb_cli

FIRST_A, LAP_A = 5.0, 4.0  # reference A: the faster first lap
FIRST_B, LAP_B = 5.5, 3.8  # reference B (another planner config): the faster periodic lap
KEY_A, KEY_B = "aaaa0000aaaa0000aaaa", "bbbb1111bbbb1111bbbb"


def make_reference(first_lap_s: float, lap_s: float, *, track: str = "tiny", num_gates: int = 4,
                   periodic: bool = True, **meta) -> Reference:
    """A reference of known lap times in the planner's file format (not a flyable trajectory)."""
    t_s = np.concatenate((np.linspace(0.0, first_lap_s, num_gates + 1),
                          first_lap_s + np.linspace(0.0, lap_s, num_gates + 1)[1:])) if periodic \
        else np.linspace(0.0, first_lap_s, num_gates + 1)
    m = len(t_s)
    return Reference(
        t_s=t_s, p_world_m=np.zeros((m, 3)), v_world_mps=np.zeros((m, 3)),
        q_world_from_body_xyzw=np.tile([0.0, 0.0, 0.0, 1.0], (m, 1)), omega_body_radps=np.zeros((m, 3)),
        motor_thrust_n=np.ones((m, 4)), command=np.tile([9.81, 0.0, 0.0, 0.0], (m, 1)),
        gate_node=np.arange(1, m, dtype=np.int64), lap_start_index=num_gates if periodic else -1,
        meta={"track": track, "drone": "race_4s", "num_gates": num_gates, "model": "nominal",
              "config": PlannerConfig().model_dump(), "formulation": "test", "wall_s": 12.5, "cpu_s": 10.25,
              "solver": {"status": "Solve_Succeeded", "iterations": 42}, "created_utc": "2026-12-18T10:00:00+00:00",
              "code_version": CodeVersion(git_sha="abc1234", git_dirty=False).as_dict(), **meta},
    )


def _query(root, sql):
    return run_query(connect(root), sql).to_pylist()


@pytest.fixture(scope="module")
def store(logged_storage, tmp_path_factory):
    """exp-a (baseline: 3 rollouts x 3 laps; drop: crashes) plus exp-b (controller 'wide': the
    baseline with a longer look-ahead, 2 rollouts x 2 laps), and references A and B of tiny/race_4s."""
    root = tmp_path_factory.mktemp("limit")
    shutil.copytree(logged_storage[0] / "logs", root / "logs")
    fly_logged(root, "exp-b", "wide", n=2, laps=2, name="wide", lookahead_m=3.0)
    make_reference(FIRST_A, LAP_A).save(root / "references" / f"{KEY_A}.npz")
    make_reference(FIRST_B, LAP_B, config={**PlannerConfig(thrust_fraction=0.8).model_dump()}).save(
        root / "references" / f"{KEY_B}.npz")
    report = index(root)
    return root, report


def test_a_reference_file_becomes_a_row_with_units(store):
    root, report = store
    assert report.references == 2 and report.reference_errors == []
    rows = _query(root, "SELECT * FROM reference_laps ORDER BY cache_key")
    assert [r["cache_key"] for r in rows] == [KEY_A, KEY_B]
    a = rows[0]
    ref = Reference.load(root / "references" / f"{KEY_A}.npz")
    assert a["first_lap_s"] == pytest.approx(ref.first_lap_time_s) == pytest.approx(FIRST_A)
    assert a["lap_s"] == pytest.approx(ref.lap_time_s) == pytest.approx(LAP_A)
    assert (a["track"], a["drone"], a["model"], a["num_gates"]) == ("tiny", "race_4s", "nominal", 4)
    assert (a["solver_status"], a["solver_iterations"], a["wall_s"], a["cpu_s"]) == ("Solve_Succeeded", 42, 12.5, 10.25)
    assert a["git_sha"] == "abc1234" and json.loads(a["code_version_json"])["git_dirty"] is False
    assert json.loads(a["planner_config_json"]) == PlannerConfig().model_dump()
    assert a["created_time"].isoformat() == "2026-12-18T10:00:00"
    schema = pq.read_schema(root / "index" / "reference_laps" / f"{KEY_A}.parquet")
    assert schema.field("first_lap_s").metadata[b"unit"] == b"s" and schema.field("lap_s").metadata[b"unit"] == b"s"
    assert b"hover" in schema.field("first_lap_s").metadata[b"description"]


def test_laps_carry_the_drone(store):
    root, _ = store
    assert _query(root, "SELECT DISTINCT drone FROM laps") == [{"drone": "race_4s"}]


def test_the_view_puts_every_complete_lap_of_two_controllers_beside_its_limit(store):
    root, _ = store
    assert "lap_time_to_limit" in NAMED_VIEWS
    laps = _query(root, "SELECT controller, lap_index, lap_time_s FROM laps WHERE complete ORDER BY lap_id")
    rows = _query(root, "SELECT * FROM lap_time_to_limit ORDER BY lap_id")
    assert len(rows) == len(laps) == 3 * 3 + 2 * 2
    assert {r["controller"] for r in rows} == {"baseline", "wide"}
    for row in rows:
        first = row["lap_index"] == 0
        # the fastest reference of each kind: A's first lap, B's periodic lap
        assert row["reference_lap"] == ("first" if first else "periodic")
        assert row["optimal_lap_s"] == pytest.approx(FIRST_A if first else LAP_B)
        assert row["reference_key"] == (KEY_A if first else KEY_B) and row["references_planned"] == 2
        assert row["limit_ratio"] == pytest.approx(row["lap_time_s"] / row["optimal_lap_s"])
        assert row["gap_s"] == pytest.approx(row["lap_time_s"] - row["optimal_lap_s"])
        assert row["limit_ratio"] > 1.0  # the baseline is far from the limit
    per_controller = _query(root, "SELECT controller, count(*) AS n, min(limit_ratio) AS best FROM lap_time_to_limit "
                                  "GROUP BY ALL ORDER BY controller")
    assert [(r["controller"], r["n"]) for r in per_controller] == [("baseline", 9), ("wide", 4)]


def test_laps_without_a_reference_have_no_limit(store, tmp_path):
    root, _ = store
    work = tmp_path / "store"
    shutil.copytree(root / "logs", work / "logs")
    make_reference(FIRST_A, LAP_A, track="another").save(work / "references" / f"{KEY_A}.npz")
    make_reference(FIRST_B, LAP_B, periodic=False).save(work / "references" / f"{KEY_B}.npz")  # no periodic lap
    index(work)
    assert _query(work, "SELECT lap_s FROM reference_laps WHERE cache_key = '" + KEY_B + "'") == [{"lap_s": None}]
    rows = _query(work, "SELECT lap_index, optimal_lap_s, limit_ratio, reference_key FROM lap_time_to_limit")
    assert len(rows) == 13
    for row in rows:
        if row["lap_index"] == 0:  # the non-periodic reference still gives the first lap
            assert row["reference_key"] == KEY_B and row["optimal_lap_s"] == pytest.approx(FIRST_B)
        else:
            assert row["optimal_lap_s"] is None and row["limit_ratio"] is None


def test_reference_indexing_is_incremental_and_follows_removals(store, tmp_path):
    root, _ = store
    work = tmp_path / "store"
    shutil.copytree(root / "references", work / "references")
    assert index(work).references == 2
    fragment = work / "index" / "reference_laps" / f"{KEY_A}.parquet"
    built = fragment.stat().st_mtime_ns
    time.sleep(0.01)
    assert index(work).references == 0 and fragment.stat().st_mtime_ns == built  # nothing changed, nothing read
    (work / "references" / f"{KEY_B}.npz").unlink()
    index(work)
    assert [r["cache_key"] for r in _query(work, "SELECT cache_key FROM reference_laps")] == [KEY_A]
    assert index(work, rebuild=True).references == 1  # the rebuilt index has it too
    assert [r["cache_key"] for r in _query(work, "SELECT cache_key FROM reference_laps")] == [KEY_A]


def test_a_corrupt_reference_file_is_skipped_with_a_warning_naming_it(store, tmp_path, caplog):
    root, _ = store
    work = tmp_path / "store"
    shutil.copytree(root / "references", work / "references")
    refs = work / "references"
    good = (refs / f"{KEY_A}.npz").read_bytes()
    (refs / "cccc2222cccc2222cccc.npz").write_bytes(good[: len(good) // 2])  # half written
    np.savez(refs / "dddd3333dddd3333dddd.npz", weights=np.ones(3))  # an npz that is no reference
    (refs / f".{KEY_A}.tmp123.npz").write_bytes(good[:100])  # Reference.save's temporary file: never read
    (refs / f".{KEY_A}.lock").write_bytes(b"")  # the planner's lock file
    with caplog.at_level("WARNING"):
        report = index(work)
    assert report.references == 2
    assert sorted(Path(e.split(":")[0]).name for e in report.reference_errors) == [
        "cccc2222cccc2222cccc.npz", "dddd3333dddd3333dddd.npz"]
    assert any("lacks the arrays" in e for e in report.reference_errors)
    assert "cccc2222cccc2222cccc.npz" in caplog.text
    assert sorted(r["cache_key"] for r in _query(work, "SELECT cache_key FROM reference_laps")) == [KEY_A, KEY_B]
    # a good reference overwritten by a damaged one leaves the table; repaired, it comes back
    time.sleep(0.01)
    (refs / f"{KEY_B}.npz").write_bytes(good[:200])
    assert index(work).reference_errors and len(_query(work, "SELECT * FROM reference_laps")) == 1
    make_reference(FIRST_B, LAP_B).save(refs / f"{KEY_B}.npz")
    (refs / "cccc2222cccc2222cccc.npz").unlink()
    (refs / "dddd3333dddd3333dddd.npz").unlink()
    report = index(work)
    assert report.reference_errors == [] and len(_query(work, "SELECT * FROM reference_laps")) == 2
    with pytest.raises(ValueError, match="unreadable"):
        reference_row(tmp_path / "missing.npz")


def test_older_laps_fragments_without_drone_still_read(store, tmp_path):
    root, _ = store
    work = tmp_path / "store"
    shutil.copytree(root / "index", work / "index")
    for path in (work / "index" / "laps").rglob("*.parquet"):  # an index written before laps had a drone
        table = pq.read_table(path, partitioning=None)
        pq.write_table(table.drop_columns(["drone"]), path)
    build_catalog(work)
    assert _query(work, "SELECT DISTINCT drone FROM laps") == [{"drone": None}]
    rows = _query(work, "SELECT count(*) AS n, count(optimal_lap_s) AS limited FROM lap_time_to_limit")
    assert rows == [{"n": 13, "limited": 0}]  # readable; rebuilding the index from the logs fills the drone in


def test_the_query_cli_and_the_duckdb_cli_answer_the_view(store, capsys):
    from platform.query import main

    root, _ = store
    sql = ("SELECT controller, reference_lap, count(*) AS laps, round(min(limit_ratio), 6) AS best "
           "FROM lap_time_to_limit GROUP BY ALL ORDER BY ALL")
    expected = _query(root, sql)
    assert len(expected) == 4 and all(r["best"] > 1.0 for r in expected)
    assert main(["--storage", str(root), "--format", "json", sql]) == 0
    assert json.loads(capsys.readouterr().out) == expected
    cli = duckdb_cli()
    if cli is None:
        pytest.skip("no DuckDB CLI: `make install` installs the dev extras (pip duckdb-cli)")
    done = subprocess.run([cli, "-readonly", "-json", str(root / "catalog.duckdb"), "-c", sql], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert json.loads(done.stdout) == expected


# --- planning: once per reference, ahead of a job's tasks ----------------------------------------------


def test_concurrent_planners_of_one_reference_plan_once(tmp_path, monkeypatch):
    """Four threads ask for the same reference at once: the planner's file lock lets one plan it
    (a stand-in for the 10-60 s solve, which is not what is tested), the others read its file."""
    from controllers.oc import planner
    from sim.drone import load_drone
    from sim.track import load_track

    calls = []

    def slow_plan(track, drone, config, model=None):
        calls.append(threading.get_ident())
        time.sleep(0.5)
        return make_reference(FIRST_A, LAP_A)

    monkeypatch.setattr(planner, "plan", slow_plan)
    track, drone = load_track(str(TINY_TRACK)), load_drone("race_4s")
    results = []
    threads = [threading.Thread(target=lambda: results.append(planner.plan_cached(track, drone, None, tmp_path)))
               for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(calls) == 1 and len(results) == 4
    assert sorted(r.meta["cache_hit"] for r in results) == [False, True, True, True]
    assert [p.name for p in tmp_path.glob("*.npz")] == [planner.reference_path(track, drone, None, tmp_path).name]


SPEC = f"""\
experiment: limit
track: {TINY_TRACK}
drone: race_4s
jobs:
  - kind: evaluate
    name: oc
    controllers:
      - {{name: tt, type: mpc, params: {{planner: {{thrust_fraction: 0.8}}}}}}
      - {{name: cc, type: mpcc, params: {{planner: {{thrust_fraction: 0.8}}}}}}
      - {{name: base, type: baseline}}
    initial_states: {{count: 4, seed: 7}}
    rollouts_per_task: 2
"""


def test_the_plan_ahead_step_of_an_evaluate_job_uses_the_key_its_tasks_look_up(tmp_path, monkeypatch):
    """The step the driver runs once per mpc/mpcc controller (workers.planning) finds the reference
    the tasks will look up, stores the code version with a new one, and the indexer lists it."""
    from controllers.oc import planner
    from controllers.registry import CONTROLLERS
    from platform.plan import make_plan
    from platform.spec import load_spec
    from sim.drone import load_drone
    from sim.track import load_track
    from workers.planning import run_plan_ahead

    path = tmp_path / "spec.yaml"
    path.write_text(SPEC)
    spec, data = load_spec(path)
    plan = make_plan(spec, "limit-1", data=data, source=str(path))
    plan.code_version = CodeVersion(git_sha="feed123", git_dirty=True, git_diff_sha256="00").as_dict()
    assert [CONTROLLERS.get(c.kind).plan_ahead is not None for c in spec.jobs[0].controllers] == [True, True, False]
    task = next(t for t in plan.evaluations if t.controller["name"] == "tt")
    root = tmp_path / "runs"
    expected = planner.reference_path(load_track(str(TINY_TRACK)), load_drone("race_4s"),
                                      PlannerConfig(thrust_fraction=0.8), root / "references")
    planned = []

    def stand_in(*args, **kwargs):  # the solve is not what is tested; plan() itself records no code version
        planned.append(args)
        ref = make_reference(FIRST_A, LAP_A)
        return dataclasses.replace(ref, meta={k: v for k, v in ref.meta.items() if k != "code_version"})

    monkeypatch.setattr(planner, "plan", stand_in)
    first = run_plan_ahead({"controller": task.controller, "env": task.env, "code_version": plan.code_version}, str(root))
    assert len(planned) == 1 and first["path"] == str(expected) and first["cache_hit"] is False
    assert first["first_lap_s"] == pytest.approx(FIRST_A) and first["lap_s"] == pytest.approx(LAP_A)
    cc = next(t for t in plan.evaluations if t.controller["name"] == "cc")  # same planner params: the same file
    again = run_plan_ahead({"controller": cc.controller, "env": cc.env, "code_version": plan.code_version}, str(root))
    assert len(planned) == 1 and again["path"] == str(expected) and again["cache_hit"] is True
    base = next(t for t in plan.evaluations if t.controller["name"] == "base")
    assert run_plan_ahead({"controller": base.controller, "env": base.env}, str(root)) == {}
    assert index(root).references == 1
    (row,) = _query(root, "SELECT git_sha, code_version_json, cache_key FROM reference_laps")
    assert row["git_sha"] == "feed123" and json.loads(row["code_version_json"])["git_dirty"] is True
    assert row["cache_key"] == expected.stem


@pytest.mark.parametrize(("edit", "expected"), [
    (("{name: tt, type: mpc, params: {planner: {thrust_fraction: 0.8}}}",
      "{name: tt, type: mpc, params: {planner: {thrust_fraction: 1.8}}}"),
     ":8: jobs.0.controllers.0.params.planner.thrust_fraction: Input should be less than or equal to 1"),
    (("{name: cc, type: mpcc, params: {planner:", "{name: cc, type: mpcc, params: {horizon_nodez: 3, planner:"),
     ":9: jobs.0.controllers.1.params.horizon_nodez: Extra inputs are not permitted"),
])
def test_mpc_params_are_validated_with_file_and_line(tmp_path, edit, expected):
    from platform.spec import load_spec
    from sim.errors import BadInputError

    assert edit[0] in SPEC
    path = tmp_path / "spec.yaml"
    path.write_text(SPEC.replace(edit[0], edit[1]))
    with pytest.raises(BadInputError) as caught:
        load_spec(path)
    assert f"spec.yaml{expected}" in str(caught.value)


@pytest.mark.slow  # the session's real plan of the three-gate test loop (planned once for all tests)
def test_a_planned_reference_is_indexed_with_its_solver_statistics(tmp_path, small_loop_reference_file):
    import shutil

    from controllers.oc.reference import Reference
    from tests.unit.test_optimal_control import FAST

    (tmp_path / "references").mkdir()
    shutil.copy(small_loop_reference_file, tmp_path / "references" / small_loop_reference_file.name)
    ref = Reference.load(small_loop_reference_file)
    assert index(tmp_path).references == 1
    (row,) = _query(tmp_path, "SELECT * FROM reference_laps")
    assert row["track"] == "oc_test_loop" and row["drone"] == "race_4s" and row["model"] == "nominal"
    assert row["first_lap_s"] == pytest.approx(ref.first_lap_time_s) and row["lap_s"] == pytest.approx(ref.lap_time_s)
    assert row["solver_status"] == "Solve_Succeeded" and row["solver_iterations"] > 0
    assert row["wall_s"] > 0 and row["cpu_s"] > 0 and row["git_sha"] == "0123abc"
    assert json.loads(row["planner_config_json"]) == json.loads(FAST.model_dump_json())
