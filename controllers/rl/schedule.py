"""Linear schedules of training coefficients (the learning rate, the entropy bonus, the imitation term)."""

from __future__ import annotations


def linear_decay(start: float, final_fraction: float, steps: int, end_steps: int, begin_steps: int = 0) -> float:
    """``start`` up to ``begin_steps`` env steps, falling linearly to ``final_fraction x start`` at
    ``end_steps`` and staying there."""
    if steps <= begin_steps:
        return start
    frac = min(1.0, (steps - begin_steps) / max(1, end_steps - begin_steps))
    return start * (1.0 - (1.0 - final_fraction) * frac)
