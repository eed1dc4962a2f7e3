"""Betaflight's rate curves and throttle curve, as pure functions of the sticks (numpy, no torch).

Sticks are normalised: roll, pitch and yaw in [-1, 1] (after calibration and deadband), throttle in
[0, 1]. The rate curve is Betaflight's "BETAFLIGHT" rates type, ``applyBetaflightRates`` in
``src/main/fc/rc.c`` (Betaflight 4.x), with its parameters as the configurator shows them
(``rc_rate`` 1.00 is ``rcRates = 100``, ``super_rate`` 0.70 is ``rates = 70``, ``expo`` 0.00):

    x' = x |x|^3 expo + x (1 - expo)                     (expo acts on the stick first)
    rc = rc_rate + 14.54 (rc_rate - 2)  if rc_rate > 2   (RC_RATE_INCREMENTAL)
    rate_dps = 200 rc x' / clamp(1 - |x| super_rate, 0.01, 1)

``|x|`` in the super factor is the stick before expo, as in Betaflight. The result is then limited
to ``rate_limit_dps`` (Betaflight's ``rate_limit``, 1998 by default). The throttle curve is
Betaflight's ``thr_mid`` / ``thr_expo`` (``generateThrottleCurve``) evaluated exactly rather than
through its 12-point lookup table: with t = x - mid and y = 1 - mid above mid, mid below,

    out = mid + t (1 - expo + expo t^2 / y^2)

which is 0 at x = 0, mid at x = mid and 1 at x = 1, and the identity when expo is 0.
"""

from __future__ import annotations

import numpy as np

RC_RATE_INCREMENTAL = 14.54
"""Betaflight's stretch of RC rates above 2.0."""


def betaflight_rate_dps(stick: np.ndarray | float, rc_rate: float, super_rate: float, expo: float,
                        rate_limit_dps: float = 1998.0) -> np.ndarray:
    """The commanded body rate in deg/s of stick positions in [-1, 1] (same sign as the stick)."""
    x = np.clip(np.asarray(stick, dtype=np.float64), -1.0, 1.0)
    x_abs = np.abs(x)
    shaped = x * x_abs**3 * expo + x * (1.0 - expo) if expo else x
    rc = rc_rate + RC_RATE_INCREMENTAL * (rc_rate - 2.0) if rc_rate > 2.0 else rc_rate
    rate = 200.0 * rc * shaped
    if super_rate:
        rate = rate / np.clip(1.0 - x_abs * super_rate, 0.01, 1.0)
    return np.clip(rate, -rate_limit_dps, rate_limit_dps)


def inverse_betaflight_rate(rate_dps: np.ndarray | float, rc_rate: float, super_rate: float, expo: float,
                            rate_limit_dps: float = 1998.0, *, iterations: int = 60) -> np.ndarray:
    """The stick positions that command ``rate_dps`` (clipped to the curve's range at full stick).

    The curve is odd and strictly increasing in the stick (for rc_rate > 0, expo in [0, 1],
    super_rate in [0, 1)), so bisection on |x| finds it to float precision in 60 halvings."""
    target = np.asarray(rate_dps, dtype=np.float64)
    magnitude = np.abs(target)
    lo, hi = np.zeros_like(magnitude), np.ones_like(magnitude)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        below = betaflight_rate_dps(mid, rc_rate, super_rate, expo, rate_limit_dps) < magnitude
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return np.sign(target) * 0.5 * (lo + hi)


def throttle_curve(stick: np.ndarray | float, mid: float, expo: float) -> np.ndarray:
    """The throttle output in [0, 1] of a throttle stick in [0, 1] (Betaflight's thr_mid, thr_expo)."""
    x = np.clip(np.asarray(stick, dtype=np.float64), 0.0, 1.0)
    t = x - mid
    y = np.where(t > 0, 1.0 - mid, mid)
    y = np.where(y > 0, y, 1.0)  # mid at 0 or 1: that side of the curve is empty
    return np.clip(mid + t * (1.0 - expo + expo * (t * t) / (y * y)), 0.0, 1.0)


def inverse_throttle_curve(output: np.ndarray | float, mid: float, expo: float, *, iterations: int = 60) -> np.ndarray:
    """The throttle stick in [0, 1] that gives ``output`` (the curve is increasing for expo in [0, 1])."""
    target = np.clip(np.asarray(output, dtype=np.float64), 0.0, 1.0)
    lo, hi = np.zeros_like(target), np.ones_like(target)
    for _ in range(iterations):
        middle = 0.5 * (lo + hi)
        below = throttle_curve(middle, mid, expo) < target
        lo, hi = np.where(below, middle, lo), np.where(below, hi, middle)
    return 0.5 * (lo + hi)
