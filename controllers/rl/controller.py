"""A trained policy as a :class:`controllers.base.Controller` (what evaluations and flights fly)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from controllers.base import ControllerInput
from controllers.registry import ControllerRequest, PreparedController
from controllers.rl import checkpoint as ckpt
from sim.config import ObservationConfig, RacingConfig


class RLController:
    """Deterministic actions ``tanh(loc)`` of a trained policy; stateless between steps.

    ``observation`` and ``control_hz`` / ``substeps`` are what the policy was trained with: envs
    flown by this controller must be built with the same (:meth:`fly_config` applies them).
    """

    def __init__(self, policy: nn.Module, observation: ObservationConfig, *, name: str = "rl",
                 control_hz: float | None = None, substeps: int | None = None) -> None:
        self.policy = policy.eval()
        self.observation = observation
        self.control_hz = control_hz
        self.substeps = substeps
        self.name = name

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, name: str = "rl") -> RLController:
        model, config = ckpt.load_policy(path)
        physics = config.env.physics
        return cls(model.deterministic(), config.env.observation, name=name, control_hz=physics.control_hz,
                   substeps=physics.substeps)

    def fly_config(self, config: RacingConfig) -> RacingConfig:
        """``config`` with this policy's observation and command rate (the rest of the physics,
        the delay included, stays the caller's)."""
        physics = config.physics
        if self.control_hz is not None:
            physics = physics.model_copy(update={"control_hz": self.control_hz, "substeps": self.substeps or physics.substeps})
        return config.model_copy(update={"observation": self.observation, "physics": physics})

    def reset(self, mask: Tensor | None = None) -> None:
        return None

    @torch.no_grad()
    def act(self, inputs: ControllerInput) -> Tensor:
        return self.policy(inputs.observation)



def prepare(request: ControllerRequest) -> PreparedController:
    """The ``rl`` controller type's factory (controllers.registry): the checkpoint is loaded once."""
    controller = RLController.from_checkpoint(request.policy_path, name=request.name)
    return PreparedController(build=lambda env: controller, fly_config=controller.fly_config)
