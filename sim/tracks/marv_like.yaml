# A reconstruction "in spirit" of the study's second track (Marv). Its layout is not public, so
# this is NOT the study's track: seven gates in a 30 x 30 x 8 m arena with the same elements -
# a power loop (g2 low, g3 above it flown back), a split-S (g4 above g5, flown in opposite
# directions), a hairpin (g5 -> g6) and a climbing ladder (g6 -> g7). The split-S stands at x = -3.5,
# not -6: the time-optimal lap's return leg of the first layout passed through g5's frame there.
# g1 is flown south (heading -90), from a start north of it (2026-12-24): in the first layout it was
# flown east from a start west of it, so the return leg g7 -> g1 reached it from behind (121 degrees
# off its passing direction, TrackSpec.approach_angles_deg); a PPO policy on the study's
# gate-progress reward then hovered in front of g7 rather than pass it. World frame ENU, metres;
# heading = yaw of the passing direction in degrees (0 = +x, 90 = +y).
name: marv_like
description: reconstruction in spirit of the study's Marv track (power loop, split-S, hairpin, ladder)
gate:
  opening_m: 1.5
  frame_width_m: 0.25
gates:
  - {name: g1, center_m: [-6.0, -12.0, 1.5], heading_deg: -90}   # start straight (south), then east to g2
  - {name: g2, center_m: [6.0, -12.0, 1.5], heading_deg: 0}      # power loop: low pass...
  - {name: g3, center_m: [6.0, -12.0, 5.5], heading_deg: 180}    # ...and back over the top
  - {name: g4, center_m: [-3.5, -3.0, 5.5], heading_deg: 90}     # split-S: high gate...
  - {name: g5, center_m: [-3.5, -3.0, 1.5], heading_deg: -90}    # ...then under it, flown back
  - {name: g6, center_m: [6.0, 2.0, 1.5], heading_deg: 90}       # hairpin out of g5; ladder foot
  - {name: g7, center_m: [6.0, 8.0, 4.0], heading_deg: 90}       # ladder: climbing
start:
  position_m: [-6.0, -6.0, 1.2]
  heading_deg: -90
arena:
  min_m: [-15.0, -15.0, 0.0]
  max_m: [15.0, 15.0, 8.0]
