"""Where the platform keeps its data: ``--storage``, else ``$RACING_STORAGE``, else ``./runs``."""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_STORAGE = "runs"


def storage_root(option: str | None) -> Path:
    return Path(option or os.environ.get("RACING_STORAGE") or DEFAULT_STORAGE)
