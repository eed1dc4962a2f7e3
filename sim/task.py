"""The racing task as pure batched functions: gate crossings, collisions, observation, actions.

Gate passage is a segment-plane test: the straight segment flown in one control step (0.3 m at
30 m/s) is intersected with every gate plane, so no speed skips a gate. The drone is a sphere of
``collision_radius_m``: a crossing whose point lies at least that far inside the opening is a
pass (if the gate is the next one and the crossing goes the passing direction); a crossing that
touches the frame (from the opening's edge minus the radius to the frame's outer edge plus the
radius) is a crash, whatever the gate and direction.
"""

from __future__ import annotations

from enum import IntEnum
from typing import NamedTuple

import torch
from torch import Tensor

from sim.quadrotor import QuadParams, QuadState, rotation_matrix
from sim.track import TrackGeometry

STUDY_OBSERVATION_DIM = 36


class CrashReason(IntEnum):
    """Why an episode terminated without finishing (0 = no crash)."""

    NONE = 0
    GATE_FRAME = 1
    GROUND = 2
    ARENA_BOUNDS = 3
    DIVERGED = 4

    @property
    def label(self) -> str:
        return self.name.lower()


class Crossings(NamedTuple):
    """Gate-plane crossings of one control step, [N, G] each."""

    crossed: Tensor  # the segment crossed the gate's plane (either direction)
    forward: Tensor  # ... in the passing direction
    fraction: Tensor  # where along the segment, in [0, 1]
    margin_m: Tensor  # distance of the crossing point inside the opening's edge (negative outside)
    on_frame: Tensor  # the crossing touches the frame


def _gate_from_world(world_from_gate: Tensor, rel: Tensor) -> Tensor:
    """[N, G, 3] world vectors -> each gate's frame (world_from_gate [G, 3, 3] transposed).

    Written as three broadcast products rather than an einsum: under torch.compile an einsum
    becomes a separate batched 3x3 GEMM (MKL's small-matrix path, ~15 % of a compiled race step of
    4,096 envs), while products fuse into the step's loop over the envs.
    """
    return (world_from_gate[None, :, 0, :] * rel[..., 0, None] + world_from_gate[None, :, 1, :] * rel[..., 1, None]
            + world_from_gate[None, :, 2, :] * rel[..., 2, None])


def gate_crossings(track: TrackGeometry, p0_world: Tensor, p1_world: Tensor, radius_m: float) -> Crossings:
    """Intersect the segments p0 -> p1 ([N, 3]) with every gate plane."""
    rel0 = p0_world[:, None, :] - track.center_world_m[None]  # [N, G, 3]
    rel1 = p1_world[:, None, :] - track.center_world_m[None]
    gate0 = _gate_from_world(track.world_from_gate, rel0)
    gate1 = _gate_from_world(track.world_from_gate, rel1)
    x0, x1 = gate0[..., 0], gate1[..., 0]
    forward = (x0 < 0) & (x1 >= 0)
    backward = (x0 >= 0) & (x1 < 0)
    crossed = forward | backward
    denom = torch.where(crossed, x0 - x1, torch.ones_like(x0))
    fraction = (x0 / denom).clamp(0.0, 1.0)
    point = gate0 + fraction[..., None] * (gate1 - gate0)
    extent = torch.maximum(point[..., 1].abs(), point[..., 2].abs())
    margin = track.opening_half_m - extent
    on_frame = crossed & (margin < radius_m) & (extent < track.frame_outer_half_m + radius_m)
    return Crossings(crossed, forward, fraction, margin, on_frame)


def outside_arena(track: TrackGeometry, p_world: Tensor) -> Tensor:
    """[N] bool: beyond a wall or the ceiling of the arena box (the floor is checked apart)."""
    return ((p_world < track.arena_min_m) | (p_world > track.arena_max_m))[:, :2].any(-1) | (
        p_world[:, 2] > track.arena_max_m[2]
    )


def observe(
    track: TrackGeometry,
    state: QuadState,
    next_gate: Tensor,
    *,
    extras: tuple[str, ...] = (),
    last_action: Tensor | None = None,
    frame: str = "world",
) -> Tensor:
    """The study's observation [N, 36 (+ extras)].

    World velocity (3), world_from_body rotation matrix row-major (9), the four corners of the
    next gate relative to the drone (12), the corners of the gate after next relative to the
    corresponding corners of the next gate (12); then the requested extras. With ``frame="gate"``
    the vectors and the rotation are expressed in the next gate's frame instead of the world's.
    """
    n = next_gate.shape[0]
    after = (next_gate + 1) % track.num_gates
    corners_next = track.corners_world_m[next_gate]  # [N, 4, 3]
    corners_after = track.corners_world_m[after]
    velocity = state.v_world_mps
    rotation = rotation_matrix(state.q_world_from_body_xyzw)
    to_next = corners_next - state.p_world_m[:, None, :]
    next_to_after = corners_after - corners_next
    if frame == "gate":
        world_from_gate = track.world_from_gate[next_gate]  # [N, 3, 3]; its transpose maps world to gate
        velocity = torch.einsum("nji,nj->ni", world_from_gate, velocity)
        rotation = torch.einsum("nji,njk->nik", world_from_gate, rotation)
        to_next = torch.einsum("nji,ncj->nci", world_from_gate, to_next)
        next_to_after = torch.einsum("nji,ncj->nci", world_from_gate, next_to_after)
    elif frame != "world":
        raise ValueError(f"unknown observation frame {frame!r}")
    parts = [velocity, rotation.reshape(n, 9), to_next.reshape(n, 12), next_to_after.reshape(n, 12)]
    for extra in extras:
        if extra == "body_rates":
            parts.append(state.omega_body_radps)
        elif extra == "last_action":
            parts.append(last_action if last_action is not None else torch.zeros(n, 4, dtype=state.p_world_m.dtype))
        elif extra == "gate_frame":  # gate_from_world (p - centre) and gate_from_world v
            world_from_gate = track.world_from_gate[next_gate]  # [N, 3, 3]
            rel = state.p_world_m - track.center_world_m[next_gate]
            parts.append(torch.einsum("nji,nj->ni", world_from_gate, rel))
            parts.append(torch.einsum("nji,nj->ni", world_from_gate, state.v_world_mps))
        else:
            raise ValueError(f"unknown observation extra {extra!r}")
    return torch.cat(parts, -1)


def observation_dim(extras: tuple[str, ...] = ()) -> int:
    return STUDY_OBSERVATION_DIM + sum({"body_rates": 3, "last_action": 4, "gate_frame": 6}[extra] for extra in extras)


def action_to_command(params: QuadParams, action: Tensor) -> Tensor:
    """Map actions in [-1, 1]^4 to [collective in [0, max] m/s^2, body rates within the limits]."""
    collective = (action[:, :1] + 1) * 0.5 * params.collective_max_mps2[:, None]
    return torch.cat((collective, action[:, 1:] * params.rate_limit_radps), -1)


def command_to_action(params: QuadParams, command: Tensor) -> Tensor:
    """Inverse of :func:`action_to_command` (clipped to [-1, 1]); for scripted controllers."""
    collective = command[:, :1] / params.collective_max_mps2[:, None] * 2 - 1
    return torch.cat((collective, command[:, 1:] / params.rate_limit_radps), -1).clamp(-1.0, 1.0)
