"""Initial states of episodes: race start, hover near path-segment midpoints, gate-pass buffer,
states of a planned reference."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from sim.config import InitialStateConfig, Range
from sim.errors import BadInputError
from sim.quadrotor import QuadParams, QuadState, hover_state
from sim.randomization import uniform
from sim.track import TrackGeometry

MIDPOINT, HOVER = Range(low=0.5, high=0.5), Range(low=0.0, high=0.0)
FLAT_STATE_DIM = 17  # p, v, q, omega, motor thrust


class StartStates(NamedTuple):
    state: QuadState
    next_gate: Tensor  # [N] long
    from_race_start: Tensor  # [N] bool: lap times count from t = 0


def race_start(
    track: TrackGeometry, params: QuadParams, *, noise_m: float, history: int, generator: torch.Generator
) -> StartStates:
    """Hover at the race start, with Gaussian position noise of ``noise_m`` per axis."""
    n = params.num_envs
    dtype, device = params.mass_kg.dtype, params.mass_kg.device
    position = track.start_position_m.expand(n, 3).clone()
    if noise_m > 0:
        position = position + noise_m * torch.randn(n, 3, generator=generator, dtype=dtype, device=device)
    yaw = torch.full((n,), track.start_yaw_rad, dtype=dtype, device=device)
    state = hover_state(params, position, yaw, history=history)
    return StartStates(state, torch.zeros(n, dtype=torch.long, device=device), torch.ones(n, dtype=torch.bool, device=device))


def segment_hover(
    track: TrackGeometry,
    params: QuadParams,
    *,
    noise_m: float,
    history: int,
    generator: torch.Generator,
    fraction: Range = MIDPOINT,
    speed_mps: Range = HOVER,
) -> StartStates:
    """Level near a point of a random segment (``fraction`` of the way to its gate, the middle by
    default), facing the gate at its end (the next gate), hovering or moving towards it at ``speed_mps``."""
    n = params.num_envs
    dtype, device = params.mass_kg.dtype, params.mass_kg.device
    g = track.num_gates
    # segment k ends at gate k % g; segment 0 begins at the race start, segment k > 0 at gate k - 1
    segment = torch.randint(0, g + 1, (n,), generator=generator, device=device)
    target = segment % g
    begin = torch.where(
        (segment == 0)[:, None], track.start_position_m.expand(n, 3), track.center_world_m[(segment - 1) % g]
    )
    end = track.center_world_m[target]
    noise = noise_m * (2 * torch.rand(n, 3, generator=generator, dtype=dtype, device=device) - 1)
    where = uniform(fraction, n, params.mass_kg, generator)[:, None]
    position = begin + where * (end - begin) + noise
    position = torch.maximum(torch.minimum(position, track.arena_max_m - 0.5), track.arena_min_m + 0.5)
    heading = end - position
    yaw = torch.atan2(heading[:, 1], heading[:, 0])
    velocity = None
    if speed_mps.high > 0:
        speed = uniform(speed_mps, n, params.mass_kg, generator)[:, None]
        velocity = speed * heading / heading.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    state = hover_state(params, position, yaw, history=history, velocity_mps=velocity)
    return StartStates(state, target, torch.zeros(n, dtype=torch.bool, device=device))


class GatePassBuffer:
    """A ring buffer of states recorded right after successful gate passages."""

    def __init__(self, capacity: int, *, dtype: torch.dtype, device: torch.device | str) -> None:
        self.capacity = capacity
        self.states = torch.zeros(capacity, FLAT_STATE_DIM, dtype=dtype, device=device)
        self.next_gate = torch.zeros(capacity, dtype=torch.long, device=device)
        self.size = 0
        self._cursor = 0

    def add(self, state: QuadState, next_gate: Tensor, mask: Tensor) -> None:
        rows = torch.cat(state[:5], -1)[mask]
        gates = next_gate[mask]
        for start in range(0, rows.shape[0], self.capacity):
            chunk, chunk_gates = rows[start : start + self.capacity], gates[start : start + self.capacity]
            index = (self._cursor + torch.arange(chunk.shape[0], device=rows.device)) % self.capacity
            self.states[index] = chunk
            self.next_gate[index] = chunk_gates
            self._cursor = int((self._cursor + chunk.shape[0]) % self.capacity)
            self.size = min(self.capacity, self.size + chunk.shape[0])

    def state(self) -> dict[str, object]:
        """Contents and position of the ring (for checkpoints)."""
        return {"states": self.states.clone(), "next_gate": self.next_gate.clone(), "size": self.size,
                "cursor": self._cursor}

    def load_state(self, state: dict[str, object]) -> None:
        self.states.copy_(state["states"])
        self.next_gate.copy_(state["next_gate"])
        self.size, self._cursor = int(state["size"]), int(state["cursor"])

    def sample(self, params: QuadParams, *, history: int, generator: torch.Generator) -> StartStates:
        n = params.num_envs
        index = torch.randint(0, self.size, (n,), generator=generator, device=self.states.device)
        x = self.states[index]
        thrust = x[:, 13:17]
        collective = thrust.sum(-1) / (params.thrust_scale * params.model_mass_kg)
        command = torch.cat((collective[:, None], x[:, 10:13]), -1)
        state = QuadState(
            x[:, 0:3], x[:, 3:6], x[:, 6:10], x[:, 10:13], thrust, command[:, None, :].expand(n, history, 4).clone()
        )
        return StartStates(state, self.next_gate[index], torch.zeros(n, dtype=torch.bool, device=x.device))


class ReferenceStarts:
    """States of a planned reference (controllers/oc/reference.py's file), each with the gate it flies to next."""

    ARRAYS = ("p_world_m", "v_world_mps", "q_world_from_body_xyzw", "omega_body_radps", "motor_thrust_n", "command",
              "gate_node")

    def __init__(self, states: Tensor, commands: Tensor, next_gate: Tensor, *, noise_m: float = 0.0,
                 velocity_noise_mps: float = 0.0) -> None:
        self.states, self.commands, self.next_gate = states, commands, next_gate  # [M, 17], [M, 4], [M]
        self.noise_m, self.velocity_noise_mps = noise_m, velocity_noise_mps

    @classmethod
    def from_file(cls, path: str | Path, track: TrackGeometry, *, dtype: torch.dtype, device: torch.device | str,
                  noise_m: float = 0.0, velocity_noise_mps: float = 0.0) -> ReferenceStarts:
        """The nodes of the reference at ``path`` before its last gate passage; the file must fly ``track``'s gates."""
        path = Path(path)
        if not path.is_file():
            raise BadInputError(f"reference of the reference starts not found: {path}", where="initial_state.reference")
        try:
            with np.load(path) as data:
                missing = [name for name in cls.ARRAYS if name not in data]
                arrays = {name: np.asarray(data[name]) for name in cls.ARRAYS if name in data}
        except (OSError, ValueError) as exc:
            raise BadInputError(f"reference of the reference starts is not an .npz file: {exc}", where=str(path)) from exc
        if missing:
            raise BadInputError(f"reference of the reference starts lacks arrays {missing}", where=str(path))
        gate_node, g = arrays["gate_node"].astype(np.int64), track.num_gates
        centers = track.center_world_m.double().cpu().numpy()
        if gate_node.size < g:
            raise BadInputError(f"reference passes {gate_node.size} gates, the track has {g}", where=str(path))
        # each gate passage of the plan must lie inside that gate's opening (the plan of this track)
        off_m = np.linalg.norm(arrays["p_world_m"][gate_node] - centers[np.arange(gate_node.size) % g], axis=1)
        worst = int(np.argmax(off_m))
        if off_m[worst] > 1.5:
            raise BadInputError(f"reference does not fly this track: its passage of gate {worst % g + 1} is "
                                f"{off_m[worst]:.2f} m from the gate's centre", where=str(path))
        nodes = np.arange(int(gate_node[-1]))  # past the last passage the plan flies to no gate of its own
        # the gate each node flies to: the first passage after it
        after = np.searchsorted(gate_node, nodes, side="right")
        states = np.concatenate([arrays[name][nodes] for name in cls.ARRAYS[:5]], 1)

        def t(values: np.ndarray, kind: torch.dtype = dtype) -> Tensor:
            return torch.as_tensor(values, dtype=kind, device=device)

        return cls(t(states), t(arrays["command"][nodes]), t(after % g, torch.long), noise_m=noise_m,
                   velocity_noise_mps=velocity_noise_mps)

    def sample(self, params: QuadParams, *, history: int, generator: torch.Generator) -> StartStates:
        """One node per env, drawn uniformly, with uniform position and velocity noise; the delay line
        holds the plan's command at the node (its collective as the env's thrust scale needs it)."""
        n, device = params.num_envs, self.states.device
        index = torch.randint(0, self.states.shape[0], (n,), generator=generator, device=device)
        x, command = self.states[index], self.commands[index].clone()

        def noise(half_width: float) -> Tensor:
            return half_width * (2 * torch.rand(n, 3, generator=generator, dtype=x.dtype, device=device) - 1)

        command[:, 0] = command[:, 0] / params.thrust_scale
        state = QuadState(x[:, 0:3] + noise(self.noise_m), x[:, 3:6] + noise(self.velocity_noise_mps), x[:, 6:10],
                          x[:, 10:13], x[:, 13:17].clone(), command[:, None, :].expand(n, history, 4).clone())
        return StartStates(state, self.next_gate[index], torch.zeros(n, dtype=torch.bool, device=device))


def sample_starts(
    config: InitialStateConfig,
    track: TrackGeometry,
    params: QuadParams,
    buffer: GatePassBuffer | None,
    *,
    history: int,
    generator: torch.Generator,
    extend_state: Callable[[QuadState, object], object] | None = None,
    reference: ReferenceStarts | None = None,
) -> StartStates:
    """A start for every env, drawn from the configured mix of start kinds.

    ``extend_state(quad_state, params)`` (a model's, :attr:`sim.models.DynamicsModel.extend_state`)
    turns the starts, drawn as QuadStates, into the model's states.
    """
    starts = _sample_quad_starts(config, track, params, buffer, history=history, generator=generator, reference=reference)
    if extend_state is None:
        return starts
    return starts._replace(state=extend_state(starts.state, params))


def _sample_quad_starts(
    config: InitialStateConfig,
    track: TrackGeometry,
    params: QuadParams,
    buffer: GatePassBuffer | None,
    *,
    history: int,
    generator: torch.Generator,
    reference: ReferenceStarts | None = None,
) -> StartStates:
    use_buffer = buffer is not None and buffer.size >= config.buffer_min_size and config.buffer_weight > 0
    weights = [config.race_start_weight, config.segment_weight, config.buffer_weight if use_buffer else 0.0,
               config.reference_weight if reference is not None else 0.0]
    kinds = [w > 0 for w in weights]
    starts = race_start(track, params, noise_m=config.race_start_noise_m, history=history, generator=generator)
    if sum(kinds) == 1 and kinds[0]:
        return starts
    n = params.num_envs
    total = sum(weights)
    u = torch.rand(n, generator=generator, dtype=torch.float64, device=params.mass_kg.device) * total
    choice = sum((u >= sum(weights[: k + 1])).long() for k in range(len(weights) - 1))
    if kinds[1]:
        seg = segment_hover(track, params, noise_m=config.segment_noise_m, history=history, generator=generator,
                            fraction=config.segment_fraction, speed_mps=config.segment_speed_mps)
        starts = _select(starts, seg, choice == 1)
    if kinds[2] and buffer is not None:
        buf = buffer.sample(params, history=history, generator=generator)
        starts = _select(starts, buf, choice == 2)
    if kinds[3] and reference is not None:
        starts = _select(starts, reference.sample(params, history=history, generator=generator), choice == 3)
    return starts


def _select(a: StartStates, b: StartStates, mask: Tensor) -> StartStates:
    return StartStates(a.state.where(mask, b.state), torch.where(mask, b.next_gate, a.next_gate), torch.where(mask, b.from_race_start, a.from_race_start))

