"""Where the platform keeps its data: ``--storage``, else ``$RACING_STORAGE``, else ``./runs``."""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_STORAGE = "runs"


def storage_root(option: str | None) -> Path:
    return Path(option or os.environ.get("RACING_STORAGE") or DEFAULT_STORAGE)


def indexed_root(option: str | None) -> Path:
    """The storage root of a CLI that reads the index: refused (BadInputError) if it has no catalog."""
    from sim.errors import BadInputError

    root = storage_root(option)
    if not (root / "catalog.duckdb").exists():
        raise BadInputError(f"no catalog under {root}: run python -m platform.index first", where="--storage")
    return root
