"""A planned trajectory (the reference of the MPCs and of the RL tracking reward), and its file.

File layout (``<cache_dir>/<hash>.npz``, numpy ``savez``; M samples = shooting nodes, not
uniform in time):

    t_s                     [M]      time since the race start
    p_world_m               [M, 3]
    v_world_mps             [M, 3]
    q_world_from_body_xyzw  [M, 4]
    omega_body_radps        [M, 3]
    motor_thrust_n          [M, 4]   rotor thrust produced (model state)
    command                 [M, 4]   collective m/s^2, body rates rad/s; command[k] is held over
                                     [t_k, t_k+1) (the last row repeats the one before)
    gate_node               [K]      node index at each gate passage, in order (first lap, then lap)
    lap_start_index         []       node where the periodic lap begins (= the first lap's last gate);
                                     M - 1 is the same state one lap later. -1 when not periodic.
    meta_json               []       track, drone, config, solver statistics, cache key

``t_s``, ``p_world_m`` and ``v_world_mps`` are what ``controllers.rl.rewards.load_reference`` reads.
Beyond the last sample the reference repeats its periodic lap.
"""

from __future__ import annotations

import functools
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sim.errors import BadInputError

ARRAYS = ("t_s", "p_world_m", "v_world_mps", "q_world_from_body_xyzw", "omega_body_radps", "motor_thrust_n", "command")


@dataclass(frozen=True)
class Reference:
    t_s: np.ndarray
    p_world_m: np.ndarray
    v_world_mps: np.ndarray
    q_world_from_body_xyzw: np.ndarray
    omega_body_radps: np.ndarray
    motor_thrust_n: np.ndarray
    command: np.ndarray
    gate_node: np.ndarray
    lap_start_index: int
    meta: dict[str, Any] = field(default_factory=dict)

    # -- views -------------------------------------------------------------------------------------

    @functools.cached_property
    def x(self) -> np.ndarray:
        """[M, 17] model states (p, v, q, omega, rotor thrust); made once (the MPCs sample every step), read-only."""
        x = np.concatenate(
            (self.p_world_m, self.v_world_mps, self.q_world_from_body_xyzw, self.omega_body_radps, self.motor_thrust_n), 1
        )
        x.flags.writeable = False
        return x

    @property
    def periodic(self) -> bool:
        return self.lap_start_index >= 0

    @property
    def first_lap_time_s(self) -> float:
        """Race start to the first passage of the last gate (the race's first timed lap)."""
        num_gates = int(self.meta.get("num_gates", len(self.gate_node)))
        return float(self.t_s[self.gate_node[num_gates - 1]])

    @property
    def lap_time_s(self) -> float:
        """Duration of the periodic lap (last gate to last gate); the first lap's when not periodic."""
        if not self.periodic:
            return self.first_lap_time_s
        return float(self.t_s[-1] - self.t_s[self.lap_start_index])

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def wrap_time(self, t_s: np.ndarray | float) -> np.ndarray:
        """Times mapped into [0, t_end]: beyond the end the periodic lap repeats (held when not periodic)."""
        t = np.asarray(t_s, dtype=np.float64)
        if not self.periodic:
            return np.clip(t, 0.0, self.duration_s)
        t0 = float(self.t_s[self.lap_start_index])
        lap = self.lap_time_s
        late = t > self.duration_s
        return np.where(late, t0 + np.mod(t - t0, lap), np.clip(t, 0.0, None))

    def sample(self, t_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """States [..., 17] (linear interpolation, quaternions renormalised) and commands [..., 4]
        (zero-order hold) at times ``t_s``."""
        t = self.wrap_time(t_s)
        flat = np.atleast_1d(t).ravel()
        idx = np.clip(np.searchsorted(self.t_s, flat, side="right") - 1, 0, len(self.t_s) - 2)
        t0, t1 = self.t_s[idx], self.t_s[idx + 1]
        a = np.clip((flat - t0) / np.maximum(t1 - t0, 1e-12), 0.0, 1.0)[:, None]
        x = self.x
        xs = x[idx] * (1 - a) + x[idx + 1] * a
        q = xs[:, 6:10]
        xs[:, 6:10] = q / np.linalg.norm(q, axis=1, keepdims=True)
        us = self.command[np.where(a[:, 0] >= 1.0, idx + 1, idx)]
        shape = np.shape(t)
        return xs.reshape(*shape, 17), us.reshape(*shape, 4)

    def laps_path(self, laps: int, samples_per_m: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
        """The path flown over ``laps`` laps (first lap, then periodic ones), resampled uniformly in arc
        length: (s_m [S], p_world_m [S, 3])."""
        end = self.first_lap_time_s if laps <= 1 or not self.periodic else self.first_lap_time_s + (laps - 1) * self.lap_time_s
        dense_t = np.linspace(0.0, end, max(int(end / 0.002), 10))
        x, _ = self.sample(dense_t)
        p = x[:, 0:3]
        # sample() wraps t beyond the end; for t inside the lap range it is continuous
        ds = np.linalg.norm(np.diff(p, axis=0), axis=1)
        s = np.concatenate(([0.0], np.cumsum(ds)))
        grid = np.linspace(0.0, s[-1], max(int(s[-1] * samples_per_m), 10))
        return grid, np.column_stack([np.interp(grid, s, p[:, i]) for i in range(3)])

    # -- file --------------------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write atomically (temporary file in the same folder, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz")
        os.close(fd)
        try:
            np.savez(
                tmp, **{name: getattr(self, name) for name in ARRAYS}, gate_node=self.gate_node,
                lap_start_index=np.int64(self.lap_start_index), meta_json=np.array(json.dumps(self.meta)),
            )
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return path

    @staticmethod
    def load(path: str | Path) -> Reference:
        path = Path(path)
        if not path.is_file():
            raise BadInputError("reference file not found", where=str(path))
        with np.load(path, allow_pickle=False) as data:
            missing = [name for name in (*ARRAYS, "gate_node", "lap_start_index", "meta_json") if name not in data]
            if missing:
                raise BadInputError(f"reference file lacks arrays {missing}", where=str(path))
            arrays = {name: np.array(data[name], dtype=np.float64) for name in ARRAYS}
            return Reference(**arrays, gate_node=np.array(data["gate_node"], dtype=np.int64),
                             lap_start_index=int(data["lap_start_index"]), meta=json.loads(str(data["meta_json"])))
