"""Domain randomisation as ``params -> params``: per-env uniform samples from configured ranges."""

from __future__ import annotations

import torch
from torch import Tensor

from sim.config import SCALED_PARAMS, VALUE_PARAMS, RandomizationConfig, Range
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
    for key, fields in SCALED_PARAMS.items():  # model parameters (realistic), one factor per env and key
        value = getattr(config, key)
        if value is None:
            continue
        _check_fields(params, key, fields)
        scale = uniform(value, n, nominal.mass_kg, generator)
        params = params._replace(**{
            f: getattr(nominal, f) * scale.view(-1, *([1] * (getattr(nominal, f).dim() - 1))) for f in fields
        })
    for key, field in VALUE_PARAMS.items():
        value = getattr(config, key)
        if value is not None:
            _check_fields(params, key, (field,))
            params = params._replace(**{field: uniform(value, n, getattr(nominal, field), generator)})
    return params


def _check_fields(params: object, key: str, fields: tuple[str, ...]) -> None:
    missing = [f for f in fields if f not in type(params)._fields]
    if missing:
        raise ValueError(f"randomize.{key} does not apply to {type(params).__name__} (it has no {missing[0]})")
