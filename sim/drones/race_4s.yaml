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
# --- realistic model (sim.realistic): BEM rotors, voltage-limited motors, Thevenin battery --------
# Sources: [A] Agilicious ModelPropellerBEM default 5.1-inch 3-blade propeller (uzh-rpg/agilicious,
# propeller_data.hpp); [K] marl-racing kolibri_model_battery_4s.yaml (one-time-constant Thevenin
# battery of Bauersfeld & Scaramuzza, RA-L 2022); [F] Flightmare / blackbird.yaml body drag;
# [S] assumed here (typical values, not measured). Calibration: with these rotors the hover thrust
# is the nominal model's exactly (the low-level controller's thrust map is the rotors' static
# thrust curve, compensated for the measured pack voltage), and full throttle on a static rotor at
# derived from it: about 135 rad/s per volt here).
realistic:
  rotor:
    radius_m: 0.0648                 # [A] r_prop = 5.1 in / 2
    solidity: 0.215                  # [A] sigma
    root_pitch_deg: 22.95            # [A] theta0
    twist_deg: -0.518                # [A] theta1 = -8.0 deg/m over the 0.0648 m radius
    lift_slope_per_rad: 4.797071     # [A] cl
    drag_coef_min: 0.01              # [S] minimum profile drag of a thin low-Reynolds blade section
    drag_coef_per_rad2: 4.168863     # [A] cd, read as the quadratic term of the drag polar (the
                                     #     source does not document it; gives cd ~ 0.2 at hover)
    air_density_kgpm3: 1.204         # [A] rho (20 C, sea level)
  body_drag:
    linear_coef_nspm: [0.17, 0.19, 0.33]       # [F] nominal [0.26, 0.28, 0.42] minus the rotors'
                                               #     H-force at hover (~0.09 N s/m), now modelled apart
    quadratic_coef_nspm2: [0.015, 0.015, 0.015] # [F] blackbird.yaml quadratic drag 0.015
  motor:
    efficiency: 0.85                 # [S] motor + ESC at racing loads
    avionics_power_w: 5.0            # [S] flight controller, receiver, video
  battery:
    cells: 4                         # [K] cell_series 4
    capacity_ah: 1.5                 # [S] a 1500 mAh 4S pack for a 0.75 kg drone ([K] flies 0.85 Ah on a lighter one)
    ocv_coefs_v: [4.2007, -1.6391, 2.5615, -1.6656] # [S] cubic fit of a typical LiPo discharge
                                     #     curve: 4.20 V full, 3.81 V half, 3.45 V empty, per cell
    series_resistance_ohm_per_cell: 0.006  # [S] 1500 mAh racing cell ([K] r_min is 11e-3 for its 0.85 Ah cell)
    rc_resistance_ohm_per_cell: 0.004      # [S] polarisation
    rc_time_constant_s: 3.3                # [K] time_constant 3.3
    initial_state_of_charge: 1.0
