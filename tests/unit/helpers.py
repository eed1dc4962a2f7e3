"""Small builders shared by the unit tests."""

from __future__ import annotations

import torch

from sim.drone import load_drone
from sim.quadrotor import QuadParams, QuadState, history_length, hover_state, make_params


def hover(n: int = 1, *, drone: str = "race_4s", delay_s: float = 0.0, dtype=torch.float64, z_m: float = 2.0,
          **overrides) -> tuple[QuadParams, QuadState]:
    params = make_params(load_drone(drone), n, delay_s=delay_s, dtype=dtype)
    if overrides:
        params = params._replace(**{k: torch.full_like(getattr(params, k), v) if isinstance(v, float) else v
                                    for k, v in overrides.items()})
    position = torch.zeros(n, 3, dtype=dtype)
    position[:, 2] = z_m
    state = hover_state(params, position, torch.zeros(n, dtype=dtype), history=history_length(max(delay_s, 0.04), 0.01))
    return params, state


def hover_command(params: QuadParams, state: QuadState) -> torch.Tensor:
    return state.command_history[:, 0].clone()
