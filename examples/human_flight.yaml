# A human flies the virtual drone: the pilot's sticks (pygame joystick: a gamepad or an RC
# transmitter in USB-joystick mode) in rate mode, with a chase-camera window to fly by.
#
#   python -m platform.submit examples/human_flight.yaml
#
# Replay a recorded stick file instead of a joystick (what the tests and CI do; no window):
#
#   python -m platform.submit examples/human_flight.yaml \
#     --set jobs.session.controller.params.sticks='{source: scripted, path: tests/data/tiny_loop_sticks.csv}' \
#     --set jobs.session.controller.params.view=null
#
# The recorded file flies one lap of the tiny loop (tests/data/tiny_loop.yaml) open loop. A lost
# stick (unplugged, frozen, NaN, end of a recording, the window closed) is the safety supervisor's
# `stick_lost` trigger: the drone hovers, then lands (outcome "failsafe: stick_lost"); before take-off
# it fails the pre-flight check. Add `record: true` to params to keep the sticks you flew (beside the
# MCAP file).
experiment: human-session
track: tests/data/tiny_loop.yaml
jobs:
  - kind: flight
    name: session
    controller:
      name: human
      type: human
      params:
        profile: examples/pilots/gamepad.yaml
        sticks: {source: joystick}
        view: {camera: chase}
    drone: {driver: virtual}
    laps: 1
    rate_hz: 100
    safety: {max_speed_mps: 25, max_time_s: 60}
