"""Human pilots: a person's sticks in rate mode as the race command (the ``human`` controller type).

    rates.py       Betaflight "BETAFLIGHT" rate curves (RC rate, super rate, expo) and the throttle curve
    profile.py     a pilot's YAML profile: axis mapping, calibration, deadband, rates, throttle curve
    sticks.py      the stick-source protocol, StickLostError, scripted replay and recording (CSV / NPZ)
    joystick.py    a pygame joystick source (a gamepad, or an RC transmitter in USB-joystick mode)
    view.py        the pilot's view: a projected 3-D wireframe (chase or first-person) in a pygame window
    controller.py  HumanPilot (controllers.base.Controller) and the type's factory

Torch-free except controller.py, so specs validate the ``human`` type's params without torch.
"""
