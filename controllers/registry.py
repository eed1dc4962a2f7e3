"""The controller registry: every controller type, its typed config and its factory, by name.

    CONTROLLERS.register(ControllerType(name="mpc", config=MPCConfig, pilot_kind="mpc", prepare=prepare_mpc))
    # or by reference, imported when first used (the built-in types: specs validate without torch)
    ControllerType(name="mpc", config="controllers.oc.config:MPCConfig", prepare="controllers.oc.mpc:prepare", ...)

A spec's ``controllers:`` entry names a ``type`` (``baseline``, ``rl``, ``mpc``, ...) and gives that
type's ``params``; the platform validates the params against the type's config (the same
``file:line: field.path`` errors as every other key) before anything runs, and the worker builds
the controller through the type's ``prepare``:

    prepared = prepare_controller(type_name, name=..., params={...}, policy_path=...)
    env_config = prepared.fly_config(env_config)   # e.g. a policy's observation and command rate
    controller = prepared.build(env)               # a controllers.base.Controller for that env

Nothing outside this module chooses by type name. An unknown type lists the known ones.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import pydantic
from pydantic import BaseModel, ConfigDict

from sim.errors import BadInputError, UnknownNameError

if TYPE_CHECKING:  # torch-free at import: the spec validates controller entries without it
    from controllers.base import Controller
    from sim.config import RacingConfig

PilotKind = Literal["policy", "mpc", "scripted", "human"]


class NoParams(BaseModel):
    """The config of a type without parameters."""

    model_config = ConfigDict(extra="forbid", frozen=True)


@dataclass(frozen=True)
class ControllerRequest:
    """What a type's ``prepare`` gets: the controller's name in logs, its validated params and, for
    types that fly a trained policy, the checkpoint as a local file."""

    name: str
    params: BaseModel
    policy_path: str | None = None
    references_dir: str | None = None
    """Where planned reference trajectories are cached (``<storage root>/references``), for the
    types that track one; None: the type's own default."""


def _same(config: RacingConfig) -> RacingConfig:
    return config


def _resolve(reference: Any) -> Any:
    """``"package.module:attribute"`` imported, anything else as it is."""
    if not isinstance(reference, str):
        return reference
    module, _, attribute = reference.partition(":")
    return getattr(importlib.import_module(module), attribute)


@dataclass(frozen=True)
class PreparedController:
    """A controller ready to be built for an env: the env config it must fly, then the controller."""

    build: Callable[[Any], Controller]
    """``build(env)``: the controller for a ``sim.env.RacingEnv`` built with :attr:`fly_config`."""
    fly_config: Callable[[RacingConfig], RacingConfig] = _same


@dataclass(frozen=True)
class ControllerType:
    name: str
    """The ``type:`` of spec entries."""
    config: type[BaseModel] | str
    """The type's parameters (``params:`` in specs): a pydantic model with extra keys forbidden,
    or its ``"module:Class"`` reference."""
    pilot_kind: PilotKind
    """What the index records as pilot_kind for it."""
    prepare: Callable[[ControllerRequest], PreparedController] | str
    """The factory, or its ``"module:function"`` reference (imported when a controller is built)."""
    takes_policy: bool = False
    """Whether entries must give ``policy:`` (a trained checkpoint)."""
    description: str = ""
    signals: tuple[str, ...] = field(default=())
    """Per-step diagnostics it reports (names of sim.signals declarations), if any."""
    plan_ahead: Callable[..., dict[str, Any]] | str | None = None
    """Work done once per job and env before the job's tasks build controllers, or its
    ``"module:function"`` reference: ``plan_ahead(request, env_config, meta=...) -> dict`` (the
    mpc types plan their reference, so parallel tasks find it cached instead of each planning it).
    The dict describes what was made (JSON data; ``path``: a file under ``request.references_dir``)."""

    def config_model(self) -> type[BaseModel]:
        model = _resolve(self.config)
        if not (isinstance(model, type) and issubclass(model, BaseModel)) or model.model_config.get("extra") != "forbid":
            raise TypeError(f"controller type {self.name!r}: its config must be a pydantic model with extra='forbid'")
        return model

    def prepare_fn(self) -> Callable[[ControllerRequest], PreparedController]:
        return _resolve(self.prepare)

    def plan_ahead_fn(self) -> Callable[..., dict[str, Any]] | None:
        return None if self.plan_ahead is None else _resolve(self.plan_ahead)


