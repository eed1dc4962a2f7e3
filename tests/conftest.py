"""Shared fixtures. Tests run with ``python -m pytest`` from the repository root (see DESIGN.md:
plain ``pytest`` would import the stdlib ``platform`` first)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _deterministic_torch():
    torch.manual_seed(0)
    yield
