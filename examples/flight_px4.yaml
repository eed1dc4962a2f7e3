# A flight session on a real PX4 vehicle (or PX4 SITL): offboard body rates + thrust over MAVLink.
# Read README "Real flights" and its checklist first. The connection is PX4's offboard link as
# MAVLink users write it; /dev/ttyACM0:921600 for USB, tcp:HOST:5760 for ArduPilot SITL.
#   python -m platform.submit examples/flight_px4.yaml --address <the arena cluster>
experiment: arena-px4
track: split_s
jobs:
  - kind: flight
    name: session
    controller: {name: careful, type: baseline, params: {max_speed_mps: 3.0}}
    drone:
      driver: mavlink
      connection: "udpin:0.0.0.0:14540"
      autopilot: px4
      hover_thrust: 0.38          # the vehicle's MPC_THR_HOVER
      connect_timeout_s: 30
    laps: 1
    rate_hz: 100
    safety:
      max_speed_mps: 5
      max_time_s: 90
      geofence_margin_m: 1.0
      min_battery_v: 15.2         # 4S: 3.8 V a cell before arming
      land_battery_v: 14.0        # 3.5 V a cell in flight
      responses: {kill: disarm, link_loss: land, geofence: hover_land}
    live: {enabled: true, host: 127.0.0.1, port: 8765}
