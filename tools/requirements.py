"""Print the project's dependencies from pyproject.toml as pip requirement lines.

Usage: ``python tools/requirements.py [EXTRA ...]`` (run with any Python >= 3.11).
The Makefile installs these into .venv; the project itself is run from the repository root and
never installed (see the note in pyproject.toml).
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path


def main(extras: list[str]) -> None:
    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    lines = list(project["dependencies"])
    optional = project.get("optional-dependencies", {})
    for extra in extras:
        if extra not in optional:
            sys.exit(f"tools/requirements.py: unknown extra {extra!r}; known: {', '.join(sorted(optional))}")
        lines.extend(optional[extra])
    sys.stdout.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
