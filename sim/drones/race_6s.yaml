# The study's 6S racer: 0.52 kg and 63 N of total thrust (thrust-to-weight about 12.4).
# The study gives mass and maximum thrust only; geometry, inertia, motor time constant, drag and
# rate limits below are plausible values for a 5-inch racing frame (true-X, 212 mm motor-to-motor
# diagonal, 5.1-inch tri-blade propellers), chosen here and not measured.
name: race_6s
description: 6S 5-inch racer of the study, 0.52 kg, 63 N total thrust (geometry and inertia assumed)
mass_kg: 0.52
inertia_kgm2: [0.0012, 0.0013, 0.0022]
rotors:
  - {name: front_left, position_m: [0.075, 0.075], spin: ccw}
  - {name: rear_left, position_m: [-0.075, 0.075], spin: cw}
  - {name: rear_right, position_m: [-0.075, -0.075], spin: ccw}
  - {name: front_right, position_m: [0.075, -0.075], spin: cw}
thrust_max_per_motor_n: 15.75
motor_time_constant_s: 0.02
yaw_torque_per_thrust_m: 0.015
linear_drag_coef_nspm: [0.18, 0.20, 0.30]
body_rate_limit_radps: [12.0, 12.0, 6.0]
rate_controller_gain_per_s: [25.0, 25.0, 40.0]
collision_radius_m: 0.13
