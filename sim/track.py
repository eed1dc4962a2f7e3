"""Race tracks (``sim/tracks/*.yaml``): gates, race start and arena, and their batched geometry."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

if TYPE_CHECKING:  # torch is imported when a geometry is built, so track files load without it
    import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sim.registry import FileRegistry

Vec3 = tuple[float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class GateShape(_Strict):
    opening_m: Annotated[float, Field(gt=0)]
    """Side of the square opening."""
    frame_width_m: Annotated[float, Field(gt=0)]
    """Width of the frame around the opening; crossing the gate plane on the frame is a crash."""


class GateSpec(_Strict):
    name: str
    center_m: Vec3
    heading_deg: float
    """Yaw of the passing direction, world ENU, 0 = +x, 90 = +y."""


class StartSpec(_Strict):
    position_m: Vec3
    heading_deg: float = 0.0


class ArenaSpec(_Strict):
    min_m: Vec3
    max_m: Vec3

    @model_validator(mode="after")
    def _check_box(self) -> ArenaSpec:
        if any(lo >= hi for lo, hi in zip(self.min_m, self.max_m, strict=True)):
            raise ValueError("arena min_m must be below max_m on every axis")
        return self


class TrackSpec(_Strict):
    name: str
    description: str = ""
    gate: GateShape
    gates: list[GateSpec] = Field(min_length=2)
    start: StartSpec
    arena: ArenaSpec

    @model_validator(mode="after")
    def _check_inside(self) -> TrackSpec:
        def inside(point: Vec3) -> bool:
            return all(lo < value < hi for lo, value, hi in zip(self.arena.min_m, point, self.arena.max_m, strict=True))

        for index, gate in enumerate(self.gates):
            if not inside(gate.center_m):
                raise ValueError(f"gates[{index}] ({gate.name}) lies outside the arena")
        if not inside(self.start.position_m):
            raise ValueError("start.position_m lies outside the arena")
        names = [gate.name for gate in self.gates]
        if len(set(names)) != len(names):
            raise ValueError("gate names must be unique")
        return self

    def approach_angles_deg(self) -> list[float]:
        """Per gate, the angle between its passing direction and the straight line that reaches its
        centre from the gate before it (g1's from the last gate: the lap's closing leg).

        Above 90 degrees the line arrives from behind the gate: the study's gate-progress reward
        (progress towards the centre) then leads a policy to the back of the gate, and the way in
        is a detour that loses progress first. A policy trained on marv_like's first layout (g7 -> g1
        at 121 degrees) learnt to hover in front of g7 rather than pass it (BENCHMARKS.md). Stacked
        gates (a split-S, a power loop) sit at 90 degrees: the line is vertical.
        """
        return [approach_angle_deg(self.gates[index - 1].center_m, gate) for index, gate in enumerate(self.gates)]

    def start_approach_angle_deg(self) -> float:
        """The same angle for the race's first leg, from the start to g1."""
        return approach_angle_deg(self.start.position_m, self.gates[0])


def approach_angle_deg(from_m: Vec3, gate: GateSpec) -> float:
    """Angle between ``gate``'s passing direction and the straight line from ``from_m`` to its centre."""
    line = [c - f for c, f in zip(gate.center_m, from_m, strict=True)]
    norm = math.sqrt(sum(v * v for v in line))
    yaw = math.radians(gate.heading_deg)
    cos = (line[0] * math.cos(yaw) + line[1] * math.sin(yaw)) / norm if norm > 0 else 1.0
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


TRACKS: FileRegistry[TrackSpec] = FileRegistry("track", Path(__file__).parent / "tracks", TrackSpec)


def load_track(name_or_path: str | Path) -> TrackSpec:
    """A track by registered name (``split_s``) or by the path of a YAML file."""
    return TRACKS.load(name_or_path)


@dataclass(frozen=True)
class TrackGeometry:
    """A track as tensors, for the batched racing task (G gates)."""

    spec: TrackSpec
    center_world_m: torch.Tensor  # [G, 3]
    world_from_gate: torch.Tensor  # [G, 3, 3]: columns = passing direction, left, up
    corners_world_m: torch.Tensor  # [G, 4, 3]: top-left, top-right, bottom-right, bottom-left
    start_position_m: torch.Tensor  # [3]
    start_yaw_rad: float
    arena_min_m: torch.Tensor  # [3]
    arena_max_m: torch.Tensor  # [3]
    opening_half_m: float
    frame_outer_half_m: float

    @property
    def num_gates(self) -> int:
        return self.center_world_m.shape[0]

    @staticmethod
    def from_spec(spec: TrackSpec, *, device: torch.device | str = "cpu", dtype: torch.dtype | None = None) -> TrackGeometry:
        import torch

        dtype = dtype or torch.float32

        def t(values: object) -> torch.Tensor:
            return torch.tensor(values, device=device, dtype=dtype)

        yaw = [math.radians(gate.heading_deg) for gate in spec.gates]
        rotations = [
            [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]] for a in yaw
        ]
        center = t([gate.center_m for gate in spec.gates])
        world_from_gate = t(rotations)
        half = spec.gate.opening_m / 2
        # corners in the gate frame (x = passing direction, y = left, z = up)
        corners_gate = t([[0.0, half, half], [0.0, -half, half], [0.0, -half, -half], [0.0, half, -half]])
        corners = center[:, None, :] + torch.einsum("gij,cj->gci", world_from_gate, corners_gate)
        return TrackGeometry(
            spec=spec,
            center_world_m=center,
            world_from_gate=world_from_gate,
            corners_world_m=corners,
            start_position_m=t(spec.start.position_m),
            start_yaw_rad=math.radians(spec.start.heading_deg),
            arena_min_m=t(spec.arena.min_m),
            arena_max_m=t(spec.arena.max_m),
            opening_half_m=half,
            frame_outer_half_m=half + spec.gate.frame_width_m,
        )
