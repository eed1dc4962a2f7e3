# The Split-S track of UZH's drone-racing arena, as flown in the study (positions from the public
# agile_flight / marl-racing track files). World frame ENU, metres; heading = yaw of the passing
# direction in degrees (0 = +x, 90 = +y). g4 hangs above g5 and they are flown in opposite
# directions: the split-S.
name: split_s
description: Split-S, seven gates; g4 above g5 flown in opposite directions
gate:
  opening_m: 1.5        # square opening, side length
  frame_width_m: 0.25   # the frame around the opening; touching it is a crash
gates:
  - {name: g1, center_m: [-0.90, -1.27, 3.48], heading_deg: 0}
  - {name: g2, center_m: [9.09, 6.26, 1.08], heading_deg: 0}
  - {name: g3, center_m: [9.27, -3.46, 1.17], heading_deg: -144}
  - {name: g4, center_m: [-4.50, -6.14, 3.40], heading_deg: 180}
  - {name: g5, center_m: [-4.48, -5.94, 1.05], heading_deg: 0}
  - {name: g6, center_m: [4.45, -0.80, 1.09], heading_deg: 88}
  - {name: g7, center_m: [-2.65, 6.51, 1.30], heading_deg: -163}
start:
  position_m: [-5.0, 4.5, 1.2]   # hover here at the race start
  heading_deg: -55               # facing g1
arena:
  min_m: [-10.0, -8.0, 0.0]
  max_m: [14.0, 9.0, 8.0]
