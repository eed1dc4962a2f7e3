"""A human session is a flight job like a policy's (issue 19): a recorded stick file flown by the
``human`` controller through the flight stack (the virtual drone over UDP, the safety supervisor)
lands in ``pilot_comparison`` as ``pilot_kind: human`` with the pilot's name, beside a policy and
the baseline; a lost stick is the supervisor's ``stick_lost`` trigger, with its reason."""

from __future__ import annotations

import os
from dataclasses import asdict

import numpy as np
import pytest

from controllers.human.sticks import load_sticks, save_sticks
from datasets.catalog import connect, run_query
from datasets.indexer import index
from platform.plan import make_plan
from platform.spec import load_spec
from tests.conftest import REPO_ROOT
from workers.flight.session import run_flight

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
SPEC = REPO_ROOT / "examples" / "human_flight.yaml"
STICKS = REPO_ROOT / "tests" / "data" / "tiny_loop_sticks.csv"


def _flight(sticks: str | None, *extra: str) -> dict:
    """The example's session with a stick file replayed, or (None) the autopilot at the sticks."""
    source = "{source: autopilot}" if sticks is None else f"{{source: scripted, path: {sticks}}}"
    # the test is about the pilot's path, not this shared machine's deadlines (benchmarks.flight_loop is)
    # (so also the pre-flight limit on the first calls, half a 100 Hz period, which a busy worker can exceed)
    overrides = [f"jobs.session.controller.params.sticks={source}",
                 "jobs.session.controller.params.view=null", "jobs.session.safety.max_consecutive_misses=100000",
                 "jobs.session.safety.max_first_call_s=0.05", *extra]
    spec, data = load_spec(SPEC, overrides=overrides)
    (flight,) = make_plan(spec, "human-session-test", data=data, source=str(SPEC)).flights
    return asdict(flight)


def _capture(errors: list[BaseException], function, *args) -> None:
    try:
        function(*args)
    except BaseException as exc:  # noqa: BLE001 - reported by the test's thread
        errors.append(exc)


def _rows_in(rows: np.ndarray, table: np.ndarray) -> bool:
    """Every row of ``rows`` is a row of ``table`` (exactly)."""
    return bool((rows[:, None, :] == table[None, :, :]).all(-1).any(-1).all())


def _sql(root, sql: str) -> list[dict]:
    return run_query(connect(root), sql).to_pylist()


@pytest.mark.slow  # the session is paced to the wall clock (a 7-s lap) over the virtual drone
@pytest.mark.realtime
def test_a_stick_session_lands_in_pilot_comparison_beside_a_policy_and_the_baseline(tmp_path, logged_storage):
    """Sticks operated by the autopilot (closed loop, a robot at the sticks) fly a lap over the link;
    the session is a flight rollout of pilot_kind human with the pilot's name, in pilot_comparison
    beside the policy and the baseline, its sticks in telemetry as recorded, replayable."""
    import shutil

    from tests.unit.test_ingest import _fly_policy

    root = tmp_path / "store"
    shutil.copytree(logged_storage[0] / "logs", root / "logs")  # the baseline's laps of the tiny loop (shared fixture)
    _fly_policy(root)  # the policy's lap of split_s
    record = tmp_path / "flown.csv"
    summary = run_flight(_flight(None, f"jobs.session.controller.params.record={record}"), str(root), "human-session", {})
    assert summary["outcome"] == "finished" and summary["failsafe"] is None, (
        summary["outcome"], summary.get("preflight"), summary.get("stop_reason"), summary.get("first_calls_ms"))
    assert len(summary["laps_s"]) == 1 and 6.0 < summary["laps_s"][0] < 9.0  # about the baseline's lap
    index(root)

    table = {(r["track"], r["pilot"]): r for r in _sql(root, "SELECT * FROM pilot_comparison")}
    assert set(table) == {("tiny", "demo-pilot"), ("tiny", "baseline"), ("split_s", "ppo")}  # "drop" never finishes a lap
    human = table[("tiny", "demo-pilot")]
    assert human["pilot_kind"] == "human" and human["laps"] == 1
    assert human["best_lap_s"] == pytest.approx(summary["laps_s"][0], abs=0.011)  # laps timed from the race start
    assert table[("tiny", "baseline")]["pilot_kind"] == "scripted" and table[("split_s", "ppo")]["pilot_kind"] == "policy"
    (rollout,) = _sql(root, "SELECT * FROM rollouts WHERE pilot = 'demo-pilot'")
    assert rollout["controller"] == "human" and rollout["experiment_id"] == "human-session"
    assert rollout["kind"] == "flight" and rollout["pilot_kind"] == "human"
    (lap,) = _sql(root, "SELECT * FROM laps WHERE pilot = 'demo-pilot' AND complete")
    # the sticks flown are in the index at full rate, as the session recorded them (float32 columns)
    rows = _sql(root, "SELECT step, stick_roll, stick_pitch, stick_yaw, stick_throttle FROM telemetry "
                      "WHERE pilot = 'demo-pilot' AND step > 0 ORDER BY step")
    recorded = load_sticks(record).astype(np.float32)
    flown = np.array([[r["stick_roll"], r["stick_pitch"], r["stick_yaw"], r["stick_throttle"]] for r in rows], np.float32)
    # one reading a cycle (the cycle that finds the lap finished sends no command and reads none);
    # the recording's first samples are the pre-flight checks' readings at the start
    assert abs(len(recorded) - summary["steps"]) <= 2 and len(rows) >= summary["steps"]
    assert np.isfinite(flown).all() and np.ptp(flown[:, [0, 1, 3]], axis=0).min() > 0.05  # roll, pitch, throttle moved
    baseline_sticks = _sql(root, "SELECT count(stick_roll) AS n FROM telemetry WHERE pilot = 'baseline'")[0]["n"]
    assert baseline_sticks == 0  # NULL for pilots without sticks

    # platform.replay overlays the human's lap with the policy's
    from platform import replay
    from tests.unit.test_replay import read_rrd

    (policy_lap,) = _sql(root, "SELECT lap_id FROM lap_times WHERE pilot = 'ppo'")
    out = tmp_path / "overlay.rrd"
    assert replay.main(["--storage", str(root), "--lap", lap["lap_id"], "--lap", policy_lap["lap_id"], "--save", str(out)]) == 0
    chunks = read_rrd(out)
    for pilot, controller, lap_id in (("demo-pilot", "human", lap["lap_id"]), ("ppo", "ppo", policy_lap["lap_id"])):
        assert f"/world/laps/{pilot}/{controller}/{replay.entity_name(lap_id)}/drone" in chunks


