"""Domain randomisation as ``params -> params``: per-env uniform samples from configured ranges."""

from __future__ import annotations

import torch
from torch import Tensor

from sim.config import RandomizationConfig, Range
from sim.quadrotor import QuadParams


def uniform(value: Range, n: int, like: Tensor, generator: torch.Generator) -> Tensor:
    """[n] samples of U(value) in ``like``'s dtype; a point range draws nothing (the stream stays as it was)."""
    if value.low == value.high:
        return torch.full((n,), value.low, dtype=like.dtype, device=like.device)
    u = torch.rand(n, generator=generator, dtype=torch.float64, device=like.device)
    return (value.low + (value.high - value.low) * u).to(like.dtype)


def randomize(
    nominal: QuadParams, config: RandomizationConfig, generator: torch.Generator
) -> QuadParams:
    """New parameters for every env, sampled around ``nominal`` (which is not changed).

    thrust_scale ~ U(range); drag = nominal drag * U(range) (one factor for the three axes);
    mass = nominal mass * U(range) while the controller keeps the nominal mass; delay ~ U(range).
    """
    n = nominal.num_envs
    params = nominal
    if config.thrust_scale is not None:
        params = params._replace(thrust_scale=uniform(config.thrust_scale, n, nominal.thrust_scale, generator))
    if config.drag_scale is not None:
        scale = uniform(config.drag_scale, n, nominal.drag_coef_nspm, generator)
        params = params._replace(drag_coef_nspm=nominal.drag_coef_nspm * scale[:, None])
    if config.mass_scale is not None:
        params = params._replace(mass_kg=nominal.mass_kg * uniform(config.mass_scale, n, nominal.mass_kg, generator))
    if config.delay_s is not None:
        params = params._replace(delay_s=uniform(config.delay_s, n, nominal.delay_s, generator))
    return params
