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
# The recorded file flies one lap of the tiny loop (tests/data/tiny_loop.yaml). A lost stick
# (unplugged, frozen, NaN, end of a recording, the window closed) ends the session with outcome
# "safety: stick lost". Add `record: true` to params to keep the sticks you flew (beside the MCAP file).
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
