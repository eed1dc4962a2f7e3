"""One signal contract and one controller registry (issue 13).

A source that is not the simulator writes a signal of its own; the official mcap reader and
Google's protobuf decode it, pyarrow finds it in Parquet and DuckDB in SQL. Every schema derives
from the declarations; files written before the contract still read and index; a controller
type registered by a test flies through an evaluate spec.
"""

from __future__ import annotations

import math
import shutil
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from pydantic import BaseModel, ConfigDict, Field

from datasets import schemas
from datasets.catalog import build_catalog, connect, run_query
from datasets.fixed_encoding import TELEMETRY_LAYOUT
from datasets.indexer import index
from datasets.reader import read_rollout
from datasets.tables import ROLLOUT_COLUMNS, SCHEMAS
from datasets.writer import RolloutInfo, RolloutWriter, rollout_path
from sim.models import MODELS
from sim.signals import TELEMETRY, Signal
from sim.track import load_track

DATA = Path(__file__).parents[1] / "data"
TRACK = load_track(str(DATA / "tiny_loop.yaml"))
ROTOR_TEMPERATURE = Signal("rotor_temperature_c", tuple(f"rotor_temp{k}_c" for k in range(4)), "degC", "motor",
                           shape="per_motor", description="a test-only signal: winding temperature per motor")


def _write_test_source(root: Path, rows: int = 300) -> dict:
    """A mocap-like source (not the simulator): pose and throttle, no battery, plus its own signal."""
    info = RolloutInfo("exp-sig", "mocap", "r000", kind="import", controller="pilot", pilot="anna", pilot_kind="human",
                       model="real", track="tiny")
    path = rollout_path(root, info.experiment_id, info.run_id, info.rollout_id)
    writer = RolloutWriter([path], [info], TRACK, period_s=0.01,
                           produces=["position_m", "velocity_mps", "orientation_xyzw", "motor_throttle", ROTOR_TEMPERATURE])
    t = np.arange(rows) * 0.01
    throttle = np.full((rows, 4), 0.5)
    throttle[100:130, 2] = 1.0  # 30 saturated rows, all in the first lap
    temperature = 40 + np.arange(rows)[:, None] * 0.01 + np.arange(4)[None, :]
    for k in range(rows):
        if k == 150:
            writer.event(0, "gate_passed", int(t[k] * 1e9), gate_index=0, speed_mps=3.0, margin_m=0.4)
            writer.event(0, "lap_completed", int(t[k] * 1e9), lap_time_s=1.5, lap_timed=True)
        p = np.array([[math.cos(t[k]), math.sin(t[k]), 2.0]])
        v = np.array([[-math.sin(t[k]), math.cos(t[k]), 0.0]]) * 3.0
        writer.log(int(round(t[k] * 1e9)), {"position_m": p, "velocity_mps": v, "orientation_xyzw": np.array([[0, 0, 0, 1.0]]),
                                            "motor_throttle": throttle[k : k + 1], "rotor_temperature_c": temperature[k : k + 1]})
    writer.close()
    return {"path": path, "temperature": temperature}


def test_a_source_of_its_own_signal_reaches_mcap_parquet_and_sql(tmp_path):
    written = _write_test_source(tmp_path)
    path = written["path"]
    # the official mcap reader with its protobuf decoder
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = [m for _, c, _, m in reader.iter_decoded_messages(topics=["/drone/telemetry"], log_time_order=True)]
        schema = next(s for s in reader.get_summary().schemas.values() if s.name == "racing.Telemetry")
    assert len(decoded) == 300
    assert list(decoded[7].rotor_temperature_c) == pytest.approx(written["temperature"][7].tolist())
    assert decoded[7].position_m.x == pytest.approx(math.cos(0.07))
    fields = {f.name for f in decoded[0].DESCRIPTOR.fields}
    assert "battery_voltage_v" not in fields and "reward" not in fields  # not produced: not in the file's schema
    # Google's protobuf alone, from the file's own schema record
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    telemetry_class = message_factory.GetMessageClass(pool.FindMessageTypeByName("racing.Telemetry"))
    with path.open("rb") as f:
        raw = next(m for _, c, m in make_reader(f).iter_messages(topics=["/drone/telemetry"]))
    assert list(telemetry_class.FromString(raw.data).rotor_temperature_c) == pytest.approx(written["temperature"][0].tolist())

    index(tmp_path)
    table = pq.read_table(sorted((tmp_path / "index" / "telemetry").rglob("*.parquet")))
    assert table.num_rows == 300
    assert np.allclose(table.column("rotor_temp3_c").to_numpy(), written["temperature"][:, 3], atol=1e-4)
    assert table.schema.field("rotor_temp0_c").metadata[b"unit"] == b"degC"
    assert table.schema.field("px_m").metadata[b"frame"] == b"world"
    assert table.column("voltage_v").null_count == 300 and table.column("reward").null_count == 300
    assert table.column("px_m").null_count == 0

    con = connect(tmp_path)
    row = run_query(con, "SELECT max(rotor_temp1_c) AS t, count(voltage_v) AS v, count(*) AS n FROM telemetry").to_pylist()[0]
    assert row == {"t": pytest.approx(41 + 2.99, abs=1e-4), "v": 0, "n": 300}
    # lap, saturation and voltage metrics come from the same code as for simulated rollouts
    laps = run_query(con, "SELECT * FROM laps ORDER BY lap_index").to_pylist()
    assert [lap["lap_index"] for lap in laps] == [0, 1]
    first = laps[0]
    assert first["complete"] and first["lap_time_s"] == pytest.approx(1.5)
    assert first["throttle_saturation_frac"] == pytest.approx(30 / 150)  # rows 0-149: the row of the lap event opens lap 1
    assert first["min_voltage_v"] is None and first["pilot_kind"] == "human"
    assert first["max_speed_kmh"] == pytest.approx(3.0 * 3.6, rel=1e-4)
    assert run_query(con, "SELECT count(*) AS n FROM voltage_drops").to_pylist()[0]["n"] == 0


