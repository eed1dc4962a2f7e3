"""A trained policy as a :class:`controllers.base.Controller` (what evaluations and flights fly)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from controllers.base import ControllerInput
from controllers.rl import checkpoint as ckpt
from sim.config import ObservationConfig


class RLController:
    """Deterministic actions ``tanh(loc)`` of a trained policy; stateless between steps.

    ``observation`` is what the policy was trained to see: envs flown by this controller must be
    built with the same observation config (:meth:`from_checkpoint` returns it).
    """

    def __init__(self, policy: nn.Module, observation: ObservationConfig, *, name: str = "rl") -> None:
        self.policy = policy.eval()
        self.observation = observation
        self.name = name

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, name: str = "rl") -> RLController:
        model, config = ckpt.load_policy(path)
        return cls(model.deterministic(), config.env.observation, name=name)

    def reset(self, mask: Tensor | None = None) -> None:
        return None

    @torch.no_grad()
    def act(self, inputs: ControllerInput) -> Tensor:
        return self.policy(inputs.observation)
