"""Batched quadrotor racing simulator: nominal dynamics, tracks, drones, the racing task, adapters.

Importing ``sim`` registers the gymnasium id ``DroneRacing-v0``:

    gymnasium.make("DroneRacing-v0", track="split_s", drone="race_4s")
    gymnasium.make_vec("DroneRacing-v0", num_envs=64, vectorization_mode="vector_entry_point")
"""

from __future__ import annotations

import gymnasium as _gym

from sim.config import RacingConfig
from sim.drone import DRONES, DroneSpec, load_drone
from sim.env import RacingEnv, StepResult
from sim.race import RaceState, StepInfo, race_step
from sim.errors import BadInputError, InvalidActionError, RacingError, UnknownNameError
from sim.models import MODELS
from sim.quadrotor import QuadParams, QuadState, make_params, step
from sim.task import CrashReason
from sim.track import TRACKS, TrackGeometry, TrackSpec, load_track

ENV_ID = "DroneRacing-v0"

if ENV_ID not in _gym.registry:
    _gym.register(
        ENV_ID,
        entry_point="sim.envs.gym_env:DroneRacingEnv",
        vector_entry_point="sim.envs.gym_vector:DroneRacingVectorEnv",
    )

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