def test_a_lost_stick_ends_the_session_with_its_reason(tmp_path):
    table = load_sticks(STICKS)
    short = save_sticks(tmp_path / "first-second.csv", table[table[:, 0] <= 1.0])  # the recording stops mid-air
    record = tmp_path / "flown.npz"
    summary = run_flight(_flight(str(short), f"jobs.session.controller.params.record={record}"),
                         str(tmp_path / "store"), "lost", {})
    assert summary["outcome"] == "failsafe: stick_lost"
    assert summary["failsafe"]["reason"] == "stick_lost" and summary["failsafe"]["response"] == "hover_land"
    assert "end of recording" in summary["stop_reason"] and summary["laps_s"] == []
    assert 1.0 < summary["wall_s"] < 3.0 and summary["rows_indexed"] >= summary["steps"]
    flown = load_sticks(record)  # the session recorded what it flew: the file's samples at its cycles' times
    kept = table[table[:, 0] <= 1.0]
    assert len(flown) > 50 and _rows_in(flown[:, 1:], kept[:, 1:]) and flown[-1, 0] <= 1.0 + 0.05
    index(tmp_path / "store")
    (rollout,) = _sql(tmp_path / "store", "SELECT * FROM rollouts")
    assert rollout["pilot_kind"] == "human" and rollout["pilot"] == "demo-pilot"


def test_a_frozen_joystick_ends_a_session_through_pygame(tmp_path):
    from tests.unit.test_human_pilot import _virtual_joystick

    profile = tmp_path / "rc.yaml"
    profile.write_text((REPO_ROOT / "examples" / "pilots" / "gamepad.yaml").read_text()
                       .replace("stale_after_s: null", "stale_after_s: 0.3"))
    spec, data = load_spec(SPEC, overrides=["jobs.session.controller.params.view=null",
                                            f"jobs.session.controller.params.profile={profile}",
                                            "jobs.session.controller.params.record=true"])
    (flight,) = make_plan(spec, "frozen", data=data, source=str(SPEC)).flights
    with _virtual_joystick() as device:
        device.set_axis(1, -0.2)  # a little over half throttle (axis 1 inverted), then nothing moves
        summary = run_flight(asdict(flight), str(tmp_path / "store"), "frozen", {})
    # frozen through the seconds of warm-up and link start: the pre-flight check grounds the drone
    assert summary["outcome"] == "preflight_failed" and not summary["logged"]
    assert "no stick motion" in summary["stop_reason"]
    assert any("pilot sticks: no stick motion" in p for p in summary["preflight"])
    # the sticks read before it was found frozen, beside where the session's MCAP file would be
    sticks_file = tmp_path / "store" / "logs" / "frozen" / flight.task_id / "session.sticks.csv"
    assert summary["sticks_file"] == str(sticks_file)
    flown = load_sticks(sticks_file)
    assert len(flown) >= 1 and np.all(flown[:, 1:4] == 0.0)
    np.testing.assert_allclose(flown[:, 4], 0.5 + 0.5 * round(0.2 * 32767) / 32768, atol=1e-12)