def test_schemas_derive_from_the_declarations():
    assert [f.name for f in schemas.Telemetry.DESCRIPTOR.fields] == [s.name for s in TELEMETRY]
    assert SCHEMAS["telemetry"].names == [name for name, _ in ROLLOUT_COLUMNS] + list(TELEMETRY.columns)
    assert TELEMETRY_LAYOUT.columns == list(TELEMETRY.columns)
    for signal in TELEMETRY:
        for column in signal.columns:
            field = SCHEMAS["telemetry"].field(column)
            assert field.metadata[b"unit"].decode() == signal.unit and field.nullable == signal.nullable
    # a source's own signal extends the set, a clash is refused
    assert TELEMETRY.extend(ROTOR_TEMPERATURE).columns[-1] == "rotor_temp3_c"
    with pytest.raises(ValueError, match="already a column"):
        TELEMETRY.extend(Signal("temp", ("px_m",), "degC"))
    with pytest.raises(ValueError, match="has 3 columns"):
        Signal("bad", ("a", "b"), "m", shape="vector3")


def test_a_simulated_file_declares_what_its_model_produces(logged_storage):
    root, _ = logged_storage
    data = read_rollout(root / "logs/exp-a/baseline/r000.mcap")
    names = [s.name for s in data.signals]
    nominal = MODELS.get("nominal")
    assert set(names) == {*nominal.signals, "collective_thrust_cmd_mps2", "body_rates_cmd_radps", "reward", "target_gate",
                          "t_ns", "step", "lap_index", "speed_mps"}
    assert "battery_voltage_v" not in names  # the nominal model has no battery
    assert data.telemetry["target_gate"].dtype == np.int64 and data.telemetry["lap_index"].dtype == np.int64


def test_the_writer_refuses_what_was_not_declared(tmp_path):
    info = RolloutInfo("e", "r", "x")
    with pytest.raises(KeyError, match="unknown signal 'altitude'"):
        RolloutWriter([tmp_path / "x.mcap"], [info], TRACK, produces=["altitude"], period_s=0.01)
    with pytest.raises(ValueError, match="fills these itself"):
        RolloutWriter([tmp_path / "x.mcap"], [info], TRACK, produces=["lap_index"], period_s=0.01)
    writer = RolloutWriter([tmp_path / "x.mcap"], [info], TRACK, produces=["position_m"], period_s=0.01)
    with pytest.raises(KeyError, match=r"missing \['position_m'\], not declared \['reward'\]"):
        writer.log(0, {"reward": np.zeros(1)})
    with pytest.raises(ValueError, match="unknown event kind"):
        writer.event(0, "teleported", 0)
    writer.close()


def test_files_written_before_the_contract_still_read_and_index(tmp_path):
    # a rollout written by the code of 2026-12-15 (old block column names, no signals record)
    target = tmp_path / "logs" / "legacy" / "baseline" / "r000.mcap"
    target.parent.mkdir(parents=True)
    shutil.copy(DATA / "legacy-2026-12-15-r000.mcap", target)
    data = read_rollout(target)
    assert "px_m" in data.telemetry and "px" not in data.telemetry and len(data.telemetry["t_ns"]) == 712
    index(tmp_path)
    con = connect(tmp_path)
    lap = run_query(con, "SELECT * FROM laps").to_pylist()
    assert len(lap) == 1 and lap[0]["lap_time_s"] == pytest.approx(7.100386, abs=1e-5) and lap[0]["gates_passed"] == 4
    row = run_query(con, "SELECT count(px_m) AS p, count(throttle0) AS u, count(voltage_v) AS v, max(step) AS s "
                         "FROM telemetry").to_pylist()[0]
    assert row == {"p": 712, "u": 712, "v": 0, "s": 711}


