"""Registry of dynamics models by name; each provides ``step(params, state, command, ...)``.

``nominal``: the rigid-body quadrotor of sim.quadrotor. The realistic model (BEM rotors, battery)
registers here when it exists.
"""

from __future__ import annotations

from sim import quadrotor
from sim.registry import NameRegistry

MODELS: NameRegistry = NameRegistry("model")
MODELS.register("nominal", quadrotor.step)
