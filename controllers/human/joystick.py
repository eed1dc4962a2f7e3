"""A live stick source: a gamepad, or an RC transmitter in USB-joystick mode, through pygame's joystick API.

    source = JoystickSticks(profile)        # opens the profile's device; StickLostError if there is none
    sticks = source.read(t_s)               # mapped and calibrated by the profile

pygame is imported here only (a spec validates without it). Headless (no display, CI) set
``SDL_VIDEODRIVER=dummy``; the joystick subsystem works without a window.

Lost-stick detection, each raising :class:`StickLostError` from ``read``:

- the device is removed (``JOYDEVICEREMOVED`` for our instance id; pygame itself keeps answering
  ``get_axis`` with 0.0 for a removed joystick, i.e. centred sticks, which is why the event is watched);
- no axis has changed for ``profile.device.stale_after_s`` (a frozen driver or receiver);
- an axis reads a non-finite value or one beyond the calibrated range by more than 0.5.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable

from controllers.human.profile import AXES, PilotProfile, calibrate, calibrate_throttle
from controllers.human.sticks import StickLostError, Sticks, check_sticks


def init_pygame_joysticks():
    """Import pygame and start its joystick (and event) subsystems, headless where there is no display."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import pygame

    if not pygame.display.get_init():
        pygame.display.init()  # the event queue needs the video subsystem
    if not pygame.joystick.get_init():
        pygame.joystick.init()
    return pygame


class JoystickSticks:
    def __init__(self, profile: PilotProfile, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.pygame = pygame = init_pygame_joysticks()
        self.profile, self.clock = profile, clock
        pygame.event.pump()
        count = pygame.joystick.get_count()
        device = profile.device
        if count == 0:
            raise StickLostError("no joystick connected")
        if device.index is not None:
            if device.index >= count:
                raise StickLostError(f"no joystick at index {device.index} ({count} connected)")
            index = device.index
        else:
            names = [pygame.joystick.Joystick(k).get_name() for k in range(count)]
            matching = [k for k, name in enumerate(names) if device.name_contains in name]
            if not matching:
                raise StickLostError(f"no joystick whose name contains {device.name_contains!r} (connected: {names})")
            index = matching[0]
        self.joystick = pygame.joystick.Joystick(index)
        self.name, self.instance_id = self.joystick.get_name(), self.joystick.get_instance_id()
        needed = max(getattr(profile.axes, name).axis for name in AXES) + 1
        if self.joystick.get_numaxes() < needed:
            raise StickLostError(f"joystick {self.name!r} has {self.joystick.get_numaxes()} axes, the profile maps {needed}")
        self.removed = False
        self.last_raw: tuple[float, ...] | None = None
        self.last_change_s = clock()
        self._events = (pygame.JOYDEVICEREMOVED, pygame.JOYAXISMOTION, pygame.JOYDEVICEADDED)

    def raw_axes(self) -> tuple[float, ...]:
        """The mapped axes' raw values, roll, pitch, yaw, throttle (pygame's -1..1)."""
        return tuple(self.joystick.get_axis(getattr(self.profile.axes, name).axis) for name in AXES)

    def _poll(self) -> None:
        for event in self.pygame.event.get(self._events):
            if event.type == self.pygame.JOYDEVICEREMOVED and event.instance_id == self.instance_id:
                self.removed = True

    def read(self, t_s: float) -> Sticks:
        self._poll()
        if self.removed:
            raise StickLostError(f"device removed ({self.name})", t_s=t_s)
        raw = self.raw_axes()
        axes = self.profile.axes
        for name, value in zip(AXES, raw, strict=True):
            mapping = getattr(axes, name)
            value = -value if mapping.invert else value
            if not math.isfinite(value) or not mapping.min - 0.5 <= value <= mapping.max + 0.5:
                raise StickLostError(f"{name} (axis {mapping.axis}) reads {value!r}", t_s=t_s)
        now = self.clock()
        if raw != self.last_raw:
            self.last_raw, self.last_change_s = raw, now
        stale = self.profile.device.stale_after_s
        if stale is not None and now - self.last_change_s > stale:
            raise StickLostError(f"no stick motion for {now - self.last_change_s:.2f} s (stale_after_s {stale})", t_s=t_s)
        return check_sticks(sticks_from_raw(t_s, raw, self.profile))

    def close(self) -> None:
        return None  # pygame keeps the joystick subsystem for the process; nothing to release


def sticks_from_raw(t_s: float, raw: tuple[float, float, float, float], profile: PilotProfile) -> Sticks:
    """Raw axis values (roll, pitch, yaw, throttle order) through the profile's calibration."""
    axes = profile.axes
    return Sticks(float(t_s), float(calibrate(raw[0], axes.roll)), float(calibrate(raw[1], axes.pitch)),
                  float(calibrate(raw[2], axes.yaw)), float(calibrate_throttle(raw[3], axes.throttle)))
