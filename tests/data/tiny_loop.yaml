# A four-gate diamond loop for tests: the baseline pilot flies a lap in about 7 s.
name: tiny
gate: {opening_m: 1.5, frame_width_m: 0.2}
gates:
  - {name: a, center_m: [0.0, -4.0, 2.0], heading_deg: 0}
  - {name: b, center_m: [4.0, 0.0, 2.0], heading_deg: 90}
  - {name: c, center_m: [0.0, 4.0, 2.0], heading_deg: 180}
  - {name: d, center_m: [-4.0, 0.0, 2.0], heading_deg: -90}
start: {position_m: [-4.0, -4.0, 1.5], heading_deg: 0}
arena: {min_m: [-10, -10, 0], max_m: [10, 10, 6]}
