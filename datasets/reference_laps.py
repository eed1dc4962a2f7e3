"""Planned references -> the ``reference_laps`` table: the lap-time limit of each track and drone.

    <root>/references/<key>.npz           written by controllers.oc.planner.plan_cached
    <root>/index/reference_laps/<key>.parquet   one row: track, drone, first_lap_s, lap_s, solver, provenance

The file format is the one :mod:`controllers.oc.reference` documents (``t_s``, ``gate_node``,
``lap_start_index``, ``meta_json``, ...). ``datasets`` may not import ``controllers``, so the two lap
times are computed here from those arrays the way ``Reference.first_lap_time_s`` and
``Reference.lap_time_s`` compute them (a test checks they agree):

- ``first_lap_s`` = ``t_s[gate_node[num_gates - 1]]``: the race start (hover) to the first passage
  of the last gate, which is how the race times a lap 0 that began at the race start;
- ``lap_s`` = ``t_s[-1] - t_s[lap_start_index]``: the periodic lap, last gate to last gate, the
  race's later laps; NULL when the reference has no periodic lap (``lap_start_index`` -1).

Incremental like the rest of the index: a reference whose fragment is newer than its file is not
read again; fragments of removed references are removed. A file that cannot be read (half
written by hand, damaged, not a reference) is skipped with a warning naming it, its fragment
removed, and the reason returned to the caller (``python -m platform.index`` prints it); it is
tried again at the next indexing. Dot names are never read (``Reference.save`` writes a
temporary ``.<key>.*.npz`` and renames it into place; lock files are dot names too).
"""

from __future__ import annotations

import json
import logging
import os
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datasets.storage import check_id
from datasets.tables import REFERENCE_LAPS_SCHEMA

log = logging.getLogger(__name__)
TABLE = "reference_laps"
REFERENCES_DIR = "references"
_ARRAYS = ("t_s", "gate_node", "lap_start_index", "meta_json")


class ReferenceFileError(ValueError):
    """A reference file that cannot be read as one (the message says why)."""


def reference_files(references_dir: Path) -> list[Path]:
    """The finished reference files: ``*.npz`` but no dot names (temporary files, locks)."""
    if not references_dir.is_dir():
        return []
    return sorted(p for p in references_dir.glob("*.npz") if not p.name.startswith(".") and p.is_file())


def _created(meta: dict[str, Any], path: Path) -> datetime:
    text = meta.get("created_utc")
    if isinstance(text, str):
        try:
            when = datetime.fromisoformat(text)
            return (when if when.tzinfo else when.replace(tzinfo=UTC)).astimezone(UTC).replace(tzinfo=None)
        except ValueError:
            pass
    return datetime.fromtimestamp(path.stat().st_mtime, UTC).replace(tzinfo=None)


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) and np.isfinite(value) else None


