"""Linear schedules of training coefficients (the learning rate, the entropy bonus, the imitation term)."""

from __future__ import annotations


def linear_decay(start: float, final_fraction: float, steps: int, end_steps: int) -> float:
    """``start`` after 0 env steps, falling linearly to ``final_fraction x start`` at ``end_steps``
    and staying there."""
    frac = min(1.0, steps / end_steps)
    return start * (1.0 - (1.0 - final_fraction) * frac)