# -- the controller registry ----------------------------------------------------------------------


class HoverConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    collective_action: float = Field(0.0, ge=-1, le=1)
    """The constant normalised collective action (-1 .. 1)."""


class HoverPilot:
    def __init__(self, name: str, config: HoverConfig) -> None:
        self.name, self.config = name, config

    def reset(self, mask=None) -> None:
        return None

    def act(self, inputs) -> torch.Tensor:
        action = torch.zeros(inputs.observation.shape[0], 4)
        action[:, 0] = self.config.collective_action
        return action


@pytest.fixture()
def hover_type():
    from controllers.registry import CONTROLLERS, ControllerType, PreparedController

    kind = ControllerType(
        name="test_hover", config=HoverConfig, pilot_kind="scripted", description="constant thrust (tests only)",
        prepare=lambda request: PreparedController(build=lambda env: HoverPilot(request.name, request.params)))
    CONTROLLERS.register(kind)
    yield kind
    CONTROLLERS.unregister("test_hover")


SPEC = """\
experiment: registry
track: {track}
jobs:
  - kind: evaluate
    name: mc
    controllers:
      - {{name: sinker, type: test_hover, params: {{collective_action: {action}}}}}
    initial_states: {{count: 2, seed: 3}}
    max_time_s: 3.0
"""


def test_a_registered_controller_type_flies_through_an_evaluate_spec(tmp_path, hover_type):
    from platform.plan import make_plan
    from platform.spec import load_spec
    from sim.errors import BadInputError
    from workers.evaluate import run_eval_task

    spec_file = tmp_path / "spec.yaml"
    spec_file.write_text(SPEC.format(track=DATA / "tiny_loop.yaml", action=-1.0))
    spec, data = load_spec(spec_file)
    plan = make_plan(spec, "registry-1", data=data, source=str(spec_file))
    (task,) = plan.evaluations
    assert task.controller["type"] == "test_hover" and task.controller["params"] == {"collective_action": -1.0}
    summary = run_eval_task(asdict(task), str(tmp_path / "runs"), "registry-1", {})
    assert summary["controller"] == "sinker" and summary["n"] == 2 and summary["successes"] == 0
    assert summary["crash_reasons"] == {"ground": 2}  # no thrust: both fall
    build_catalog(tmp_path / "runs")
    rows = run_query(connect(tmp_path / "runs"), "SELECT controller, pilot_kind, outcome FROM rollouts").to_pylist()
    assert rows == [{"controller": "sinker", "pilot_kind": "scripted", "outcome": "crash"}] * 2

    spec_file.write_text(SPEC.format(track=DATA / "tiny_loop.yaml", action=2.5))
    with pytest.raises(BadInputError, match=r"spec.yaml:7: jobs.0.controllers.0.params.collective_action: "
                                            r"Input should be less than or equal to 1"):
        load_spec(spec_file)


def test_gate_passes_from_logged_positions_match_the_simulators(logged_storage):
    from datasets.gate_events import gate_events
    from sim.drone import load_drone

    root, _ = logged_storage
    data = read_rollout(root / "logs/exp-a/baseline/r000.mcap")
    tel = data.telemetry
    p = np.stack([tel[c] for c in TELEMETRY["position_m"].columns], axis=1)
    v = np.stack([tel[c] for c in TELEMETRY["velocity_mps"].columns], axis=1)
    found = gate_events(TRACK, tel["t_ns"], p, radius_m=load_drone("race_4s").collision_radius_m, v_world_mps=v)
    simulated = [e for e in data.events if e["kind"] in ("gate_passed", "lap_completed")]
    assert [(kind, f.get("gate_index", -1)) for _, kind, _, f in found] == \
        [(e["kind"], e["gate_index"] if e["kind"] == "gate_passed" else -1) for e in simulated]
    assert len(found) == 15  # 12 gates, 3 laps
    for (_, _, t_ns, fields), event in zip(found, simulated, strict=True):
        assert abs(t_ns - event["t_ns"]) < 1e5  # 0.1 ms: float32 positions
        if event["kind"] == "lap_completed":
            assert fields["lap_time_s"] == pytest.approx(event["lap_time_s"], abs=1e-4) and fields["lap_timed"]
        else:
            assert fields["speed_mps"] == pytest.approx(event["speed_mps"], rel=1e-4)


