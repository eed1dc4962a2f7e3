# A flight session: one controller flies laps paced to the wall clock at 100 Hz, holding the
# arena (flights never overlap and run only on the node with the `arena` resource).
# The drone is virtual (the simulator) until the MAVLink flight stack lands.
experiment: arena-session
track: split_s
jobs:
  - kind: flight
    name: session
    controller: {name: baseline, type: baseline}
    drone: {driver: virtual}
    laps: 1
    rate_hz: 100
    safety: {max_speed_mps: 25, max_time_s: 60}
