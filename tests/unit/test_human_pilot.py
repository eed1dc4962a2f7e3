"""The human controller type (issue 19): rate and throttle curves, the pilot profile, stick sources
(scripted replay, recording, a pygame joystick on SDL's virtual device) and the command they make."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from controllers.human.joystick import JoystickSticks, sticks_from_raw
from controllers.human.profile import (
    AxisMap,
    PilotProfile,
    ThrottleAxisMap,
    calibrate,
    calibrate_throttle,
    load_profile,
)
from controllers.human.rates import (
    betaflight_rate_dps,
    inverse_betaflight_rate,
    inverse_throttle_curve,
    throttle_curve,
)
from controllers.human.sticks import (
    RecordingSticks,
    ScriptedSticks,
    StickLostError,
    Sticks,
    check_sticks,
    load_sticks,
    save_sticks,
)
from sim.errors import BadInputError, LinkLostError
from tests.conftest import REPO_ROOT

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
PROFILE = REPO_ROOT / "examples" / "pilots" / "gamepad.yaml"
STICKS = REPO_ROOT / "tests" / "data" / "tiny_loop_sticks.csv"


# -- rate curves: values worked out by hand from Betaflight's applyBetaflightRates --------------------

@pytest.mark.parametrize(("stick", "rc_rate", "super_rate", "expo", "expected_dps"), [
    (1.0, 1.0, 0.7, 0.0, 200 / 0.3),            # the configurator's default: 667 deg/s at full stick
    (1.0, 1.0, 0.0, 0.0, 200.0),                 # no super rate: 200 * rc_rate
    (1.0, 1.2, 0.7, 0.0, 240 / 0.3),             # 800 deg/s
    (0.5, 1.0, 0.7, 0.0, 100 / 0.65),            # super factor of the raw stick: 1 / (1 - 0.35)
    (0.5, 1.0, 0.7, 0.5, 200 * 0.28125 / 0.65),  # expo: 0.5 * 0.125 * 0.5 + 0.5 * 0.5 = 0.28125
    (-0.5, 1.0, 0.7, 0.5, -200 * 0.28125 / 0.65),
    (1.0, 2.5, 0.0, 0.0, 200 * (2.5 + 14.54 * 0.5)),  # rc_rate above 2 is stretched: 1954 deg/s
    (0.0, 1.0, 0.7, 0.3, 0.0),
    (1.0, 1.0, 0.99, 0.0, 1998.0),               # 200 / 0.01 = 20000, held at rate_limit
])
def test_betaflight_rates_match_the_formula_worked_by_hand(stick, rc_rate, super_rate, expo, expected_dps):
    assert float(betaflight_rate_dps(stick, rc_rate, super_rate, expo)) == pytest.approx(expected_dps, rel=1e-12)
    assert round(float(betaflight_rate_dps(1.0, 1.0, 0.7, 0.0))) == 667


def test_the_inverse_rate_curve_finds_the_stick_back():
    x = np.linspace(-1, 1, 41)
    for rc_rate, super_rate, expo in ((1.0, 0.7, 0.0), (0.8, 0.5, 0.6), (2.2, 0.3, 1.0)):
        rate = betaflight_rate_dps(x, rc_rate, super_rate, expo)
        assert np.all(np.diff(rate) > 0)
        np.testing.assert_allclose(inverse_betaflight_rate(rate, rc_rate, super_rate, expo), x, atol=1e-12)


def test_throttle_curve_values_and_inverse():
    # mid 0.5, expo 0.5: t = x - 0.5, out = 0.5 + t * (0.5 + 0.5 * (t / 0.5)^2)
    np.testing.assert_allclose(throttle_curve(np.array([0.0, 0.25, 0.5, 0.75, 1.0]), 0.5, 0.5),
                               [0.0, 0.5 - 0.25 * 0.625, 0.5, 0.5 + 0.25 * 0.625, 1.0], rtol=1e-12)
    # mid 0.3, expo 1: below mid y = 0.3, above y = 0.7; at x = 0.65: t = 0.35, out = 0.3 + 0.35 * 0.25
    assert float(throttle_curve(0.65, 0.3, 1.0)) == pytest.approx(0.3 + 0.35 * (0.35 / 0.7) ** 2)
    x = np.linspace(0, 1, 11)
    np.testing.assert_allclose(throttle_curve(x, 0.4, 0.0), x)  # expo 0: linear
    np.testing.assert_allclose(inverse_throttle_curve(throttle_curve(x, 0.35, 0.7), 0.35, 0.7), x, atol=1e-12)


# -- the profile ---------------------------------------------------------------------------------

GOOD_PROFILE = """\
pilot: mck
axes:
  roll: {axis: 0}
  pitch: {axis: 1, invert: true}
  yaw: {axis: 3, deadband: 0.05}
  throttle: {axis: 2}
