"""The one Controller protocol: what every pilot (policy, MPC, scripted baseline) implements."""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

from torch import Tensor

from sim.quadrotor import QuadState


class ControllerInput(NamedTuple):
    """What a controller may look at in one control step, batched over N envs."""

    observation: Tensor  # [N, D] the task's observation (what a policy sees)
    state: QuadState  # full state estimate (what model-based controllers use)
    next_gate: Tensor  # [N] index of the gate to pass next
    t_s: Tensor  # [N] time since the episode began


@runtime_checkable
class Controller(Protocol):
    """Maps a batch of inputs to actions in [-1, 1]^4 (normalised collective thrust, body rates)."""

    name: str

    def reset(self, mask: Tensor | None = None) -> None:
        """Forget internal state for the envs in ``mask`` (all when None)."""

    def act(self, inputs: ControllerInput) -> Tensor:
        """Actions [N, 4] in [-1, 1]."""


# Optional: ``uses_motor_state = True`` says the controller reads ``state.motor_thrust_n`` (the MPCs'
# 17-state model). A flight measures no rotor thrusts, so its session estimates them for such a
# controller (workers.flight.observer, ~0.3 ms a cycle) and leaves them as they were for others.
#
# Optional: a controller whose type declares diagnostic signals (controllers.registry.ControllerType
# .signals, e.g. solve_time_ms, solver_iterations, tracking_error_m) exposes their values of the last
# ``act`` as ``diagnostics: dict[str, numpy [N] array]``; the evaluation and flight loops log them
# into the rollout's telemetry (NaN, NULL in the index, where it has none).
