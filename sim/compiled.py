"""Compiled forms of the physics step: torch.compile for batches, ahead-of-time for one env.

* ``compile_step(..., mode="jit")`` - ``torch.compile`` (inductor), one fused C++ loop over the
  envs, vectorised (:data:`INDUCTOR_OPTIONS`); 20-50 s of warm-up on first use per shape (minutes
  for the realistic model). The fast path for thousands of envs; :func:`jit` is the same compile
  for any function of batched tensors (the env's whole race step).
* ``compile_step(..., mode="aot")`` - AOTInductor: the step is exported for a fixed number of envs
  into a shared library and called without Dynamo's per-call overhead (about 3x less at N = 1:
  the path for one real-time drone). Packages are cached on disk under
  ``$RACING_CACHE_DIR`` (default ``~/.cache/racing-sim``), keyed by the model's source, shapes and
  settings, so only the first use pays the compile.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import os
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import torch

from sim import quadrotor
from sim.quadrotor import QuadParams, QuadState

StepFn = Callable[[QuadParams, QuadState, torch.Tensor], QuadState]


INDUCTOR_OPTIONS: dict[str, object] = {"cpp.enable_tiling_heuristics": False}
"""Inductor settings for the batched jit paths. The physics reads and writes per-component ``[N]``
views of ``[N, 3]`` / ``[N, 4]`` fields (stride 3 or 4 along the env loop); inductor's CPU tiling
heuristic counts those strided loads and stores and, past 35 of them (or 12 % of a loop's
operations), emits scalar C++ instead of SIMD code. Every fused loop of a step crosses that line
(17-52 strided accesses in loops of 200-850 operations), so the whole step ran scalar. Without the
heuristic the loop is vectorised over the envs (the strided accesses become gathers into vector
registers): the realistic physics took 1.4 ms of CPU time instead of 5.3 ms per control step of
4,096 envs, the nominal 0.9 ms instead of 1.7 ms (BENCHMARKS.md, 2026-12-18). Not applied to the
one-env AOT path, which has no env loop to vectorise."""


def jit(fn: Callable, *, backend: str = "inductor", dynamic: bool | None = False, vectorise: bool = True) -> Callable:
    """``torch.compile(fn)`` for batched physics: inductor with :data:`INDUCTOR_OPTIONS` when
    ``vectorise`` (other backends, e.g. the tests' ``"eager"``, take no inductor options). The
    vectorised compile takes about 1.8x as long; models choose (``DynamicsModel.vectorised_compile``)."""
    options = dict(INDUCTOR_OPTIONS) if backend == "inductor" and vectorise else None
    return torch.compile(fn, dynamic=dynamic, backend=backend, options=options)


def cache_dir() -> Path:
    return Path(os.environ.get("RACING_CACHE_DIR", Path.home() / ".cache" / "racing-sim"))


def compile_step(
    model_step: Callable[..., QuadState],
    *,
    control_dt_s: float,
    substeps: int,
    integrator: str,
    mode: Literal["eager", "jit", "aot"] = "jit",
    example: tuple[QuadParams, QuadState, torch.Tensor] | None = None,
) -> StepFn:
    """The model's step with its settings bound, eager or compiled (``aot`` needs ``example``)."""
    bound = functools.partial(model_step, control_dt_s=control_dt_s, substeps=substeps, integrator=integrator)
    if mode == "eager":
        return bound
    if mode == "jit":
        return jit(bound)
    if mode == "aot":
        if example is None:
            raise ValueError("mode 'aot' needs example inputs (their shapes are baked in)")
        return _aot_step(model_step, bound, example, key=f"{control_dt_s}-{substeps}-{integrator}")
    raise ValueError(f"unknown compile mode {mode!r}; known: eager, jit, aot")


class _FlatStep(torch.nn.Module):
    def __init__(self, bound: Callable[..., QuadState], params_type: type = QuadParams, state_type: type = QuadState) -> None:
        super().__init__()
        self.bound, self.params_type, self.state_type = bound, params_type, state_type

    def forward(self, *flat: torch.Tensor) -> tuple[torch.Tensor, ...]:
        n_params, n_state = len(self.params_type._fields), len(self.state_type._fields)
        params = self.params_type(*flat[:n_params])
        state = self.state_type(*flat[n_params : n_params + n_state])
        return tuple(self.bound(params, state, flat[-1]))


def aot_package(model_step: Callable[..., QuadState], example: tuple[QuadParams, QuadState, torch.Tensor], *,
                control_dt_s: float, substeps: int, integrator: str) -> Path:
    """Where ``compile_step(mode="aot")`` caches the package of these settings and shapes (whether
    it exists tells if the compile is paid already)."""
    flat = tuple(t.contiguous() for t in (*example[0], *example[1], example[2]))
    return _aot_path(model_step, flat, f"{control_dt_s}-{substeps}-{integrator}")


def _aot_path(model_step: Callable[..., QuadState], flat: tuple[torch.Tensor, ...], key: str) -> Path:
    digest = hashlib.sha256()
    digest.update(inspect.getsource(inspect.getmodule(model_step) or quadrotor).encode())
    digest.update(inspect.getsource(quadrotor).encode())  # models build on its kernels
    digest.update(torch.__version__.encode())
    digest.update(f"{key}-contiguous".encode())
    for t in flat:
        digest.update(f"{tuple(t.shape)}{t.dtype}{t.device}".encode())
    return cache_dir() / f"step-{digest.hexdigest()[:20]}.pt2"


def _aot_step(
    model_step: Callable[..., QuadState],
    bound: Callable[..., QuadState],
    example: tuple[QuadParams, QuadState, torch.Tensor],
    *,
    key: str,
) -> StepFn:
    flat = tuple(t.contiguous() for t in (*example[0], *example[1], example[2]))  # strides get baked in
    path = _aot_path(model_step, flat, key)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        program = torch.export.export(_FlatStep(bound, type(example[0]), type(example[1])), flat)
        tmp = path.with_suffix(f".tmp{os.getpid()}.pt2")
        torch._inductor.aoti_compile_and_package(program, package_path=str(tmp))  # noqa: SLF001
        tmp.replace(path)
    run = torch._inductor.aoti_load_package(str(path)).loader.run  # noqa: SLF001 - skips pytree handling
    state_type = type(example[1])

    def step(params: QuadParams, state: QuadState, command: torch.Tensor) -> QuadState:
        # the library assumes the example's (contiguous) strides: slices of a batch must be copied
        return state_type(*run([t.contiguous() for t in (*params, *state, command)]))

    return step