rates:
  roll: {rc_rate: 1.0, super_rate: 0.7, expo: 0.1}
throttle: {mid: 0.4, expo: 0.3}
"""


@pytest.mark.parametrize(("old", "new", "line", "field"), [
    ("super_rate: 0.7", "super_rate: 1.2", 8, "rates.roll.super_rate"),
    ("yaw: {axis: 3, deadband: 0.05}", "yaw: {axis: 3, deadband: 0.05, centre: 0}", 5, "axes.yaw.centre"),
    ("throttle: {axis: 2}", "throttle: {axis: 0}", 3, "axes"),
    ("roll: {axis: 0}", "roll: {axis: 0, min: 0.2}", 3, "axes.roll"),
    ("pilot: mck", "pilot: 'two words'", 1, "pilot"),
    ("mid: 0.4", "mid: .nan", 9, "throttle.mid"),
])
def test_bad_profiles_are_refused_naming_file_line_and_field(tmp_path, old, new, line, field):
    path = tmp_path / "mck.yaml"
    path.write_text(GOOD_PROFILE)
    assert load_profile(path).pilot == "mck"
    path.write_text(GOOD_PROFILE.replace(old, new))
    with pytest.raises(BadInputError) as caught:
        load_profile(path)
    assert f"{path}:{line}: {field}" in str(caught.value)


def test_a_spec_with_a_bad_profile_names_both_files(tmp_path):
    from platform.spec import load_spec

    bad = tmp_path / "bad.yaml"
    bad.write_text(GOOD_PROFILE.replace("expo: 0.1", "expo: 2"))
    with pytest.raises(BadInputError) as caught:
        load_spec(REPO_ROOT / "examples" / "human_flight.yaml", overrides=[f"jobs.session.controller.params.profile={bad}"])
    message = str(caught.value)
    assert "human_flight.yaml" in message and "jobs.0.controller.params.profile" in message
    assert f"{bad}:8: rates.roll.expo" in message


def test_humans_fly_flight_jobs_only(tmp_path):
    from platform.spec import load_spec

    spec = tmp_path / "eval.yaml"
    spec.write_text(f"""\
experiment: x
jobs:
  - kind: evaluate
    name: mc
    controllers:
      - {{name: base, type: baseline}}
      - {{name: me, type: human, params: {{profile: {PROFILE}}}}}
