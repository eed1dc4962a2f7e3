"""The ``mpc`` and ``mpcc`` controller types (controllers.registry): plan, then track or contour.

    - {name: tt, type: mpc, params: {horizon_nodes: 20, planner: {thrust_fraction: 0.9}}}
    - {name: cc, type: mpcc, params: {rho_progress_per_mps: 8.0}}

Building one for an env plans the env's track and drone (``controllers.oc.planner.plan_cached``,
cached under the storage root's ``references/`` by a hash of its inputs, so the first task of an
experiment plans and the others reuse the file), then builds the MPC on that reference with the
env's control period and delay. The registry's plan-ahead step (:func:`plan_reference`) plans
once per job, before its tasks, so parallel tasks find the reference cached (and the planner's
file lock makes concurrent planners of one reference wait for the first). Per step the controller
reports its solve time, iterations and tracking (mpc) or contouring and lag errors (mpcc) as the
signals of :mod:`sim.signals`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from torch import Tensor

from controllers.base import ControllerInput
from controllers.oc.config import MPCCConfig, MPCConfig, PlannerConfig
from controllers.registry import ControllerRequest, PreparedController

DEFAULT_REFERENCES_DIR = Path("runs") / "references"
# controller diagnostics -> signal names (sim.signals)
_SIGNALS = {"solve_ms": "solve_time_ms", "iterations": "solver_iterations", "tracking_error_m": "tracking_error_m",
            "contouring_error_m": "contouring_error_m", "lag_error_m": "lag_error_m"}
MPC_SIGNALS = ("solve_time_ms", "solver_iterations", "tracking_error_m")
MPCC_SIGNALS = ("solve_time_ms", "solver_iterations", "contouring_error_m", "lag_error_m")


class TrackingParams(MPCConfig):
    """``type: mpc`` params: the tracking MPC's and, under ``planner``, the planner's."""

    planner: PlannerConfig = PlannerConfig()


class ContouringParams(MPCCConfig):
    """``type: mpcc`` params: the contouring MPC's and, under ``planner``, the planner's."""

    planner: PlannerConfig = PlannerConfig()


class _Reporting:
    """An MPC whose per-step diagnostics carry the platform's signal names."""

    uses_motor_state = True  # its model's rotor thrusts (controllers.base)

    def __init__(self, inner: Any, name: str) -> None:  # noqa: ANN401 - a TrackingMPC or ContouringMPC
        self.inner, self.name = inner, name

    def reset(self, mask: Tensor | None = None) -> None:
        self.inner.reset(mask)

    def act(self, inputs: ControllerInput) -> Tensor:
        return self.inner.act(inputs)

    @property
    def diagnostics(self) -> dict[str, np.ndarray]:
        raw = getattr(self.inner, "diagnostics", {}) or {}
        return {_SIGNALS[k]: np.asarray(v, dtype=np.float64) for k, v in raw.items() if k in _SIGNALS}


def _prepare(request: ControllerRequest, controller_class: type, config_class: type) -> PreparedController:
    params = request.params
    mpc_config = config_class.model_validate(params.model_dump(exclude={"planner"}))
    cache = Path(request.references_dir) if request.references_dir else DEFAULT_REFERENCES_DIR

    def build(env) -> _Reporting:  # noqa: ANN001 - a sim.env.RacingEnv
        from controllers.oc.planner import plan_for_env

        reference = plan_for_env(env, cache, params.planner)
        physics = env.config.physics
        inner = controller_class(env.track, env.drone, reference, mpc_config, control_dt_s=env.control_dt_s,
                                 delay_s=physics.delay_s, substeps=physics.substeps)
        return _Reporting(inner, request.name)

    return PreparedController(build=build)


def plan_reference(request: ControllerRequest, env_config: Any, *, meta: dict[str, Any] | None = None) -> dict[str, Any]:  # noqa: ANN401
    """The plan-ahead step of ``mpc`` and ``mpcc`` (controllers.registry): plan (or find cached) the
    reference of the env config's track and drone with the entry's planner params, once per job
    before its tasks build controllers; ``meta`` is stored with a new plan (the code version)."""
    from controllers.oc.planner import plan_for_env

    cache = Path(request.references_dir) if request.references_dir else DEFAULT_REFERENCES_DIR
    reference = plan_for_env(env_config, cache, request.params.planner, meta=meta)
    return {"path": reference.meta["cache_path"], "cache_hit": reference.meta["cache_hit"],
            "track": reference.meta.get("track"), "drone": reference.meta.get("drone"),
            "first_lap_s": reference.first_lap_time_s, "lap_s": reference.lap_time_s if reference.periodic else None}


def prepare_mpc(request: ControllerRequest) -> PreparedController:
    from controllers.oc.mpc import TrackingMPC

    return _prepare(request, TrackingMPC, MPCConfig)


def prepare_mpcc(request: ControllerRequest) -> PreparedController:
    from controllers.oc.mpc import ContouringMPC

    return _prepare(request, ContouringMPC, MPCCConfig)
