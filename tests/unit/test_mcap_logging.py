"""Rollout MCAP files: every channel round-trips, schema names, metadata, salvage of damaged files."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from datasets.reader import read_rollout


def _decoded(path):
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id] for c in summary.channels}
        messages = {}
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            messages.setdefault(channel.topic, []).append((message.log_time, decoded))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    return schemas, messages, metadata, attachments


def test_schema_names_are_the_exact_foxglove_and_racing_names(logged_storage):
    root, _ = logged_storage
    schemas, _, _, _ = _decoded(root / "logs/exp-a/baseline/r000.mcap")
    names = {topic: (schema.name, schema.encoding) for topic, schema in schemas.items()}
    assert names == {
        "/tf": ("foxglove.FrameTransform", "protobuf"),
        "/drone/pose": ("foxglove.PoseInFrame", "protobuf"),
        "/track/gates": ("foxglove.SceneUpdate", "protobuf"),
        "/drone/telemetry": ("racing.Telemetry", "protobuf"),
        "/drone/telemetry_block": ("racing.TelemetryBlock", "protobuf"),
        "/race/events": ("racing.RaceEvent", "protobuf"),
    }


def test_every_channel_round_trips(logged_storage):
    root, summaries = logged_storage
    summary = summaries["laps"][0]
    schemas, messages, metadata, attachments = _decoded(root / "logs/exp-a/baseline/r000.mcap")
    steps = int(round(summary.duration_s / 0.01))
    telemetry = messages["/drone/telemetry"]
    assert len(telemetry) == steps + 1  # the initial state and one per step
    assert len(messages["/tf"]) == len(messages["/drone/pose"]) == steps + 1
    # per-step messages agree with each other: pose, transform, telemetry
    for (t_tf, tf), (t_pose, pose), (t_tel, tel) in zip(messages["/tf"][::97], messages["/drone/pose"][::97], telemetry[::97], strict=True):
        assert t_tf == t_pose == t_tel == tel.t_ns == tel.step * 10_000_000
        assert tf.parent_frame_id == "world" and tf.child_frame_id == "base_link"
        assert tf.timestamp.seconds * 10**9 + tf.timestamp.nanos == tel.t_ns
        assert (tf.translation.x, tf.translation.y, tf.translation.z) == (tel.position_m.x, tel.position_m.y, tel.position_m.z)
        assert pose.pose.orientation.w == pytest.approx(tel.orientation_xyzw.w)
        assert len(tel.motor_thrust_n) == len(tel.motor_throttle) == 4
        assert all(0.0 <= u <= 1.0 + 1e-9 for u in tel.motor_throttle)
        assert tel.speed_mps == pytest.approx(np.linalg.norm([tel.velocity_mps.x, tel.velocity_mps.y, tel.velocity_mps.z]))
    (_, scene), = messages["/track/gates"]
    assert [e.id for e in scene.entities] == ["a", "b", "c", "d"] and all(len(e.cubes) == 4 for e in scene.entities)
    # blocks hold the same rows as the per-step messages
    rows = sum(block.rows for _, block in messages["/drone/telemetry_block"])
    assert rows == steps + 1
    events = [e for _, e in messages["/race/events"]]
    kinds = [e.kind for e in events]
    assert kinds.count("gate_passed") == 12 and kinds.count("lap_completed") == 3 and kinds[-1] == "finished"
    laps = [e.lap_time_s for e in events if e.kind == "lap_completed"]
    assert laps == pytest.approx(summary.lap_times_s, abs=1e-5)
    assert metadata["run"]["experiment_id"] == "exp-a" and metadata["run"]["pilot_kind"] == "scripted"
    assert metadata["run"]["thrust_scale"] == "1.0"
    assert set(attachments) == {"track.yaml", "spec.json"}


def test_reader_columns_match_the_messages(logged_storage):
    root, _ = logged_storage
    data = read_rollout(root / "logs/exp-a/baseline/r001.mcap")
    assert data.complete and data.error is None
    assert np.array_equal(data.telemetry["step"], np.arange(len(data.telemetry["step"])))
    assert data.metadata["rollout_id"] == "r001"


def test_crash_event_records_its_reason(logged_storage):
    root, summaries = logged_storage
    data = read_rollout(root / "logs/exp-a/drop/r000.mcap")
    assert summaries["crash"][0].crash_reason == "ground"
    assert data.events[-1]["kind"] == "crash" and data.events[-1]["crash_reason"] == "ground"


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.5, 0.77, 0.999])
def test_a_truncated_file_keeps_every_complete_chunk(logged_storage, tmp_path, fraction):
    root, _ = logged_storage
    original = (root / "logs/exp-a/baseline/r000.mcap").read_bytes()
    full = read_rollout(root / "logs/exp-a/baseline/r000.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(original[: int(len(original) * fraction)])
    data = read_rollout(cut)
    assert not data.complete and data.error
    rows = len(data.telemetry.get("step", []))
    assert rows <= len(full.telemetry["step"])
    if rows:  # what survives is a prefix of the rollout, whole seconds of it
        assert np.array_equal(data.telemetry["step"], full.telemetry["step"][:rows])
        assert rows % 100 == 0 or rows == len(full.telemetry["step"])
    # about the share of the file that is left (blocks are flushed every second)
    assert rows >= (fraction - 0.1) * len(full.telemetry["step"]) - 100



# the block layout of files written before 2026-12-12 (float64, t_ns among the columns, old names)
BLOCK_COLUMNS = (
    "t_ns", "step", "px", "py", "pz", "vx", "vy", "vz", "qx", "qy", "qz", "qw", "wx", "wy", "wz",
    "collective_cmd", "wcmdx", "wcmdy", "wcmdz", "f0", "f1", "f2", "f3", "u0", "u1", "u2", "u3",
    "voltage_v", "current_a", "reward", "target_gate", "lap_index", "speed_mps",
)  # fmt: skip


def test_telemetry_blocks_keep_exact_times_and_older_float64_blocks_still_decode():
    from datasets import schemas
    from datasets.contract import LEGACY_BLOCK_COLUMNS
    from datasets.reader import decode_block

    rng = np.random.default_rng(0)
    values = rng.normal(size=(len(BLOCK_COLUMNS), 100))
    values[0] = 1_700_000_000_000_000_000 + np.arange(100) * 10_000_000  # t_ns beyond float32's reach
    old = schemas.TelemetryBlock(t_ns_first=int(values[0, 0]), t_ns_last=int(values[0, -1]), rows=100,
                                 column_names=BLOCK_COLUMNS, values=values.astype("<f8").tobytes())
    names, t_ns, matrix = decode_block(old.SerializeToString())
    assert names == [LEGACY_BLOCK_COLUMNS.get(c, c) for c in BLOCK_COLUMNS[1:]]  # old names -> today's
    assert t_ns.dtype == np.int64 and matrix.dtype == np.float32
    assert np.array_equal(t_ns, values[0].astype(np.int64))
    assert np.allclose(matrix, values[1:], rtol=1e-6, atol=1e-6)
    new = schemas.TelemetryBlock(t_ns_first=int(t_ns[0]), t_ns_last=int(t_ns[-1]), rows=100, column_names=names,
                                 t_ns=t_ns.tobytes(), values_f4=matrix.tobytes())
    names2, t_ns2, matrix2 = decode_block(new.SerializeToString())
    assert names2 == names and np.array_equal(t_ns2, t_ns) and np.array_equal(matrix2, matrix)
