"""HumanPilot: a person's sticks in rate mode as the race command, behind controllers.base.Controller.

Each ``act`` reads the stick source at the race time, maps the sticks through the pilot's rate
curves (Betaflight rates, per axis) and throttle curve, and returns the action the flight loop
sends like a policy's: collective thrust ``throttle_out * collective_max_mps2`` (the drone's full
thrust over its mass, sim/drone.py) and body rates ``omega_cmd_body_radps`` in FLU (roll right +x,
pitch forward / nose down +y, yaw right -z), within the drone's body-rate limits.

The view is drawn by ``present(inputs)``, which the flight loop calls after it has sent the command
and stepped the drone, with the new state: the frame never delays a command, and it shows the state
the next command will be computed from (``benchmarks/pilot_view.py``: about a millisecond to draw).
A flight loop that does not call ``present`` simply shows no frames.

A lost stick (controllers.human.sticks.StickLostError) propagates out of ``act``: the flight loop's
failsafe trigger. ``save_recording(default_path)`` writes the sticks flown (when the params ask for
it; the flight loop passes a path beside the session's MCAP file), ``close()`` releases the source
and the window; ``pilot`` is the pilot's name for the logs (``pilot_kind: human`` comes from the
type's registration).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from controllers.base import ControllerInput
from controllers.human.config import HumanParams
from controllers.human.profile import PilotProfile, load_profile
from controllers.human.rates import betaflight_rate_dps, throttle_curve
from controllers.human.sticks import RecordingSticks, ScriptedSticks, StickLostError, Sticks, StickSource
from controllers.registry import ControllerRequest, PreparedController
from sim.quadrotor import rotation_matrix
from sim.task import command_to_action


def command_of_sticks(sticks: Sticks, profile: PilotProfile, collective_max_mps2: float) -> np.ndarray:
    """[collective_mps2, omega_x, omega_y, omega_z (rad/s, body FLU)] commanded by the sticks."""
    rates = profile.rates
    roll_dps = betaflight_rate_dps(sticks.roll, **rates.roll.model_dump(), rate_limit_dps=rates.rate_limit_dps)
    pitch_dps = betaflight_rate_dps(sticks.pitch, **rates.pitch.model_dump(), rate_limit_dps=rates.rate_limit_dps)
    yaw_dps = betaflight_rate_dps(sticks.yaw, **rates.yaw.model_dump(), rate_limit_dps=rates.rate_limit_dps)
    collective_mps2 = float(throttle_curve(sticks.throttle, profile.throttle.mid, profile.throttle.expo)) * collective_max_mps2
    return np.array([collective_mps2, math.radians(roll_dps), math.radians(pitch_dps), -math.radians(yaw_dps)])


class HumanPilot:
    """A pilot's sticks as a Controller: ``act`` reads the source, ``present`` draws the view."""

    def __init__(self, env, profile: PilotProfile, source: StickSource, *, name: str = "human",
                 pilot: str | None = None, view=None, record: bool | str = False) -> None:
        self.env, self.profile, self.view = env, profile, view
        self.source: StickSource = RecordingSticks(source) if record else source
        self._observe = getattr(source, "observe", None)
        """A source that sees the state (the autopilot) is shown it before each read."""
        self.record = record
        self.name = name
        self.pilot = pilot or profile.pilot
        self.last_sticks: Sticks | None = None
        self.diagnostics: dict[str, np.ndarray] = {}
        """The sticks of the last ``act`` as the type's signals (stick_roll, ...), logged into telemetry."""

    def reset(self, mask: Tensor | None = None) -> None:
        return None

    def act(self, inputs: ControllerInput) -> Tensor:
        t_s = float(inputs.t_s[0])
        if self._observe is not None:
            self._observe(inputs)
        sticks = self.source.read(t_s)
        self.last_sticks = sticks
        params = self.env.params
        command = command_of_sticks(sticks, self.profile, float(params.collective_max_mps2[0]))
        n = inputs.t_s.shape[0]
        self.diagnostics = {"stick_roll": np.full(n, sticks.roll), "stick_pitch": np.full(n, sticks.pitch),
                            "stick_yaw": np.full(n, sticks.yaw), "stick_throttle": np.full(n, sticks.throttle)}
        command_t = torch.as_tensor(command, dtype=params.rate_limit_radps.dtype).expand(n, 4)
        return command_to_action(params, command_t)

    def present(self, inputs: ControllerInput) -> None:
        """Draw the pilot's view of this state when a frame is due (max_fps); StickLostError when the
        pilot has closed the window (a pilot who cannot see is a lost pilot: the failsafe)."""
        if self.view is None or not self.view.due():
            return
        state = inputs.state
        world_from_body = rotation_matrix(state.q_world_from_body_xyzw[:1])[0]
        self.view.show(state.p_world_m[0].numpy(), world_from_body.numpy(), state.v_world_mps[0].numpy(),
                       int(inputs.next_gate[0]), hud=f"t {float(inputs.t_s[0]):6.2f} s  gate {int(inputs.next_gate[0])}")
        if self.view.quit_requested:
            raise StickLostError("the pilot closed the view", t_s=float(inputs.t_s[0]))

    def save_recording(self, default_path: str | Path) -> Path | None:
        """Write the sticks read so far (None when not recording or nothing was read)."""
        if not self.record or not isinstance(self.source, RecordingSticks) or not self.source.samples:
            return None
        return self.source.save(default_path if self.record is True else Path(self.record))

    def close(self) -> None:
        try:
            self.source.close()
        finally:
            if self.view is not None:
                self.view.close()


def open_source(params: HumanParams, profile: PilotProfile, env: object) -> StickSource:
    """The stick source the params name (a joystick is opened now; the autopilot flies ``env``'s track)."""
    if params.sticks.source == "scripted":
        return ScriptedSticks(params.sticks.path, on_end=params.sticks.on_end)
    if params.sticks.source == "autopilot":
        from controllers.human.autopilot import AutopilotSticks

        return AutopilotSticks(env, profile, lookahead_m=params.sticks.lookahead_m)
    from controllers.human.joystick import JoystickSticks

    return JoystickSticks(profile)


def prepare(request: ControllerRequest) -> PreparedController:
    """The ``human`` controller type's factory (controllers.registry)."""
    params: HumanParams = request.params

    def build(env) -> HumanPilot:
        profile = load_profile(params.profile)
        source = open_source(params, profile, env)
        view = None
        if params.view is not None:
            from controllers.human.view import PilotView

            track = env.track
            view = PilotView(track.corners_world_m.cpu().numpy(), track.arena_min_m.cpu().numpy(),
                             track.arena_max_m.cpu().numpy(), params.view, title=f"{request.name}: {profile.pilot}")
        return HumanPilot(env, profile, source, name=request.name, pilot=params.pilot, view=view, record=params.record)

    return PreparedController(build=build)
