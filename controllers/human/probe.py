"""List the joysticks pygame sees and print their raw axes, to write a pilot profile's mapping and calibration.

    python -m controllers.human.probe            # every device, then the axes of the first one, live
    python -m controllers.human.probe --index 1 --seconds 20

Move each stick to its ends and let it rest: the printed min / max / last of every axis are the
profile's ``min``, ``max`` and ``center``.
"""

from __future__ import annotations

import argparse
import sys
import time

from controllers.human.joystick import init_pygame_joysticks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--index", type=int, default=0)
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args(argv)
    pygame = init_pygame_joysticks()
    pygame.event.pump()
    count = pygame.joystick.get_count()
    if count == 0:
        print("no joystick connected (plug in a gamepad, or an RC transmitter in USB-joystick mode)", file=sys.stderr)
        return 1
    for k in range(count):
        device = pygame.joystick.Joystick(k)
        print(f"[{k}] {device.get_name()!r}: {device.get_numaxes()} axes, {device.get_numbuttons()} buttons, guid {device.get_guid()}")
    device = pygame.joystick.Joystick(args.index)
    n = device.get_numaxes()
    low, high = [1.0] * n, [-1.0] * n
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        pygame.event.pump()
        values = [device.get_axis(a) for a in range(n)]
        low, high = [min(a, b) for a, b in zip(low, values, strict=True)], [max(a, b) for a, b in zip(high, values, strict=True)]
        print("  ".join(f"{a}: {v:+.3f} [{lo:+.2f} {hi:+.2f}]" for a, (v, lo, hi) in enumerate(zip(values, low, high, strict=True))),
              end="\r", flush=True)
        time.sleep(0.05)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
