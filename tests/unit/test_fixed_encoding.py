"""The vectorised protobuf encoder writes what Google's protobuf library reads."""

from __future__ import annotations

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

from datasets.fixed_encoding import FRAME_TRANSFORM, POSE_IN_FRAME
from datasets.fixed_encoding import TELEMETRY_LAYOUT as TELEMETRY
from datasets.schemas import Telemetry


def test_telemetry_batch_decodes_row_by_row():
    n, rng = 7, np.random.default_rng(0)
    columns = {name: rng.normal(size=n) for name in TELEMETRY.columns}
    columns |= {"t_ns": np.arange(n) * 10_000_000 + 2**40, "step": np.arange(n), "target_gate": np.arange(n) % 7,
                "lap_index": np.full(n, -3)}
    encoded = TELEMETRY.encode(columns, n)
    assert encoded.shape == (n, TELEMETRY.length)
    for i in range(n):
        message = Telemetry.FromString(encoded[i].tobytes())
        assert message.t_ns == columns["t_ns"][i] and message.step == i and message.lap_index == -3
        assert message.position_m.y == columns["py_m"][i] and message.orientation_xyzw.w == columns["qw"][i]
        assert list(message.motor_throttle) == [columns[f"throttle{m}"][i] for m in range(4)]
        assert message.speed_mps == columns["speed_mps"][i]


@pytest.mark.parametrize("t_ns", [0, 999_999_999, 1_000_000_000, 123 * 10**9 + 456, 10**9 * 86_400 * 365])
def test_foxglove_timestamps_as_five_byte_varints(t_ns):
    columns = {"t_sec": t_ns // 10**9, "t_nsec": t_ns % 10**9, "px_m": 1.5, "py_m": -2.0, "pz_m": 3.0,
               "qx": 0.0, "qy": 0.0, "qz": 0.6, "qw": 0.8}
    tf = FrameTransform.FromString(FRAME_TRANSFORM.encode(columns, 1)[0].tobytes())
    pose = PoseInFrame.FromString(POSE_IN_FRAME.encode(columns, 1)[0].tobytes())
    for stamp in (tf.timestamp, pose.timestamp):
        assert stamp.seconds * 10**9 + stamp.nanos == t_ns
    assert (tf.parent_frame_id, tf.child_frame_id, pose.frame_id) == ("world", "base_link", "world")
    assert (tf.translation.x, pose.pose.position.z, tf.rotation.z, pose.pose.orientation.w) == (1.5, 3.0, 0.6, 0.8)


def test_matrix_encoder_matches_the_column_encoder():
    n, rng = 5, np.random.default_rng(1)
    order = list(reversed(TELEMETRY.columns))
    matrix = rng.normal(size=(n, len(order)))
    by_matrix = TELEMETRY.matrix_encoder(order)(matrix)
    by_columns = TELEMETRY.encode({name: matrix[:, k] for k, name in enumerate(order)}, n)
    assert np.array_equal(by_matrix, by_columns)