def test_a_source_without_a_pose_writes_no_transforms_and_still_indexes(tmp_path):
    # a Betaflight-like log: throttle and battery, no position (so no /tf, /drone/pose, laps from gates)
    info = RolloutInfo("exp-bf", "blackbox", "r000", kind="import", controller="pilot", pilot="bo", pilot_kind="human",
                       model="real")
    path = rollout_path(tmp_path, "exp-bf", "blackbox", "r000")
    with RolloutWriter([path], [info], TRACK, produces=["motor_throttle", "battery_voltage_v", "battery_current_a"],
                       period_s=0.002) as writer:
        for k in range(1000):
            full = k >= 500
            writer.log(k * 2_000_000, {"motor_throttle": np.full((1, 4), 1.0 if full else 0.4),
                                       "battery_voltage_v": np.array([16.4 - (1.9 if full else 0.0)]),
                                       "battery_current_a": np.array([60.0 if full else 12.0])})
    with path.open("rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert "/tf" not in topics and "/drone/pose" not in topics and "/drone/telemetry" in topics
    index(tmp_path)
    con = connect(tmp_path)
    (drop,) = run_query(con, "SELECT * FROM voltage_drops").to_pylist()
    assert drop["voltage_drop_v"] == pytest.approx(1.9, abs=1e-5) and drop["min_voltage_v"] == pytest.approx(14.5, abs=1e-5)
    (sat,) = run_query(con, "SELECT throttle_saturation_frac AS f FROM throttle_saturation").to_pylist()
    assert sat["f"] == pytest.approx(0.5)
    row = run_query(con, "SELECT count(px_m) AS p, count(voltage_v) AS v, max(speed_mps) AS s FROM telemetry").to_pylist()[0]
    assert row == {"p": 0, "v": 1000, "s": None}


def test_compaction_merges_runs_with_different_signals(tmp_path):
    import pyarrow.dataset as ds

    from datasets.compaction import compact

    _write_test_source(tmp_path)  # run 'mocap' with its own signal
    target = tmp_path / "logs" / "exp-sig" / "baseline" / "r000.mcap"  # run 'baseline': a file of 2026-12-15
    target.parent.mkdir(parents=True)
    shutil.copy(DATA / "legacy-2026-12-15-r000.mcap", target)
    index(tmp_path)
    compact(tmp_path, "exp-sig")
    index(tmp_path)  # the catalog again
    table = ds.dataset(tmp_path / "index" / "telemetry", format="parquet", partitioning="hive").to_table()
    assert table.num_rows == 300 + 712
    rows = run_query(connect(tmp_path), "SELECT run_id, count(rotor_temp0_c) AS t, count(px_m) AS p FROM telemetry "
                                        "GROUP BY run_id ORDER BY run_id").to_pylist()
    assert rows == [{"run_id": "baseline", "t": 0, "p": 712}, {"run_id": "mocap", "t": 300, "p": 300}]


def test_controller_diagnostics_reach_the_telemetry(tmp_path):
    from datasets.sim_source import RolloutLogger
    from sim.config import RacingConfig
    from sim.env import RacingEnv
    from workers.race import fly_races

    class Timed(HoverPilot):
        def act(self, inputs) -> torch.Tensor:
            n = inputs.observation.shape[0]
            self.diagnostics = {"solve_time_ms": np.full(n, 1.25), "solver_iterations": np.arange(n) + 3}
            return super().act(inputs)

    env = RacingEnv(RacingConfig(track=str(DATA / "tiny_loop.yaml"), max_time_s=0.5), num_envs=2, seed=0)
    infos = [RolloutInfo("exp-diag", "mpc", f"r{i}", controller="timed") for i in range(2)]
    logger = RolloutLogger([rollout_path(tmp_path, "exp-diag", "mpc", i.rollout_id) for i in infos], infos, TRACK,
                           control_dt_s=env.control_dt_s, diagnostics=("solve_time_ms", "solver_iterations"))
    fly_races(env, Timed("timed", HoverConfig(collective_action=0.0)), seed=0, logger=logger)
    index(tmp_path)
    rows = run_query(connect(tmp_path), "SELECT rollout_id, count(*) AS n, count(solve_time_ms) AS timed, "
                                        "max(solve_time_ms) AS t, max(solver_iterations) AS k, count(tracking_error_m) AS e "
                                        "FROM telemetry GROUP BY rollout_id ORDER BY rollout_id").to_pylist()
    assert [r["n"] - r["timed"] for r in rows] == [1, 1]  # the initial row has no solve
    assert [(r["t"], r["k"], r["e"]) for r in rows] == [(1.25, 3, 0), (1.25, 4, 0)]
