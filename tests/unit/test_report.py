"""platform.report: the figures exist, are non-trivial PNGs, and the pages hold the tables."""

from __future__ import annotations

import numpy as np
import pytest

from platform import report


@pytest.fixture()
def storage(indexed_storage):
    return indexed_storage


def test_report_writes_figures_and_pages(storage, tmp_path, capsys):
    out = tmp_path / "rep"
    assert report.main(["exp-a", "--storage", str(storage), "--out", str(out)]) == 0
    from matplotlib import image

    for name in ("trajectories.png", "signals.png"):
        pixels = image.imread(out / name)
        assert pixels.shape[0] > 400 and pixels.shape[1] > 600
        assert pixels[..., :3].std() > 0.05  # not a blank canvas
        assert (out / name).stat().st_size > 30_000
    md = (out / "report.md").read_text()
    assert "| baseline | nominal | 100% |" in md and "| drop | nominal | 0% |" in md
    assert "![Trajectories](trajectories.png)" in md
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 2
    assert "wrote 2 figures" in capsys.readouterr().out


def test_unknown_experiment_exits_2(storage, tmp_path, capsys):
    assert report.main(["nope", "--storage", str(storage), "--out", str(tmp_path / "r")]) == 2
    assert "no rollouts of experiment 'nope'" in capsys.readouterr().out
    assert not (tmp_path / "r").exists()


def test_speed_colours_run_blue_to_red():
    from platform.replay import speed_colours

    c = speed_colours(np.array([0.0, 5.0, 10.0]))
    assert tuple(c[0]) == (0, 0, 255) and tuple(c[-1]) == (255, 0, 0)


def test_a_training_experiment_gets_the_value_figure(tmp_path, capsys):
    from matplotlib import image

    from datasets.indexer import index
    from tests.unit.test_rl import tiny_config
    from workers.train import TrainOutputs, run_training

    root = tmp_path / "store"
    for trial in ("trial-0", "trial-1"):
        run_training(tiny_config(**{"env.max_time_s": 0.1, "seed": int(trial[-1])}),
                     TrainOutputs(root, "exp-train", trial, checkpoint_every=3))
    index(root)
    out = tmp_path / "rep"
    assert report.main(["exp-train", "--storage", str(root), "--out", str(out)]) == 0
    pixels = image.imread(out / "value.png")
    assert pixels.shape[1] > 1200  # two policies and the (empty) MPC panel side by side
    assert pixels[..., :3].std() > 0.05
    md = (out / "report.md").read_text()
    assert "![Value function](value.png)" in md


def test_flight_sessions_get_the_pilot_comparison_table(tmp_path):
    from datasets.indexer import index
    from tests.logged import fly_logged

    root = tmp_path / "store"
    summaries = fly_logged(root, "exp-flight", "session-1", n=2, laps=3, kind="flight")
    index(root)
    out = tmp_path / "rep"
    assert report.main(["exp-flight", "--storage", str(root), "--out", str(out)]) == 0
    md = (out / "report.md").read_text()
    assert "Pilot comparison" in md
    best = min(min(s.lap_times_s) for s in summaries)
    row = next(line for line in md.splitlines() if line.startswith("| tiny | baseline |"))
    assert f"| {best:.2f} |" in row and row.endswith("| 6 |")  # best lap, 2 sessions x 3 laps
