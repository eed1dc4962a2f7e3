"""Export of a trained policy for deployment: TorchScript (always) and ONNX (when available).

Both export :class:`DeterministicPolicy` (normaliser, MLP, tanh): observation [B, D] -> action
[B, 4]. TorchScript needs nothing but torch; ONNX uses torch's TorchScript-based exporter
(``dynamo=False``), which needs the ``onnx`` package only to check the file.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn

from controllers.rl.policy import ActorCritic


def _policy(model: ActorCritic | nn.Module) -> nn.Module:
    policy = model.deterministic() if isinstance(model, ActorCritic) else model
    return policy.eval()


def to_torchscript(model: ActorCritic | nn.Module, path: str | Path, *, obs_dim: int | None = None) -> Path:
    policy = _policy(model)
    obs_dim = obs_dim or model.obs_dim  # type: ignore[union-attr]
    with torch.no_grad():
        scripted = torch.jit.trace(policy, torch.zeros(1, obs_dim))
        scripted = torch.jit.freeze(scripted.eval())
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    scripted.save(str(tmp))
    os.replace(tmp, path)
    return path


def to_onnx(model: ActorCritic | nn.Module, path: str | Path, *, obs_dim: int | None = None) -> Path:
    """ONNX with a dynamic batch dimension; raises RuntimeError when the exporter is unavailable."""
    policy = _policy(model)
    obs_dim = obs_dim or model.obs_dim  # type: ignore[union-attr]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.onnx.export(policy, (torch.zeros(1, obs_dim),), str(tmp), input_names=["observation"],
                          output_names=["action"], dynamic_axes={"observation": {0: "batch"}, "action": {0: "batch"}},
                          dynamo=False)
    except Exception as exc:  # noqa: BLE001 - the exporter's failures vary by version
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"ONNX export failed: {exc}") from exc
    os.replace(tmp, path)
    return path


def load_torchscript(path: str | Path) -> torch.jit.ScriptModule:
    return torch.jit.load(str(path), map_location="cpu")
