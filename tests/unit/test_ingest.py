"""platform.ingest (issue 19): real flight logs into the same MCAP + index form as simulated rollouts.

PX4 ULogs are PX4's three real sample logs kept in ``examples/logs/px4-ulog`` (BSD-3); RAtM and mocap CSVs are schema-faithful files made by ``tests/unit/ingest_files.py``.
Expected values are computed here from the raw files (pyulog, the generating formulas), then
compared with what the official mcap reader, pyarrow, polars and DuckDB read back.
"""

from __future__ import annotations

import bisect
import math
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from datasets.catalog import connect, run_query
from platform import ingest
from tests.unit.ingest_files import MOCAP_MAPPING, ROLL_RAD, Circle, mocap_csv, ratm_csv, throttle, vbat

REPO_ROOT = Path(__file__).resolve().parents[2]
TINY = REPO_ROOT / "tests" / "data" / "tiny_loop.yaml"
ULOGS = REPO_ROOT / "examples" / "logs" / "px4-ulog"  # PX4's sample logs (BSD-3, their LICENSE.md beside them)


def _sql(root: Path, sql: str) -> list[dict]:
    return run_query(connect(root), sql).to_pylist()


def _run(*argv: object) -> int:
    return ingest.main([str(a) for a in argv])


def _matrix_xyzw(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of xyzw quaternions (the textbook formula)."""
    x, y, z, w = (q[:, k] for k in range(4))
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], axis=1)


def _telemetry(root: Path, rollout_id: str) -> pl.DataFrame:
    files = sorted((root / "index" / "telemetry").rglob("*.parquet"))
    return pl.read_parquet(files).filter(pl.col("rollout_id") == rollout_id).sort("t_ns")


# -- PX4 ULog -------------------------------------------------------------------------------------------


def test_a_real_px4_log_imports_in_enu_flu_with_battery_and_throttle(tmp_path):
    from pyulog import ULog

    source = ULOGS / "sample_px4_events.ulg"
    assert _run(source, "--format", "ulog", "--pilot", "px4-tester", "--storage", tmp_path) == 0
    ulog = ULog(str(source))
    topic = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    att, lpos, motors, bat, rates = (topic[n] for n in ("vehicle_attitude", "vehicle_local_position", "actuator_motors",
                                                         "battery_status", "vehicle_angular_velocity"))
    t_att = att["timestamp"].astype(np.int64)

    (rollout,) = _sql(tmp_path, "SELECT * FROM rollouts")
    assert rollout["kind"] == "import" and rollout["model"] == "real" and rollout["pilot"] == "px4-tester"
    assert rollout["pilot_kind"] == "human" and rollout["n_telemetry_rows"] == len(t_att) == 622
    assert rollout["rollout_id"].startswith("ulog-") and rollout["git_sha"]  # the code version
    assert rollout["duration_s"] == pytest.approx((t_att[-1] - t_att[0]) / 1e6)

    # the official mcap reader: one racing.Telemetry message per attitude sample, measured time
    path = Path(rollout["path"])
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        decoded = [(msg.log_time, m) for _, _, msg, m in reader.iter_decoded_messages(topics=["/drone/telemetry"])]
    assert meta["run"]["kind"] == "import" and meta["run"]["format"] == "ulog" and meta["run"]["log_start_us"] == str(t_att[0])
    assert len(decoded) == 622 and [t for t, _ in decoded[:3]] == list((t_att[:3] - t_att[0]) * 1000)

    tel = _telemetry(tmp_path, rollout["rollout_id"])
    assert tel.height == 622
    # position: NED interpolated at the attitude times, by hand, -> ENU (east, north, up); invalid xy -> NULL
    t_pos = lpos["timestamp"].astype(np.int64)
    checked = 0
    for k in range(0, 622, 7):
        j = bisect.bisect_right(t_pos.tolist(), int(t_att[k])) - 1
        if j < 0 or j + 1 >= len(t_pos) or not (lpos["xy_valid"][j] and lpos["xy_valid"][j + 1]):
            continue
        w = (t_att[k] - t_pos[j]) / (t_pos[j + 1] - t_pos[j])
        north, east, down = ((1 - w) * lpos[c][j] + w * lpos[c][j + 1] for c in ("x", "y", "z"))
        row = tel.row(k, named=True)
        assert (row["px_m"], row["py_m"], row["pz_m"]) == pytest.approx((east, north, -down), abs=1e-4)
        vn = (1 - w) * lpos["vx"][j] + w * lpos["vx"][j + 1]
        assert row["vy_mps"] == pytest.approx(vn, abs=1e-4)  # north velocity is ENU y
        checked += 1
    assert checked > 40
    assert tel["px_m"].null_count() > 0  # rows where PX4 says xy is not valid

    # attitude: R_enu_flu = P R_ned_frd D (P swaps north/east and flips down, D flips y and z)
    q_ned = np.stack([att[f"q[{i}]"] for i in (1, 2, 3, 0)], axis=1).astype(np.float64)
    expected = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]]) @ _matrix_xyzw(q_ned) @ np.diag([1.0, -1, -1])
    stored = tel.select("qx", "qy", "qz", "qw").to_numpy().astype(np.float64)
    np.testing.assert_allclose(_matrix_xyzw(stored), expected, atol=2e-6)
    # body rates FRD -> FLU: (p, -q, -r), interpolated from vehicle_angular_velocity
    t_rate = rates["timestamp"].astype(np.int64)
    k = 300
    j = bisect.bisect_right(t_rate.tolist(), int(t_att[k])) - 1
    w = (t_att[k] - t_rate[j]) / (t_rate[j + 1] - t_rate[j])
    q_rate = (1 - w) * rates["xyz[1]"][j] + w * rates["xyz[1]"][j + 1]
    assert tel["wy_radps"][k] == pytest.approx(-q_rate, abs=1e-5)

    # throttle (actuator_motors, [0, 1]) and battery: the latest sample at or before each row
    def latest(times, values, t):
        j = bisect.bisect_right(times.tolist(), int(t)) - 1
        return None if j < 0 else float(values[j])

    t_mot, t_bat = motors["timestamp"].astype(np.int64), bat["timestamp"].astype(np.int64)
    for k in (0, 150, 400, 621):
        assert tel["throttle1"][k] == pytest.approx(latest(t_mot, motors["control[1]"], t_att[k]), abs=1e-6)
        assert tel["voltage_v"][k] == pytest.approx(latest(t_bat, bat["voltage_v"], t_att[k]), abs=1e-5)
    assert tel["current_a"].null_count() == 622  # PX4 logged -1: not measured
    volts = [latest(t_bat, bat["voltage_v"], t) for t in t_att]
    (drop,) = _sql(tmp_path, "SELECT * FROM voltage_drops")
    assert drop["min_voltage_v"] == pytest.approx(min(volts), abs=1e-5)
    assert drop["voltage_drop_v"] == pytest.approx(max(volts) - min(volts), abs=1e-5) and drop["voltage_drop_v"] > 0.3
    (sat,) = _sql(tmp_path, "SELECT * FROM throttle_saturation")
    held = np.array([[latest(t_mot, motors[f"control[{m}]"], t) for m in range(4)] for t in t_att])
    assert sat["throttle_saturation_frac"] == pytest.approx(float((held.max(axis=1) >= 0.99).mean()))
    assert sat["complete"] is False and sat["lap_time_s"] is None  # no track: statistics, no laps
    assert _sql(tmp_path, "SELECT count(*) AS n FROM lap_times") == [{"n": 0}]
    # pyarrow reads the same index, with units in the field metadata
    table = pq.read_table(sorted((tmp_path / "index" / "telemetry").rglob("*.parquet")))
    assert table.schema.field("voltage_v").metadata[b"unit"] == b"V" and table.num_rows == 622


def test_px4_pwm_outputs_are_normalised_with_the_logs_parameters(tmp_path):
    from pyulog import ULog

    source = ULOGS / "sample_log_small.ulg"  # actuator_outputs only, PWM_MIN 950, PWM_MAX 2000
    assert _run(source, "--format", "ulog", "--pilot", "px4", "--storage", tmp_path) == 0
    ulog = ULog(str(source))
    out = next(d.data for d in ulog.data_list if d.name == "actuator_outputs" and d.multi_id == 0)
    att = next(d.data for d in ulog.data_list if d.name == "vehicle_attitude")
    (rollout,) = _sql(tmp_path, "SELECT rollout_id FROM rollouts")
    tel = _telemetry(tmp_path, rollout["rollout_id"])
    t_out = out["timestamp"].astype(np.int64).tolist()
    for k in (10, 500, 1200):
        j = bisect.bisect_right(t_out, int(att["timestamp"][k])) - 1
        assert tel["throttle1"][k] == pytest.approx(min(max((out["output[1]"][j] - 950) / 1050, 0), 1), abs=1e-6)
    assert tel["current_a"].drop_nulls().max() > 0.5  # battery_status current in amperes


def test_a_file_that_is_not_a_ulog_is_refused(tmp_path, capsys):
    bogus = tmp_path / "flight.ulg"
    bogus.write_bytes(b"not a ulog\n" * 10)
    assert _run(bogus, "--format", "ulog", "--pilot", "x", "--storage", tmp_path / "store") == 2
    assert f"{bogus}: not a readable ULog file" in capsys.readouterr().err
    assert not (tmp_path / "store" / "logs").exists()


# -- Race Against the Machine CSV ---------------------------------------------------------------------------


def test_a_ratm_piloted_flight_gets_the_laps_of_its_positions(tmp_path):
    source = tmp_path / "flight-07p-trackRATM_500hz_freq_sync.csv"
    circle = ratm_csv(source)
    root = tmp_path / "store"
    assert _run(source, "--format", "ratm", "--track", TINY, "--pilot", "mck", "--storage", root) == 0
    (rollout,) = _sql(root, "SELECT * FROM rollouts")
    assert rollout["pilot_kind"] == "human" and rollout["pilot"] == "mck" and rollout["track"] == "tiny"
    laps = _sql(root, "SELECT * FROM laps ORDER BY lap_index")
    expected = circle.lap_times_s()
    assert len(expected) == 5
    timed = [lap["lap_time_s"] for lap in laps if lap["complete"]]
    assert timed == pytest.approx(expected, abs=1e-3)  # closed-form crossing times of the circle
    assert laps[0]["complete"] is False and laps[0]["gates_passed"] == 4  # the first lap is flown untimed
    theta_end = circle.theta(circle.t_s()[-1:])[0]
    passes = sum(1 for m in range(200) if -math.pi / 2 + m * math.pi / 2 < theta_end)  # gates every quarter turn
    assert _sql(root, "SELECT count(*) AS n FROM gate_passes") == [{"n": passes}] and passes == 27

    tel = _telemetry(root, rollout["rollout_id"])
    t = circle.t_s()
    assert tel.height == len(t) == 7000
    np.testing.assert_array_equal(tel["t_ns"].to_numpy(), np.round(t * 1e6).astype(np.int64) * 1000)
    np.testing.assert_allclose(tel.select("px_m", "py_m", "pz_m").to_numpy(), circle.position(t), atol=1e-5)
    # orientation from the column-major drone_rot: yaw along the path, banked by ROLL_RAD
    q = tel.select("qx", "qy", "qz", "qw").to_numpy().astype(np.float64)
    np.testing.assert_allclose(_matrix_xyzw(q), circle.world_from_body(t), atol=2e-6)
    # body rates: R^T of the world angular velocity (0, 0, theta_dot)
    wdot = circle.theta_dot(t)
    np.testing.assert_allclose(tel.select("wx_radps", "wy_radps", "wz_radps").to_numpy(),
                               np.stack([0 * wdot, math.sin(ROLL_RAD) * wdot, math.cos(ROLL_RAD) * wdot], 1), atol=1e-5)
    speed = np.linalg.norm(circle.velocity(t), axis=1)
    assert max(lap["max_speed_kmh"] for lap in laps) == pytest.approx(speed.max() * 3.6, rel=1e-5)
    # saturation and voltage: the same indexer as simulated laps, checked against the rows
    saturated = (throttle(t).max(axis=1) >= 0.99)
    assert sum(lap["throttle_saturation_frac"] * lap["n_telemetry_rows"] for lap in laps) == pytest.approx(saturated.sum())
    for lap in laps:
        rows = tel.filter(pl.col("lap_index") == lap["lap_index"])
        t_rows = rows["t_ns"].to_numpy() / 1e9
        assert lap["min_voltage_v"] == pytest.approx(vbat(t_rows).min(), abs=1e-5)
        assert lap["voltage_drop_v"] == pytest.approx(0.1 * (t_rows[-1] - t_rows[0]), abs=1e-5)
    assert tel["rc_thrust_us"].unique().to_list() == [1700.0]  # the RC channels, a signal of the format's own


def test_a_ratm_autonomous_flight_is_not_human(tmp_path):
    source = tmp_path / "flight-03a-ellipse_500hz_freq_sync.csv"
    ratm_csv(source, Circle(duration_s=1.0))
    root = tmp_path / "store"
    assert _run(source, "--format", "ratm", "--pilot", "tii-autonomous", "--storage", root) == 0
    assert _sql(root, "SELECT pilot_kind, track FROM rollouts") == [{"pilot_kind": "scripted", "track": ""}]
    other = tmp_path / "session.csv"  # a name that does not say: refused unless --pilot-kind says
    other.write_bytes(source.read_bytes())
    assert _run(other, "--format", "ratm", "--pilot", "x", "--storage", root) == 2
    assert _run(other, "--format", "ratm", "--pilot", "x", "--pilot-kind", "policy", "--storage", root) == 0


# -- generic mocap CSV ------------------------------------------------------------------------------------------


def test_a_mocap_log_in_another_frame_and_units_lands_on_the_track(tmp_path):
    transform = (1.5, -2.0, 0.0, 90.0)
    source, mapping = tmp_path / "vicon.csv", tmp_path / "vicon.yaml"
    circle = mocap_csv(source, transform)
    mapping.write_text(MOCAP_MAPPING)
    root = tmp_path / "store"
    assert _run(source, "--format", "mocap", "--mapping", mapping, "--track", TINY, "--transform", "1.5,-2,0,90",
                "--pilot", "bo", "--storage", root) == 0
    (rollout,) = _sql(root, "SELECT * FROM rollouts")
    tel = _telemetry(root, rollout["rollout_id"])
    t = circle.t_s()
    np.testing.assert_allclose(tel.select("px_m", "py_m", "pz_m").to_numpy(), circle.position(t), atol=1e-5)
    yaw = circle.yaw(t)
    q = tel.select("qx", "qy", "qz", "qw").to_numpy().astype(np.float64)
    np.testing.assert_allclose(_matrix_xyzw(q), circle.world_from_body(t, roll=0.0), atol=2e-6)
    assert np.abs(q[:, :2]).max() < 1e-6 and np.allclose(np.arctan2(2 * q[:, 2] * q[:, 3], 1 - 2 * q[:, 2] ** 2),
                                                          np.angle(np.exp(1j * yaw)), atol=1e-5)
    np.testing.assert_allclose(tel["speed_mps"].to_numpy()[1:-1], 8.0, rtol=1e-3)  # from positions, 4 m x 2 rad/s
    np.testing.assert_allclose(tel.select("throttle0", "throttle1", "throttle2", "throttle3").to_numpy(), throttle(t), atol=1e-6)
    np.testing.assert_allclose(tel["voltage_v"].to_numpy(), vbat(t), atol=1e-5)
    np.testing.assert_allclose(tel["current_a"].to_numpy(), 25.0, atol=1e-5)
    laps = [lap["lap_time_s"] for lap in _sql(root, "SELECT lap_time_s FROM lap_times ORDER BY lap_index")]
    assert laps == pytest.approx([2 * math.pi / 2.0] * len(circle.lap_times_s()), abs=1e-3) and len(laps) == 2
    with Path(rollout["path"]).open("rb") as f:
        reader = make_reader(f)
        attachments = {a.name: a.data for a in reader.iter_attachments()}
        topics = {c.topic for c in reader.get_summary().channels.values()}
    assert attachments["mapping.yaml"].decode() == MOCAP_MAPPING and b"name: tiny" in attachments["track.yaml"]
    assert {"/tf", "/drone/pose", "/track/gates", "/race/events"} <= topics


# -- refusals, batches, idempotence ------------------------------------------------------------------------------


def _small_ratm(tmp_path: Path, name: str = "flight-01p-x.csv") -> Path:
    source = tmp_path / name
    ratm_csv(source, Circle(duration_s=0.4))  # 200 rows: data lines 2-201
    return source


def _edit(path: Path, line: int, column: str, value: str) -> None:
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    fields = lines[line - 1].split(",")
    fields[header.index(column)] = value
    lines[line - 1] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("damage, message", [
    (lambda p: _edit(p, 50, "timestamp", p.read_text().splitlines()[48].split(",")[1]), r":50: timestamp .* \(duplicated time\)"),
    (lambda p: _edit(p, 60, "timestamp", "1700000000000000"), r":60: timestamp 1700000000000000 is not after .* \(going back time\)"),
    (lambda p: [_edit(p, k, "drone_x", "") for k in range(80, 160)], r":80-159: drone_x,drone_y,drone_z is missing .* 80 consecutive rows"),
    (lambda p: _edit(p, 33, "vbat", "lots"), r":33: column vbat: 'lots' is not a number"),
    (lambda p: p.write_text(p.read_text().replace("drone_rot[4],", "drone_rotation4,", 1)), r"missing column\(s\) drone_rot\[4\]"),
    (lambda p: p.write_text(p.read_text().replace(",thrust[2],", ",thrust_2,", 1)),
     r"has thrust\[0\], thrust\[1\], thrust\[3\] but not thrust\[2\]"),
    (lambda p: p.write_text("\n".join(p.read_text().splitlines()[:120] + ["1,2,3"] + p.read_text().splitlines()[120:])),
     r":121: Expected 156 columns, got 3"),
])
def test_a_malformed_csv_is_refused_with_its_line_and_nothing_is_written(tmp_path, capsys, damage, message):
    source = _small_ratm(tmp_path)
    damage(source)
    root = tmp_path / "store"
    assert _run(source, "--format", "ratm", "--pilot", "x", "--storage", root) == 2
    err = capsys.readouterr().err
    assert str(source) in err and __import__("re").search(message, err), err
    assert not (root / "logs").exists() and not (root / "index").exists()


def test_a_short_nan_gap_is_null_and_a_batch_reports_per_file(tmp_path, capsys):
    good = _small_ratm(tmp_path, "flight-01p-good.csv")
    for line in range(40, 45):  # 5 rows = 10 ms: NULL, not refused
        _edit(good, line, "vbat", "nan")
    bad = _small_ratm(tmp_path, "flight-02p-bad.csv")
    _edit(bad, 10, "timestamp", "5")
    root = tmp_path / "store"
    assert _run(good, bad, "--format", "ratm", "--pilot", "x", "--storage", root) == 2  # one refused: exit 2
    out, err = capsys.readouterr()
    assert f"{good}: 200 rows" in out and "imported 1 file(s), refused 1" in out
    assert f"refused: {bad}:10: timestamp 5 is not after" in err
    (row,) = _sql(root, "SELECT count(voltage_v) AS v, count(*) AS n FROM telemetry")
    assert row == {"v": 195, "n": 200}


def test_a_mapping_with_an_unknown_unit_is_refused_with_its_line(tmp_path, capsys):
    source, mapping = tmp_path / "m.csv", tmp_path / "m.yaml"
    mocap_csv(source, (0, 0, 0, 0), duration_s=0.5)
    mapping.write_text(MOCAP_MAPPING.replace("unit: mV", "unit: kV"))
    assert _run(source, "--format", "mocap", "--mapping", mapping, "--pilot", "x", "--storage", tmp_path / "s") == 2
    err = capsys.readouterr().err
    assert f"{mapping}:7: voltage.unit: Input should be 'V' or 'mV'" in err
    mapping.write_text(MOCAP_MAPPING.replace("[qw, qx, qy, qz]", "[qw, qx, qy, q_z]"))
    assert _run(source, "--format", "mocap", "--mapping", mapping, "--pilot", "x", "--storage", tmp_path / "s") == 2
    assert f"{source}: missing column(s) q_z" in capsys.readouterr().err
    assert not (tmp_path / "s" / "logs").exists()


def test_importing_a_file_again_replaces_its_rows(tmp_path, capsys):
    source = _small_ratm(tmp_path)
    root = tmp_path / "store"
    for pilot in ("anna", "anna", "anna-renamed"):
        assert _run(source, "--format", "ratm", "--track", TINY, "--pilot", pilot, "--storage", root) == 0
    assert "replaced the earlier import" in capsys.readouterr().out
    rows = _sql(root, "SELECT pilot, count(*) AS n FROM rollouts GROUP BY pilot")
    assert rows == [{"pilot": "anna-renamed", "n": 1}]
    assert _sql(root, "SELECT count(*) AS n FROM telemetry") == [{"n": 200}]
    assert len(list((root / "logs" / "imports").rglob("*.mcap"))) == 1
    changed = tmp_path / "flight-01p-y.csv"  # other content: another rollout
    changed.write_text(source.read_text().replace("frame_000001.jpg", "frame_999999.jpg"))
    assert _run(changed, "--format", "ratm", "--pilot", "anna", "--storage", root) == 0
    assert _sql(root, "SELECT count(*) AS n FROM rollouts") == [{"n": 2}]
    assert _sql(root, "SELECT count(*) AS n FROM telemetry") == [{"n": 400}]


# -- humans beside policies: pilot_comparison and replay ----------------------------------------------------------


def _fly_policy(root: Path) -> None:
    """The kept PPO policy flies one lap of split_s (the evaluate worker's controller and logger)."""
    from sim.config import RacingConfig
    from sim.env import RacingEnv
    from workers.evaluate import make_controller, rollout_logger
    from workers.race import fly_races

    spec = {"name": "ppo", "type": "rl", "policy": {"checkpoint": "kept"}}
    build, config = make_controller(spec, RacingConfig(track="split_s", laps=1, max_time_s=20.0),
                                    {"ppo": str(REPO_ROOT / "examples" / "policies" / "split_s_race_4s.pt")})
    env = RacingEnv(config, num_envs=1, seed=0)
    controller = build(env)
    logger = rollout_logger(root, "policy-eval", "ppo", ["r0000"], env, controller, kind="evaluate", controller_type="rl",
                            seeds=[0], attachments_json="{}")
    (summary,) = fly_races(env, controller, seed=0, logger=logger)
    assert len(summary.lap_times_s) == 1


def _ratm_from_rollout(path: Path, rollout: Path, stretch: float) -> None:
    """A RAtM CSV (500 Hz) of the path a simulated rollout flew, ``stretch`` times slower."""
    import pyarrow as pa
    import pyarrow.csv as pcsv

    from datasets.reader import read_rollout
    from tests.unit.ingest_files import ratm_columns

    tel = read_rollout(rollout).telemetry
    t_sim = tel["t_ns"] / 1e9 * stretch
    t = np.arange(0.0, t_sim[-1], 1 / 500)
    data: dict[str, object] = {c: np.zeros(len(t)) for c in ratm_columns()}
    data["elapsed_time"], data["timestamp"] = t, 1_700_000_000_000_000 + np.round(t * 1e6).astype(np.int64)
    data["img_filename"] = ["frame.jpg"] * len(t)
    for axis in "xyz":
        data[f"drone_{axis}"] = np.interp(t, t_sim, tel[f"p{axis}_m"])
        data[f"drone_velocity_linear_{axis}"] = np.interp(t, t_sim, tel[f"v{axis}_mps"]) / stretch
    q = np.stack([np.interp(t, t_sim, tel[c]) for c in ("qx", "qy", "qz", "qw")], axis=1)
    rot = _matrix_xyzw(q / np.linalg.norm(q, axis=1, keepdims=True)).transpose(0, 2, 1).reshape(-1, 9)
    for k in range(9):
        data[f"drone_rot[{k}]"] = rot[:, k]
    sink = pa.BufferOutputStream()
    table = pa.table(data)
    pcsv.write_csv(table, sink, write_options=pcsv.WriteOptions(quoting_style="none", include_header=False))
    path.write_bytes(",".join(table.column_names).encode() + b"\n" + sink.getvalue().to_pybytes())


@pytest.mark.slow  # the kept policy flies a lap of split_s in eager torch: ~10-20 s on the shared 2-core machine
def test_imported_human_laps_sit_beside_a_policy_and_the_baseline_and_replay_with_them(tmp_path, logged_storage):
    import shutil

    from datasets.indexer import index
    from platform import replay
    from tests.unit.test_replay import read_rrd

    root = tmp_path / "store"
    shutil.copytree(logged_storage[0] / "logs", root / "logs")  # the baseline's laps of the tiny track
    _fly_policy(root)
    index(root)
    (policy_lap,) = _sql(root, "SELECT * FROM lap_times WHERE pilot = 'ppo'")
    stretch = 1.25
    split_flight = tmp_path / "flight-05p-split_s_500hz_freq_sync.csv"
    _ratm_from_rollout(split_flight, root / "logs" / "policy-eval" / "ppo" / "r0000.mcap", stretch)
    tiny_flight = tmp_path / "flight-06p-tiny_500hz_freq_sync.csv"
    circle = ratm_csv(tiny_flight)
    assert _run(split_flight, "--format", "ratm", "--track", "split_s", "--timed-from-start", "--pilot", "mck",
                "--storage", root) == 0
    assert _run(tiny_flight, "--format", "ratm", "--track", TINY, "--pilot", "mck", "--storage", root) == 0

    table = {(r["track"], r["pilot"]): r for r in _sql(root, "SELECT * FROM pilot_comparison")}
    assert set(table) == {("tiny", "baseline"), ("tiny", "mck"), ("split_s", "ppo"), ("split_s", "mck")}
    assert table[("split_s", "mck")]["pilot_kind"] == "human" and table[("split_s", "ppo")]["pilot_kind"] == "policy"
    assert table[("tiny", "baseline")]["pilot_kind"] == "scripted"
    assert table[("split_s", "mck")]["best_lap_s"] == pytest.approx(stretch * policy_lap["lap_time_s"], abs=2e-3)
    assert table[("tiny", "mck")]["best_lap_s"] == pytest.approx(min(circle.lap_times_s()), abs=1e-3)
    three = circle.lap_times_s()
    assert table[("tiny", "mck")]["best_three_consecutive_s"] == pytest.approx(
        min(sum(three[k : k + 3]) for k in range(len(three) - 2)), abs=3e-3)
    baseline = _sql(root, "SELECT min(lap_time_s) AS best FROM lap_times WHERE pilot = 'baseline'")[0]["best"]
    assert table[("tiny", "baseline")]["best_lap_s"] == pytest.approx(baseline)

    (human_lap,) = _sql(root, "SELECT * FROM lap_times WHERE pilot = 'mck' AND track = 'split_s'")
    out = tmp_path / "overlay.rrd"
    assert replay.main(["--storage", str(root), "--lap", human_lap["lap_id"], "--lap", policy_lap["lap_id"],
                        "--save", str(out)]) == 0
    chunks = read_rrd(out)
    assert "/world/gates" in chunks
    for lap in (human_lap, policy_lap):
        base = f"laps/{lap['pilot']}/{lap['controller']}/{replay.entity_name(lap['lap_id'])}"
        assert f"/world/{base}/drone" in chunks and f"/world/{base}/path" in chunks
        rows = _sql(root, f"SELECT count(*) AS n FROM telemetry WHERE rollout_id = '{lap['rollout_id']}' "
                          f"AND lap_index = {lap['lap_index']}")[0]["n"]
        # every row of the lap replayed, and rows at the rate flown: the policy's 50 Hz, the log's own
        assert sum(b.num_rows for b in chunks[f"/{base}/speed_mps"]) == rows > 40 * lap["lap_time_s"], (rows, lap)
