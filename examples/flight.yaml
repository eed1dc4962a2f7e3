# A flight session: the kept PPO policy flies two laps in real time in a 100 Hz loop (rate_hz: the
# loop, the supervisor and the log) at its own rate (it was trained at 50 Hz: evaluated every second
# cycle, its command held in between; the summary's controller_rate_hz tells) against
# the virtual drone, a separate process speaking MAVLink over UDP on 127.0.0.1 (started by the job),
# under the safety supervisor. A weak battery is injected 12 s in: the supervisor lands the drone
# (low_battery, within its debounce), and the summary and the index name the trigger.
# Flights hold the arena (never two at once, only on the node with the `arena` resource).
#   python -m platform.submit examples/flight.yaml
#   python -m platform.query "SELECT * FROM flight_loops"
experiment: arena-session
track: split_s
jobs:
  - kind: flight
    name: session
    controller: {name: kept-policy, policy: {checkpoint: examples/policies/split_s_race_4s.pt}}
    drone:
      driver: virtual
      virtual:
        faults: [{kind: weak_battery, at_s: 12.0}]
    laps: 2
    rate_hz: 100
    safety: {max_speed_mps: 25, max_time_s: 60}
    live: {enabled: false, port: 8765}   # true: watch it in the Foxglove app at ws://127.0.0.1:8765
