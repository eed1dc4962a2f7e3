# A 4S racing quadrotor of the Kolibri/"blackbird" class used in UZH's drone-racing work.
# Units are in the field names; body frame FLU (x forward, y left, z up).
name: race_4s
description: 4S racing quadrotor, 0.752 kg, thrust-to-weight about 4.6
mass_kg: 0.752
inertia_kgm2: [0.0025, 0.0021, 0.0043]   # diagonal, body axes
rotors:                                   # positions in the body x-y plane; spin seen from above
  - {name: front_left, position_m: [0.075, 0.10], spin: ccw}
  - {name: rear_left, position_m: [-0.075, 0.10], spin: cw}
  - {name: rear_right, position_m: [-0.075, -0.10], spin: ccw}
  - {name: front_right, position_m: [0.075, -0.10], spin: cw}
thrust_max_per_motor_n: 8.5
motor_time_constant_s: 0.033
yaw_torque_per_thrust_m: 0.022           # rotor drag torque per newton of thrust
linear_drag_coef_nspm: [0.26, 0.28, 0.42] # body-frame linear drag, N per m/s
body_rate_limit_radps: [10.0, 10.0, 4.0]
rate_controller_gain_per_s: [20.0, 20.0, 40.0]
collision_radius_m: 0.15
