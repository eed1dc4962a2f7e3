# A pilot profile (controllers/human/profile.py): copy it, put your name in `pilot:`, and calibrate.
# Laid out for an Xbox-style gamepad in mode 2 under SDL's joystick API on Linux (axes: 0 left X,
# 1 left Y, 2 left trigger, 3 right X, 4 right Y, 5 right trigger); an RC transmitter in USB-joystick
# mode usually reports roll 0, pitch 1, throttle 2, yaw 3 and needs no inversions.
# Find your axes and their raw ranges with: python -m controllers.human.probe
pilot: demo-pilot
device:
  name_contains: ""          # the first joystick whose name contains this ("" = the first one)
  stale_after_s: null        # a gamepad at rest sends no events; an RC link: set 2.0 (stick lost if frozen)
axes:
  roll:     {axis: 3, deadband: 0.03}
  pitch:    {axis: 4, invert: true, deadband: 0.03}   # stick up reads -1: forward is nose down
  yaw:      {axis: 0, deadband: 0.05}
  throttle: {axis: 1, invert: true}                   # up reads -1; a centring stick: mid = half throttle
rates:                       # Betaflight "BETAFLIGHT" rates (the configurator's numbers)
  roll:  {rc_rate: 1.0, super_rate: 0.7, expo: 0.0}   # 667 deg/s at full stick
  pitch: {rc_rate: 1.0, super_rate: 0.7, expo: 0.0}
  yaw:   {rc_rate: 1.0, super_rate: 0.7, expo: 0.0}
  rate_limit_dps: 1998
throttle: {mid: 0.5, expo: 0.2}   # Betaflight thr_mid / thr_expo
