"""The tracking MPC flies a lap of the planned three-gate loop against the virtual drone over real UDP.

The MPC's 17-state model has rotor thrusts, which no vehicle measures: the session's motor observer
(workers.flight.observer) estimates them; the virtual drone flies the env's actuation delay, and the
MPC predicts through it plus the link's (``link_delay_s``: the state's age and the command's way).
Before, the MPC predicted from hover thrust through a delay the vehicle did not have, and flew into
a gate frame within two seconds (BENCHMARKS.md, Flight loop).
The reference is the session's plan of the unit tests' loop (tests/conftest.py), copied into the
session's references/ so the controller finds it cached. Processes are stopped by their PID only.
"""

from __future__ import annotations

import shutil

import duckdb
import pytest
import yaml

from controllers.oc.reference import Reference

pytestmark = [pytest.mark.slow, pytest.mark.realtime]  # the loop's plan (once a test session), a virtual drone, ~10 s of real time


def test_the_tracking_mpc_flies_the_planned_lap_in_real_time(tmp_path, small_loop_reference_file):
    from datasets.indexer import index_run
    from tests.unit.test_optimal_control import FAST, SMALL_TRACK
    from workers.flight.session import fly_session

    track = tmp_path / "oc_test_loop.yaml"
    track.write_text(yaml.safe_dump(SMALL_TRACK))
    root = tmp_path / "storage"
    (root / "references").mkdir(parents=True)
    shutil.copy(small_loop_reference_file, root / "references" / small_loop_reference_file.name)
    plan = Reference.load(small_loop_reference_file)
    flight = {"task_id": "tt-000", "job": "tt", "seed": 0, "rate_hz": 50, "max_speed_mps": 30, "max_time_s": 3 * plan.first_lap_time_s,
              "realtime_priority": 10,
              "controller": {"name": "tt", "type": "mpc", "params": {"planner": FAST.model_dump(mode="json")}},
              "env": {"track": str(track), "laps": 1, "max_time_s": 60, "physics": {"control_hz": 50}},
              "drone": {"driver": "virtual"},
              "safety": {"land_timeout_s": 1.0, "hover_s": 0.2, "on_end": "land", "max_first_call_s": 1.0}}
    summary = fly_session(flight, root, "exp", {})
    assert summary["outcome"] == "finished", summary
    assert summary["controller_delay_s"] == pytest.approx(0.04 + 0.02)  # the vehicle's and the link's
    (lap,) = summary["laps_s"]
    # the plan's first lap from hover; the flight adds the link's latency and the observer's error
    assert plan.first_lap_time_s <= lap < 1.25 * plan.first_lap_time_s, (lap, plan.first_lap_time_s)
    index_run(root, "exp", "tt-000")
    tracking, misses = duckdb.sql(
        f"SELECT quantile_cont(tracking_error_m, 0.9), sum(deadline_missed) "
        f"FROM read_parquet('{root}/index/telemetry/*/*.parquet') WHERE loop_time_ms IS NOT NULL").fetchall()[0]
    # metres from the reference's position at the race's time: 0.14-0.23 m measured (P90); 0.38-0.59 m
    # without the link's 20 ms in the prediction, a crash without the motor observer
    assert tracking < 0.4, tracking
    assert misses == summary["deadline_misses"]
