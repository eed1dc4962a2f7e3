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
# --- realistic model (sim.realistic): BEM rotors, voltage-limited motors, Thevenin battery --------
# Sources: [A] Agilicious ModelPropellerBEM default 5.1-inch 3-blade propeller (uzh-rpg/agilicious,
# propeller_data.hpp); [K] marl-racing kolibri_model_battery_4s.yaml (one-time-constant Thevenin
# battery of Bauersfeld & Scaramuzza, RA-L 2022); [F] Flightmare / blackbird.yaml body drag;
# [S] assumed here (typical values, not measured). Calibration: with these rotors the hover thrust
# is the nominal model's exactly (the low-level controller's thrust map is the rotors' static
# thrust curve, compensated for the measured pack voltage), and full throttle on a static rotor at
# derived from it: about 131 rad/s per volt here).
realistic:
  rotor:
    radius_m: 0.0648                 # [A] r_prop = 5.1 in / 2 (the study's 5.1-inch tri-blades)
    solidity: 0.215                  # [A] sigma
    root_pitch_deg: 22.95            # [A] theta0
    twist_deg: -0.518                # [A] theta1 = -8.0 deg/m over the 0.0648 m radius
    lift_slope_per_rad: 4.797071     # [A] cl
    drag_coef_min: 0.01              # [S] minimum profile drag of a thin low-Reynolds blade section
    drag_coef_per_rad2: 4.168863     # [A] cd, read as the quadratic term of the drag polar
    air_density_kgpm3: 1.204         # [A] rho
  body_drag:
    linear_coef_nspm: [0.09, 0.11, 0.21]       # [S] nominal [0.18, 0.20, 0.30] minus the rotors' H-force at hover
    quadratic_coef_nspm2: [0.008, 0.008, 0.012] # [S] 1/2 rho Cd A of a small true-X frame (A ~ 0.012 m^2, Cd ~ 1.1)
  motor:
    efficiency: 0.85                 # [S] motor + ESC at racing loads
    avionics_power_w: 6.0            # [S]
  battery:
    cells: 6                         # the study's 6S
    capacity_ah: 1.1                 # [S] a 1100 mAh 6S racing pack (~180 g)
    ocv_coefs_v: [4.2007, -1.6391, 2.5615, -1.6656] # [S] typical LiPo curve (see race_4s)
    series_resistance_ohm_per_cell: 0.0045 # [S] high-C racing cell (DC internal resistance 4-5 mOhm)
    rc_resistance_ohm_per_cell: 0.003      # [S] polarisation
    rc_time_constant_s: 3.3                # [K] time_constant 3.3
    initial_state_of_charge: 1.0
