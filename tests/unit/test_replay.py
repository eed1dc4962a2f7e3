"""platform.replay: chosen laps into a Rerun recording, read back and checked against the index."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from datasets.catalog import connect, run_query
from platform import replay


@pytest.fixture()
def storage(indexed_storage):
    return indexed_storage


def read_rrd(path):
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        out.setdefault(chunk.entity_path, []).append(batch)
    return out


def test_two_laps_overlaid_with_their_signals(storage, tmp_path, capsys):
    con = connect(storage)
    laps = run_query(con, "SELECT lap_id, run_id, rollout_id, lap_index, pilot, controller FROM laps WHERE complete "
                          "ORDER BY lap_time_s LIMIT 2").to_pylist()
    assert len(laps) == 2
    out = tmp_path / "two.rrd"
    assert replay.main(["--storage", str(storage), "--lap", laps[0]["lap_id"], "--lap", laps[1]["lap_id"],
                        "--save", str(out)]) == 0
    chunks = read_rrd(out)
    assert "/world/gates" in chunks
    for lap in laps:
        base = f"laps/{lap['pilot']}/{lap['controller']}/{replay.entity_name(lap['lap_id'])}"
        rows = run_query(con, f"SELECT t_ns, speed_mps, px_m FROM telemetry WHERE rollout_id = '{lap['rollout_id']}' "
                              f"AND run_id = '{lap['run_id']}' "
                              f"AND lap_index = {lap['lap_index']} ORDER BY t_ns").to_pydict()
        speed_batches = chunks[f"/{base}/speed_mps"]
        n = sum(b.num_rows for b in speed_batches)
        assert n == len(rows["t_ns"]) > 100  # every sample of the lap, no more
        logged = np.concatenate([np.asarray(b.column(b.schema.names[-1]).to_pylist(), dtype=float).ravel()
                                 for b in speed_batches])
        np.testing.assert_allclose(np.sort(logged), np.sort(rows["speed_mps"]), rtol=1e-5)
        lap_time = [b.column("lap_time") for b in speed_batches]
        assert min(min(t.cast("int64").to_pylist()) for t in lap_time) >= 0  # aligned on the lap start
        for series in ("throttle", "body_rates_radps", "collective_cmd_mps2"):
            assert f"/{base}/{series}" in chunks
        assert f"/world/{base}/drone" in chunks and f"/world/{base}/path" in chunks
    assert "samples" in capsys.readouterr().out


def test_laps_chosen_by_sql(storage, tmp_path):
    out = tmp_path / "sql.rrd"
    assert replay.main(["--storage", str(storage), "--sql", "SELECT lap_id FROM lap_times LIMIT 3", "--save", str(out)]) == 0
    laps = [e for e in read_rrd(out) if e.endswith("/speed_mps")]
    assert len(laps) == 3


@pytest.mark.parametrize(("args", "message"), [
    (["--lap", "no-such-lap"], "no lap with id no-such-lap"),
    (["--sql", "SELECT lap_id FROM laps WHERE false"], "returned no laps"),
    (["--sql", "SELECT rollout_id FROM laps"], "must return a lap_id column"),
    (["--sql", "SELECT nonsense FROM"], "the query failed"),
    (["--lap", "x", "--spawn"], "needs a display"),
])
def test_bad_requests_exit_2(storage, tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert replay.main(["--storage", str(storage), *args, "--save", str(tmp_path / "x.rrd")]
                       if "--spawn" not in args else ["--storage", str(storage), *args]) == 2
    assert message in capsys.readouterr().out


def test_a_missing_mcap_file_exits_2(storage, tmp_path, capsys):
    con = connect(storage)
    lap = run_query(con, "SELECT l.lap_id, r.path FROM laps l JOIN rollouts r USING (rollout_id, run_id) LIMIT 1").to_pylist()[0]
    moved = tmp_path / "moved.mcap"
    shutil.move(lap["path"], moved)
    try:
        assert replay.main(["--storage", str(storage), "--lap", lap["lap_id"], "--save", str(tmp_path / "m.rrd")]) == 2
        assert "is missing" in capsys.readouterr().out
    finally:
        shutil.move(moved, lap["path"])