""")
    with pytest.raises(BadInputError, match="'me' is a human pilot: humans fly flight jobs") as caught:
        load_spec(spec)
    assert f"{spec}:6: jobs.0.controllers: controller 'me'" in str(caught.value)


def test_calibration_maps_raw_axes_piecewise_with_deadband_and_inversion():
    axis = AxisMap(axis=0, min=-0.8, center=0.1, max=0.9, deadband=0.1)
    raw = np.array([-0.8, -0.35, 0.1, 0.14, 0.5, 0.9, 1.0])
    # below the centre: (raw - 0.1) / 0.9; above: (raw - 0.1) / 0.8; then |s| <= 0.1 -> 0, else (|s| - 0.1) / 0.9
    s = np.array([-1.0, -0.5, 0.0, 0.05, 0.5, 1.0, 1.0])
    expected = np.where(np.abs(s) <= 0.1, 0.0, np.sign(s) * (np.abs(s) - 0.1) / 0.9)
    np.testing.assert_allclose(calibrate(raw, axis), expected, atol=1e-12)
    np.testing.assert_allclose(calibrate(np.array([0.5]), AxisMap(axis=0, invert=True)), [-0.5])
    throttle = ThrottleAxisMap(axis=1, min=-0.9, max=0.9, invert=True)
    np.testing.assert_allclose(calibrate_throttle(np.array([0.9, 0.0, -0.9, -1.0]), throttle), [0.0, 0.5, 1.0, 1.0])


# -- stick sources ---------------------------------------------------------------------------------


def test_the_scripted_source_replays_a_recording_exactly(tmp_path):
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.005, 0.02, 50))
    table = np.column_stack((t, rng.uniform(-1, 1, (50, 3)), rng.uniform(0, 1, 50)))
    for suffix in (".csv", ".npz"):
        path = save_sticks(tmp_path / f"sticks{suffix}", table)
        np.testing.assert_array_equal(load_sticks(path), table)  # bit-exact through the file
        source = ScriptedSticks(path)
        for row in table:
            assert source.read(row[0]) == Sticks(*row)
        between = source.read(0.5 * (t[10] + t[11]))  # zero-order hold between samples
        assert between[1:] == tuple(table[10, 1:])
        assert source.read(0.0)[1:] == tuple(table[0, 1:])
        with pytest.raises(StickLostError, match="end of recording"):
            source.read(t[-1] + 0.06)
        assert ScriptedSticks(path, on_end="hold").read(t[-1] + 10)[1:] == tuple(table[-1, 1:])


def test_recording_a_source_writes_what_it_read(tmp_path):
    recorded = RecordingSticks(ScriptedSticks(STICKS))
    times = load_sticks(STICKS)[:, 0]
    for t in times:
        recorded.read(t)
        recorded.read(t)  # one sample per race time
    recorded.save(tmp_path / "again.csv")
    recorded.close()
    np.testing.assert_array_equal(load_sticks(tmp_path / "again.csv"), load_sticks(STICKS))


@pytest.mark.parametrize(("rows", "where", "message"), [
    ("t_s,roll,pitch,yaw,throttle\n0.0,0,0,0,0.5\n0.01,0,0,0,0.5\n0.01,0,0,0,0.5\n", ":4", "increase strictly"),
    ("t_s,roll,pitch,yaw,throttle\n0.0,0,0,0,0.5\n0.01,0,nan,0,0.5\n", ":3", "finite"),
    ("t_s,roll,pitch,yaw,throttle\n0.0,0,0,0,1.5\n", ":2", r"throttle in \[0, 1\]"),
    ("t_s,roll,pitch,yaw\n0.0,0,0,0\n", ":1", "header"),
    ("t_s,roll,pitch,yaw,throttle\n0.0,0,0,0,x\n", ":2", "not a number"),
])
def test_bad_stick_files_are_refused_with_their_line(tmp_path, rows, where, message):
    path = tmp_path / "bad.csv"
    path.write_text(rows)
    with pytest.raises(BadInputError, match=message) as caught:
        ScriptedSticks(path)
    assert f"{path}{where}" in str(caught.value)


def test_non_finite_sticks_are_a_lost_stick():
    with pytest.raises(StickLostError, match="pitch reads nan") as caught:
        check_sticks(Sticks(1.0, 0.0, math.nan, 0.0, 0.5))
    assert isinstance(caught.value, LinkLostError) and caught.value.reason == "pitch reads nan"


def test_profile_mapping_of_raw_joystick_values():
    profile = load_profile(PROFILE)
    # gamepad layout: roll axis 3, pitch axis 4 inverted, yaw axis 0, throttle axis 1 inverted; deadbands 0.03 / 0.05
    sticks = sticks_from_raw(2.0, (0.515, -1.0, -0.05, -0.5), profile)
    assert sticks.roll == pytest.approx((0.515 - 0.03) / 0.97) and sticks.pitch == 1.0
    assert sticks.yaw == 0.0 and sticks.throttle == pytest.approx(0.75)


def _virtual_joystick():
    from controllers.human.joystick import init_pygame_joysticks
    from tests.virtual_joystick import VirtualJoystick, sdl_library

    init_pygame_joysticks()
    if sdl_library() is None:
        pytest.skip("SDL's virtual joystick is not reachable through this pygame build")
    return VirtualJoystick(axes=6)


def test_no_joystick_is_a_lost_stick():
    from controllers.human.joystick import init_pygame_joysticks

    pygame = init_pygame_joysticks()
    pygame.event.pump()
    if pygame.joystick.get_count():  # CI machines have none (the tests' virtual ones are unplugged after use)
        pytest.skip("a joystick is connected to this machine")
    with pytest.raises(StickLostError, match="no joystick connected"):
        JoystickSticks(load_profile(PROFILE))


def test_a_pygame_joystick_is_read_through_the_profile_and_its_unplugging_is_detected():
    profile = load_profile(PROFILE)
    with _virtual_joystick() as device:
        source = JoystickSticks(profile)
        for axis, value in ((3, 0.5), (4, -1.0), (0, 0.25), (1, 0.0)):
            device.set_axis(axis, value)
        sticks = source.read(1.0)
        raw_roll = round(0.5 * 32767) / 32768  # the device holds Sint16; pygame reads it / 32768
        assert sticks.roll == pytest.approx((raw_roll - 0.03) / 0.97, abs=1e-6)
        assert sticks.pitch == pytest.approx(1.0, abs=1e-4)
        assert sticks.yaw == pytest.approx((0.25 - 0.05) / 0.95, abs=1e-4)
        assert sticks.throttle == pytest.approx(0.5, abs=1e-4)
        device.unplug()
        assert source.joystick.get_axis(3) == 0.0  # pygame reads a removed device as centred sticks
        with pytest.raises(StickLostError, match="device removed"):
            source.read(1.1)


def test_a_frozen_joystick_is_a_lost_stick():
    now = [0.0]
    profile = load_profile(PROFILE).model_copy(update={"device": PilotProfile.model_fields["device"].default.model_copy(
        update={"stale_after_s": 0.5})})
    with _virtual_joystick() as device:
        source = JoystickSticks(profile, clock=lambda: now[0])
        source.read(0.0)
        now[0] = 0.4
        device.set_axis(3, 0.1)  # it moved: fresh
        source.read(0.4)
        now[0] = 0.8
        source.read(0.8)
        now[0] = 0.95
        with pytest.raises(StickLostError, match="no stick motion for 0.55 s"):
            source.read(0.95)


# -- the command -------------------------------------------------------------------------------------


def test_sticks_become_the_race_command_in_the_body_frame():
    import torch

    from controllers.base import ControllerInput
    from controllers.human.controller import HumanPilot
    from sim.config import RacingConfig
    from sim.env import RacingEnv

    class Held:
        def __init__(self, sticks):
            self.sticks = sticks

        def read(self, t_s):
            return self.sticks._replace(t_s=t_s)

        def close(self):
            return None

    env = RacingEnv(RacingConfig(track=str(REPO_ROOT / "tests" / "data" / "tiny_loop.yaml")), num_envs=2, seed=0)
    obs = env.reset(seed=0)
    profile = load_profile(PROFILE)  # rc 1.0, super 0.7, expo 0; throttle mid 0.5 expo 0.2
    pilot = HumanPilot(env, profile, Held(Sticks(0.0, 0.5, -0.25, 0.5, 0.75)))
    action = pilot.act(ControllerInput(obs, env.state, env.next_gate, env.t_s))
    command = env.step(action).command
    roll = math.radians(100 / 0.65)
    pitch = -math.radians(50 / (1 - 0.25 * 0.7))
    yaw = -math.radians(100 / 0.65)  # yaw right: clockwise from above, -z in FLU
    throttle = 0.5 + 0.25 * (0.8 + 0.2 * 0.25)
    limit = torch.tensor(env.drone.body_rate_limit_radps)
    expected = torch.tensor([throttle * float(env.params.collective_max_mps2[0]), roll, pitch, yaw])
    expected[1:] = expected[1:].clamp(-limit, limit)
    torch.testing.assert_close(command, expected.expand(2, 4).to(command.dtype), atol=1e-4, rtol=1e-5)
    assert pilot.pilot == "demo-pilot"


# -- the view -----------------------------------------------------------------------------------------


def test_the_view_projects_the_next_gate_where_the_pinhole_model_puts_it_and_closing_it_is_a_lost_pilot():
    from controllers.base import ControllerInput
    from controllers.human.config import ViewParams
    from controllers.human.controller import HumanPilot
    from controllers.human.view import NEXT_GATE, PilotView
    from sim.config import RacingConfig
    from sim.env import RacingEnv

    env = RacingEnv(RacingConfig(track=str(REPO_ROOT / "tests" / "data" / "tiny_loop.yaml")), num_envs=1, seed=0)
    obs = env.reset(seed=0)
    track = env.track
    params = ViewParams(camera="fpv", width_px=320, height_px=240, fov_deg=90.0, camera_uptilt_deg=0.0)
    view = PilotView(track.corners_world_m.numpy(), track.arena_min_m.numpy(), track.arena_max_m.numpy(), params)
    # first person 3 m before gate a (centre (0, -4, 2), passed along +x) and 0.5 m to its right, looking along +x
    eye = np.array([-3.0, -4.5, 2.0])
    assert view.show(eye, np.eye(3), next_gate=0) < 0.2
    pixels = view.pygame.surfarray.array3d(view.screen)  # [width, height, 3]
    corner = track.corners_world_m[0, 0].numpy()  # top-left: 1.25 m left of the eye, 0.75 m above, 3 m ahead
    np.testing.assert_allclose(corner, [0.0, -3.25, 2.75], atol=1e-6)
    # focal 160 px (90 deg over 320 px): u = 160 - 160 * 1.25 / 3 = 93.3, v = 120 - 160 * 0.75 / 3 = 80
    def gate_near(u: int, v: int) -> bool:
        return bool((pixels[u - 2:u + 3, v - 2:v + 3].reshape(-1, 3) == NEXT_GATE).all(axis=1).any())
    assert gate_near(93, 80) and gate_near(173, 80) and gate_near(93, 160)  # top-right: 0.25 m right; bottom-left: 0.75 m below
    assert not gate_near(227, 80) and not gate_near(133, 120)  # nothing mirrored; the opening is empty
    view.close()

    pilot = HumanPilot(env, load_profile(PROFILE), ScriptedSticks(STICKS),
                       view=PilotView(track.corners_world_m.numpy(), track.arena_min_m.numpy(),
                                      track.arena_max_m.numpy(), ViewParams(width_px=320, height_px=240)))
    inputs = ControllerInput(obs, env.state, env.next_gate, env.t_s)
    pilot.present(inputs)
    assert pilot.view.frames == 1
    pilot.view.pygame.event.post(pilot.view.pygame.event.Event(pilot.view.pygame.QUIT))
    pilot.view.last_frame_s = -1.0
    with pytest.raises(StickLostError, match="closed the view"):
        pilot.present(inputs)
    pilot.close()


def test_the_autopilot_at_the_sticks_commands_what_the_baseline_commands():
    """The robot at the sticks: the baseline's command -> stick positions (inverse curves) -> back
    through the profile gives the baseline's command (within the profile's reach)."""
    from controllers.base import ControllerInput
    from controllers.baseline import BaselineConfig, BaselinePilot
    from controllers.human.autopilot import AutopilotSticks
    from controllers.human.controller import command_of_sticks
    from sim.config import RacingConfig
    from sim.env import RacingEnv
    from sim.task import action_to_command

    profile = load_profile(REPO_ROOT / "examples" / "pilots" / "gamepad.yaml")
    env = RacingEnv(RacingConfig(track=str(REPO_ROOT / "tests" / "data" / "tiny_loop.yaml")), num_envs=1, seed=0)
    sticks = AutopilotSticks(env, profile)
    baseline = BaselinePilot(env.track, env.drone, BaselineConfig(lookahead_m=2.5))  # the autopilot's default
    obs = env.reset(seed=0)
    collective_max = float(env.params.collective_max_mps2[0])
    assert sticks.read(0.0).roll == 0.0 and 0.0 < sticks.read(0.0).throttle < 1.0  # before any state: hands off
    moved = []
    for _ in range(60):
        inputs = ControllerInput(obs, env.state, env.next_gate, env.t_s)
        sticks.observe(inputs)
        read = sticks.read(float(env.t_s[0]))
        action = baseline.act(inputs).clamp(-1, 1)  # a twin of the autopilot's pilot, called once a step as it is
        expected = action_to_command(env.params, action)[0].double().numpy()
        np.testing.assert_allclose(command_of_sticks(read, profile, collective_max), expected, rtol=1e-6, atol=1e-6)
        moved.append((read.roll, read.pitch, read.throttle))
        obs = env.step(action).observation
    assert np.ptp(np.array(moved), axis=0).max() > 0.01