def reference_row(path: str | Path) -> dict[str, Any]:
    """The ``reference_laps`` row of one reference file; :class:`ReferenceFileError` if it is not a
    whole, consistent reference."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [name for name in _ARRAYS if name not in data.files]
            if missing:
                raise ReferenceFileError(f"lacks the arrays {missing} of a reference file")
            t_s = np.asarray(data["t_s"], dtype=np.float64)
            gate_node = np.asarray(data["gate_node"]).astype(np.int64)
            lap_start = int(data["lap_start_index"])
            meta = json.loads(str(data["meta_json"]))
    except ReferenceFileError:
        raise
    except Exception as exc:  # noqa: BLE001 - zipfile, numpy and json errors alike: not a readable reference
        raise ReferenceFileError(f"unreadable ({type(exc).__name__}: {exc})") from None
    if not isinstance(meta, dict):
        raise ReferenceFileError("meta_json is not a JSON object")
    if t_s.ndim != 1 or t_s.size < 2 or not np.all(np.isfinite(t_s)) or np.any(np.diff(t_s) <= 0):
        raise ReferenceFileError("t_s is not an increasing series of finite times")
    num_gates = meta.get("num_gates", len(gate_node))
    if not isinstance(num_gates, int) or not 1 <= num_gates <= len(gate_node):
        raise ReferenceFileError(f"num_gates {num_gates!r} does not fit its {len(gate_node)} gate nodes")
    if np.any(gate_node < 0) or np.any(gate_node >= t_s.size) or not -1 <= lap_start < t_s.size:
        raise ReferenceFileError("gate_node or lap_start_index points outside t_s")
    for name in ("track", "drone"):
        if not isinstance(meta.get(name), str) or not meta[name]:
            raise ReferenceFileError(f"meta_json names no {name}")
    first_lap_s = float(t_s[gate_node[num_gates - 1]])
    lap_s = float(t_s[-1] - t_s[lap_start]) if lap_start >= 0 else None
    if first_lap_s <= 0 or (lap_s is not None and lap_s <= 0):
        raise ReferenceFileError(f"lap times are not positive (first lap {first_lap_s} s, lap {lap_s} s)")
    solver = meta.get("solver") if isinstance(meta.get("solver"), dict) else {}
    code = meta.get("code_version") if isinstance(meta.get("code_version"), dict) else {}
    iterations = solver.get("iterations")
    return {
        "track": meta["track"], "drone": meta["drone"], "model": str(meta.get("model", "nominal")),
        "cache_key": path.stem, "first_lap_s": first_lap_s, "lap_s": lap_s, "num_gates": num_gates,
        "planner_config_json": json.dumps(meta.get("config"), sort_keys=True),
        "formulation": str(meta.get("formulation", "")), "solver_status": str(solver.get("status", "")),
        "solver_iterations": iterations if isinstance(iterations, int) else None,
        "wall_s": _number(meta.get("wall_s")), "cpu_s": _number(meta.get("cpu_s")),
        "git_sha": str(code.get("git_sha") or ""), "code_version_json": json.dumps(code, sort_keys=True) if code else "",
        "created_time": _created(meta, path), "path": str(path),
    }


def fragment_path(index_dir: Path, key: str) -> Path:
    return index_dir / TABLE / f"{check_id(key, 'reference key')}.parquet"


def _write(path: Path, row: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    pq.write_table(pa.Table.from_pylist([row], schema=REFERENCE_LAPS_SCHEMA), tmp, compression="zstd")
    os.replace(tmp, path)


def index_references(root: str | Path, *, index_dir: Path | None = None, rebuild: bool = False) -> tuple[int, list[str]]:
    """Bring ``index/reference_laps`` up to date with ``<root>/references``; returns the number of
    references (re)indexed and one line per file that could not be (``path: reason``)."""
    root = Path(root)
    index_dir = index_dir or root / "index"
    files = reference_files(root / REFERENCES_DIR)
    indexed, errors = 0, []
    keep = set()
    for path in files:
        try:
            fragment = fragment_path(index_dir, path.stem)
        except Exception as exc:  # noqa: BLE001 - a file name that is no key
            errors.append(f"{path}: {exc}")
            log.warning("cannot index reference %s: %s", path, exc)
            continue
        keep.add(fragment.name)
        if not rebuild and fragment.exists() and fragment.stat().st_mtime >= path.stat().st_mtime:
            continue
        try:
            row = reference_row(path)
        except ReferenceFileError as exc:
            fragment.unlink(missing_ok=True)
            errors.append(f"{path}: {exc}")
            log.warning("cannot index reference %s: %s", path, exc)
            continue
        _write(fragment, row)
        indexed += 1
    for fragment in sorted((index_dir / TABLE).glob("*.parquet")) if (index_dir / TABLE).is_dir() else []:
        if fragment.name not in keep:
            fragment.unlink(missing_ok=True)
    return indexed, errors


__all__ = ["ReferenceFileError", "index_references", "reference_files", "reference_row"]