class ControllerRegistry:
    def __init__(self) -> None:
        self._types: dict[str, ControllerType] = {}

    def register(self, kind: ControllerType) -> ControllerType:
        if kind not in BUILTINS:
            _load_builtins()
        if kind.name in self._types:
            raise ValueError(f"controller type {kind.name!r} is registered twice")
        if not isinstance(kind.config, str):
            kind.config_model()  # checked now; references are checked when first resolved
        self._types[kind.name] = kind
        return kind

    def unregister(self, name: str) -> None:
        self._types.pop(name, None)

    def names(self) -> list[str]:
        _load_builtins()
        return sorted(self._types)

    def get(self, name: str) -> ControllerType:
        _load_builtins()
        try:
            return self._types[name]
        except KeyError:
            raise UnknownNameError("controller type", name, self.names()) from None

    def __contains__(self, name: object) -> bool:
        _load_builtins()
        return name in self._types


CONTROLLERS = ControllerRegistry()

# the built-in types, by reference: nothing heavy is imported until a controller is built
BUILTINS = (
    ControllerType("baseline", config="controllers.baseline_config:BaselineConfig", pilot_kind="scripted",
                   prepare="controllers.baseline:prepare",
                   description="scripted gate-to-gate carrot pilot (privileged state), slow and robust"),
    ControllerType("rl", config=NoParams, pilot_kind="policy", prepare="controllers.rl.controller:prepare", takes_policy=True,
                   description="a trained PPO policy (deterministic actions), at its training observation and command rate"),
    ControllerType("mpc", config="controllers.oc.registration:TrackingParams", pilot_kind="mpc",
                   prepare="controllers.oc.registration:prepare_mpc", plan_ahead="controllers.oc.registration:plan_reference",
                   signals=("solve_time_ms", "solver_iterations", "tracking_error_m"),
                   description="nonlinear MPC tracking the time-optimal reference (planned and cached per track and drone)"),
    ControllerType("mpcc", config="controllers.oc.registration:ContouringParams", pilot_kind="mpc",
                   prepare="controllers.oc.registration:prepare_mpcc", plan_ahead="controllers.oc.registration:plan_reference",
                   signals=("solve_time_ms", "solver_iterations", "contouring_error_m", "lag_error_m"),
                   description="model predictive contouring control along the planned path (progress vs. contouring error)"),
    ControllerType("human", config="controllers.human.config:HumanParams", pilot_kind="human",
                   prepare="controllers.human.controller:prepare",
                   signals=("stick_roll", "stick_pitch", "stick_yaw", "stick_throttle"),
                   description="a pilot's sticks (pygame joystick or a recorded stick file) in rate mode: Betaflight rates and "
                               "throttle curve from the pilot's profile; logged with the profile's pilot name"),
)
_loaded = False


def _load_builtins() -> None:
    global _loaded
    if not _loaded:
        _loaded = True
        for kind in BUILTINS:
            CONTROLLERS.register(kind)


def validate_params(kind: str, params: Mapping[str, Any] | None) -> BaseModel:
    """The params of a controller entry validated against its type's config (pydantic's error)."""
    return CONTROLLERS.get(kind).config_model().model_validate(dict(params or {}))


def prepare_controller(kind: str, *, name: str, params: Mapping[str, Any] | None = None,
                       policy_path: str | None = None, references_dir: str | None = None) -> PreparedController:
    """Validate and prepare one controller entry (raises BadInputError on bad params)."""
    controller_type = CONTROLLERS.get(kind)
    try:
        config = validate_params(kind, params)
    except pydantic.ValidationError as exc:
        problems = "; ".join(f"params.{'.'.join(str(p) for p in e['loc'])}: {e['msg'].removeprefix('Value error, ')}"
                             for e in exc.errors(include_url=False))
        raise BadInputError(f"controller {name!r} ({kind}): {problems}") from None
    if controller_type.takes_policy and policy_path is None:
        raise BadInputError(f"controller {name!r} ({kind}) needs a policy checkpoint and none was resolved")
    return controller_type.prepare_fn()(ControllerRequest(name, config, policy_path, references_dir))


def plan_ahead(kind: str, *, name: str, params: Mapping[str, Any] | None, env_config: RacingConfig,
               references_dir: str | None = None, meta: Mapping[str, Any] | None = None) -> dict[str, Any] | None:
    """Run a controller entry's plan-ahead step for the env it flies (None: its type has none)."""
    function = CONTROLLERS.get(kind).plan_ahead_fn()
    if function is None:
        return None
    try:
        config = validate_params(kind, params)
    except pydantic.ValidationError as exc:
        raise BadInputError(f"controller {name!r} ({kind}): {exc}") from None
    return function(ControllerRequest(name, config, None, references_dir), env_config, meta=dict(meta or {}))


def entry_type(type_name: str | None, *, has_policy: bool) -> str:
    """The type of a controller entry: its ``type``, else rl when it gives a policy, else baseline."""
    return type_name or ("rl" if has_policy else "baseline")
