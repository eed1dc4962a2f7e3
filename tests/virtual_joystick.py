"""A virtual joystick for the tests: SDL's own (SDL_JoystickAttachVirtual, SDL >= 2.0.14), called
through ctypes on the SDL library that pygame's wheel bundles, since pygame does not expose it.

pygame then sees a real SDL joystick device (``pygame.joystick.get_count()``, ``Joystick(k)``,
``JOYAXISMOTION`` and ``JOYDEVICEREMOVED`` events): the code under test runs its real pygame path.

    with VirtualJoystick(axes=6) as stick:
        stick.set_axis(3, 0.5)       # -1..1 -> Sint16
        ...
        stick.unplug()               # JOYDEVICEREMOVED
"""

from __future__ import annotations

import ctypes
import glob
import os

SDL_JOYSTICK_TYPE_GAMECONTROLLER = 1


def sdl_library() -> ctypes.CDLL | None:
    """The SDL2 library pygame loaded (None where it cannot be found, e.g. a system SDL build)."""
    import pygame

    here = os.path.dirname(pygame.__file__)
    for pattern in ("../pygame.libs/libSDL2-*.so*", ".dylibs/libSDL2*.dylib", "SDL2.dll"):
        found = glob.glob(os.path.join(here, pattern))
        if found:
            lib = ctypes.CDLL(found[0])
            if hasattr(lib, "SDL_JoystickAttachVirtual"):
                lib.SDL_JoystickAttachVirtual.restype = ctypes.c_int
                lib.SDL_JoystickAttachVirtual.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int]
                lib.SDL_JoystickOpen.restype = ctypes.c_void_p
                lib.SDL_JoystickOpen.argtypes = [ctypes.c_int]
                lib.SDL_JoystickClose.argtypes = [ctypes.c_void_p]
                lib.SDL_JoystickSetVirtualAxis.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int16]
                lib.SDL_JoystickDetachVirtual.argtypes = [ctypes.c_int]
                lib.SDL_JoystickIsVirtual.argtypes = [ctypes.c_int]
                lib.SDL_NumJoysticks.restype = ctypes.c_int
                lib.SDL_JoystickUpdate.argtypes = []
                return lib
    return None


class VirtualJoystick:
    def __init__(self, axes: int = 6, buttons: int = 0) -> None:
        from controllers.human.joystick import init_pygame_joysticks

        self.pygame = init_pygame_joysticks()
        self.sdl = sdl_library()
        if self.sdl is None:
            raise RuntimeError("SDL's virtual joystick API is not reachable through pygame's SDL library")
        self.device_index = self.sdl.SDL_JoystickAttachVirtual(SDL_JOYSTICK_TYPE_GAMECONTROLLER, axes, buttons, 0)
        if self.device_index < 0:
            raise RuntimeError("SDL_JoystickAttachVirtual failed")
        self.handle = self.sdl.SDL_JoystickOpen(self.device_index)  # axes are set through an open handle
        self.attached = True
        for axis in range(axes):  # SDL starts a virtual game controller's trigger axes (4, 5) at -32768
            self.sdl.SDL_JoystickSetVirtualAxis(self.handle, axis, 0)
        self.sdl.SDL_JoystickUpdate()
        self.pygame.event.pump()

    def set_axis(self, axis: int, value: float) -> None:
        raw = max(-32768, min(32767, round(value * 32767)))
        self.sdl.SDL_JoystickSetVirtualAxis(self.handle, axis, raw)
        self.sdl.SDL_JoystickUpdate()
        self.pygame.event.pump()

    def unplug(self) -> None:
        if self.attached:
            self.attached = False
            index = next(k for k in range(self.sdl.SDL_NumJoysticks()) if self.sdl.SDL_JoystickIsVirtual(k))
            self.sdl.SDL_JoystickClose(self.handle)
            self.sdl.SDL_JoystickDetachVirtual(index)
            self.pygame.event.pump()

    def __enter__(self) -> VirtualJoystick:
        return self

    def __exit__(self, *exc: object) -> None:
        self.unplug()
