"""Bad input fails early with errors that name what is wrong and list what is known."""

from __future__ import annotations

import textwrap

import pytest
import torch
import yaml

from sim import (
    BadInputError,
    InvalidActionError,
    RacingConfig,
    RacingEnv,
    UnknownNameError,
    load_drone,
    load_track,
)
from sim.config_io import load_model
from sim.drone import DroneSpec
from sim.track import TrackSpec

GOOD_TRACK = textwrap.dedent(
    """\
    name: tiny
    gate: {opening_m: 1.5, frame_width_m: 0.2}
    gates:
      - {name: a, center_m: [0.0, 0.0, 2.0], heading_deg: 0}
      - {name: b, center_m: [5.0, 0.0, 2.0], heading_deg: 180}
    start: {position_m: [-3.0, 0.0, 1.0]}
    arena: {min_m: [-10, -10, 0], max_m: [10, 10, 6]}
    """
)


def test_unknown_names_list_the_known_ones():
    with pytest.raises(UnknownNameError, match="unknown track 'nope'; known tracks: marv_like, split_s"):
        load_track("nope")
    with pytest.raises(UnknownNameError, match="known drones: race_4s, race_6s"):
        load_drone("race_9s")
    for field, value, known in (("track", "nope", "split_s"), ("drone", "x", "race_4s"), ("model", "neurobem", "nominal, realistic")):
        with pytest.raises(ValueError, match=known) as info:
            RacingConfig(**{field: value})
        assert field in str(info.value)


def test_a_good_track_file_loads(tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text(GOOD_TRACK)
    spec = load_track(str(path))
    assert [g.name for g in spec.gates] == ["a", "b"]


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda t: t.replace("start: {position_m: [-3.0, 0.0, 1.0]}\n", ""), r"tiny.yaml:1: start: Field required"),
        (lambda t: t.replace("[5.0, 0.0, 2.0]", "[.nan, 0.0, 2.0]"), r"tiny.yaml:5: gates.1.center_m.0: Input should be a finite number"),
        (lambda t: t.replace("heading_deg: 180", "heading_deg: .inf"), r"tiny.yaml:5: gates.1.heading_deg: Input should be a finite number"),
        (lambda t: t.replace("opening_m: 1.5", "opening_m: -1"), r"tiny.yaml:2: gate.opening_m: Input should be greater than 0"),
        (lambda t: t.replace("name: tiny", "name: tiny\ncolour: red"), r"tiny.yaml:2: colour: Extra inputs are not permitted"),
        (lambda t: t.replace("[5.0, 0.0, 2.0]", "[50.0, 0.0, 2.0]"), r"gates\[1\] \(b\) lies outside the arena"),
        (lambda t: t.replace("gates:", "gates: [").replace("heading_deg: 180}", "heading_deg: 180}}"), r"tiny.yaml:\d+: YAML syntax error"),
    ],
    ids=["missing-field", "nan", "inf", "negative", "unknown-key", "outside-arena", "yaml-syntax"],
)
def test_bad_track_files_name_the_file_line_and_field(tmp_path, edit, expected):
    path = tmp_path / "tiny.yaml"
    path.write_text(edit(GOOD_TRACK))
    with pytest.raises(BadInputError, match=expected):
        load_model(TrackSpec, path)


def test_bad_drone_file(tmp_path):
    path = tmp_path / "d.yaml"
    data = load_drone("race_4s").model_dump(mode="json")
    data["thrust_max_per_motor_n"] = 1.0  # cannot hover
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(BadInputError, match="cannot hover"):
        load_model(DroneSpec, path)


def test_missing_file_is_bad_input():
    with pytest.raises(BadInputError, match="track file not found"):
        load_track("/nonexistent/track.yaml")


def test_nan_actions_are_rejected_and_never_reach_the_state():
    env = RacingEnv(num_envs=4)
    env.reset()
    before = torch.cat(env.state[:5], -1).clone()
    action = torch.zeros(4, 4)
    action[2, 1] = float("nan")
    with pytest.raises(InvalidActionError, match=r"non-finite action for envs \[2\]"):
        env.step(action)
    assert torch.equal(torch.cat(env.state[:5], -1), before)
    with pytest.raises(InvalidActionError, match="shape"):
        env.step(torch.zeros(3, 4))
    result = env.step(torch.full((4, 4), 5.0))  # out of range is clipped to [-1, 1]
    assert torch.isfinite(result.observation).all()


def test_bad_config_values():
    with pytest.raises(ValueError, match="low 1.2 is above high 0.8"):
        RacingConfig(randomize={"thrust_scale": [1.2, 0.8]})
    with pytest.raises(ValueError, match="Extra inputs are not permitted"):
        RacingConfig(reward={"bodyrate": 0.1})
    with pytest.raises(ValueError, match="finite"):
        RacingConfig(reward={"bodyrate_coef": float("nan")})


def test_duplicate_yaml_keys_are_refused_with_their_line(tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text(GOOD_TRACK.replace("name: tiny\n", "name: tiny\nname: again\n"))
    with pytest.raises(BadInputError, match=r"tiny.yaml:2: duplicate key 'name'"):
        load_track(str(path))
