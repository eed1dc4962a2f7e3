"""Batched quadrotor racing simulator: nominal dynamics, tracks, drones, the racing task, adapters.

Importing ``sim`` registers the gymnasium id ``DroneRacing-v0``:

    gymnasium.make("DroneRacing-v0", track="split_s", drone="race_4s")
    gymnasium.make_vec("DroneRacing-v0", num_envs=64, vectorization_mode="vector_entry_point")
"""

from __future__ import annotations

import importlib

import gymnasium as _gym

ENV_ID = "DroneRacing-v0"

if ENV_ID not in _gym.registry:
    _gym.register(
        ENV_ID,
        entry_point="sim.envs.gym_env:DroneRacingEnv",
        vector_entry_point="sim.envs.gym_vector:DroneRacingVectorEnv",
    )

# the names below are imported on first use: `import sim.errors` or `sim.track` need no torch
_EXPORTS = {
    "RacingConfig": "sim.config", "DRONES": "sim.drone", "DroneSpec": "sim.drone", "load_drone": "sim.drone",
    "RacingEnv": "sim.env", "StepResult": "sim.env", "RaceState": "sim.race", "StepInfo": "sim.race",
    "race_step": "sim.race", "BadInputError": "sim.errors", "InvalidActionError": "sim.errors",
    "RacingError": "sim.errors", "UnknownNameError": "sim.errors", "MODELS": "sim.models",
    "QuadParams": "sim.quadrotor", "QuadState": "sim.quadrotor", "make_params": "sim.quadrotor", "step": "sim.quadrotor",
    "CrashReason": "sim.task", "TRACKS": "sim.track", "TrackGeometry": "sim.track", "TrackSpec": "sim.track",
    "load_track": "sim.track",
}


def __getattr__(name: str) -> object:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'sim' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


__all__ = [
    "DRONES",
    "ENV_ID",
    "MODELS",
    "TRACKS",
    "BadInputError",
    "CrashReason",
    "DroneSpec",
    "InvalidActionError",
    "QuadParams",
    "QuadState",
    "RacingConfig",
    "RaceState",
    "RacingEnv",
    "RacingError",
    "StepInfo",
    "StepResult",
    "TrackGeometry",
    "TrackSpec",
    "UnknownNameError",
    "load_drone",
    "load_track",
    "make_params",
    "race_step",
    "step",
]
