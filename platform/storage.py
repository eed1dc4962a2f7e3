"""Where the platform keeps its data: ``--storage``, else ``$RACING_STORAGE``, else ``./runs``.

A local folder, or an object-store URI (``s3://bucket/prefix``, ``gs://bucket/prefix``) that the
CLIs read through a local mirror (see :mod:`datasets.storage`): the reading commands fetch the
index into the mirror and build the catalog there; the driver of an experiment publishes the
index it completed.
"""

from __future__ import annotations

import os
from pathlib import Path

from datasets.storage import Storage

DEFAULT_STORAGE = "runs"


def open_storage(option: str | None) -> Storage:
    return Storage.open(option or os.environ.get("RACING_STORAGE") or DEFAULT_STORAGE)


def storage_root(option: str | None) -> Path:
    """The local folder of the storage root (its mirror for an object store; nothing fetched)."""
    return open_storage(option).local


def sync_index(store: Storage) -> Path:
    """Fetch an object store's index into the mirror and build the catalog over it; returns the local root."""
    from datasets.catalog import build_catalog

    if store.remote:
        store.pull("index", delete=True)
        build_catalog(store.local)
    return store.local


def indexed_root(option: str | None) -> Path:
    """The storage root of a CLI that reads the index: refused (BadInputError) if it has no catalog."""
    from sim.errors import BadInputError

    store = open_storage(option)
    root = sync_index(store)
    if not (root / "catalog.duckdb").exists():
        raise BadInputError(f"no catalog under {store.uri}: run python -m platform.index first", where="--storage")
    return root


def log_file(store: Storage, experiment_id: str, run_id: str, indexed_path: str) -> Path:
    """The local MCAP file of an indexed rollout, always inside this storage root: the path the
    index recorded if it lies under the root (or its mirror) and exists, else the same file name
    under ``logs/<experiment_id>/<run_id>/`` (fetched from an object store; the index may have been
    built on another node, or the root moved). An index is data, not a list of paths to follow: a
    recorded path elsewhere (``/etc/...``, ``../``) is never opened."""
    from datasets.storage import check_id, path_under

    path = Path(indexed_path)
    name = check_id(path.stem, "rollout file name") + ".mcap"
    relative = f"logs/{check_id(experiment_id)}/{check_id(run_id, 'run id')}/{name}"
    inside = store.relative(path) if path.is_absolute() else None
    if inside is not None and path.suffix == ".mcap" and path.is_file():
        return path_under(store.local, inside)
    if store.remote:
        from sim.errors import BadInputError

        try:
            return store.fetch(relative)
        except BadInputError:
            pass  # not in the store either: the path returned does not exist, the caller reports it
    return path_under(store.local, relative)


def finalize_experiment(store: Storage, experiment_id: str) -> Path:
    """After an experiment's jobs: index what no task indexed (training logs) and the planned
    references, compact its fragments, publish the index (object stores) and rebuild the catalog;
    returns the catalog's path."""
    from datasets.catalog import build_catalog
    from datasets.compaction import compact, compacted_runs, manifest_path
    from datasets.indexer import TABLES, index, index_run, write_experiment
    from datasets.reference_laps import index_references

    root = store.local
    if not store.remote:
        index(root, experiments=[experiment_id])  # the runs no worker indexed (or that changed since)
        compact(root, experiment_id)
        return build_catalog(root)
    index_dir = root / "index"
    parts = [f"index/{table}/experiment_id={experiment_id}" for table in TABLES]
    manifest = manifest_path(Path("index"), experiment_id).as_posix()
    store.pull(*parts, manifest, delete=True)
    indexed = {f.stem.removeprefix("run-") for f in (index_dir / "runs" / f"experiment_id={experiment_id}").glob("run-*.parquet")}
    indexed |= set(compacted_runs(index_dir, experiment_id))
    logs = store.list(f"logs/{experiment_id}")
    for run_id in sorted({f.relative.split("/")[2] for f in logs} - indexed):
        store.pull(f"logs/{experiment_id}/{run_id}")
        index_run(root, experiment_id, run_id)
    write_experiment(root, index_dir, experiment_id, [f.mtime_s for f in logs if f.relative.endswith(".mcap")])
    compact(root, experiment_id)
    store.pull("references")  # the references of every experiment so far, and the ones planned here
    store.push("references")
    store.pull("index/reference_laps", delete=True)
    index_references(root)
    store.push(*parts, manifest, "index/reference_laps", delete=True)
    return Path(sync_index(store)) / "catalog.duckdb"
