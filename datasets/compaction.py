"""Compaction: the run fragments of a finished experiment merged into one file per table.

An experiment of thousands of tasks leaves thousands of small fragments per table; DuckDB opens
every one of them per query. ``compact(root, experiment_id)`` merges each table's partition into
``compacted.parquet`` (row groups of about a million rows) and records which runs it holds in
``index/_manifests/experiment_id=<id>.json``. Each partition is rebuilt in a scratch folder and
swapped in with two renames, so no row is ever visible twice. Re-indexing a compacted run first
takes its rows out of the compacted files, so every rollout stays in the index exactly once.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from datasets.storage import check_id, path_under
from datasets.tables import TABLES
from sim.errors import BadInputError

COMPACTED = "compacted.parquet"
ROW_GROUP_ROWS = 1 << 20


def manifest_path(index_dir: Path, experiment_id: str) -> Path:
    return path_under(index_dir, "_manifests", f"experiment_id={check_id(experiment_id)}.json")


def compacted_runs(index_dir: Path, experiment_id: str) -> dict[str, float]:
    """run_id -> when it was compacted (Unix time), for the runs inside the compacted files.

    A damaged manifest raises BadInputError (``python -m platform.index`` rebuilds the experiment's
    compacted files from the logs, see datasets.indexer)."""
    path = manifest_path(index_dir, experiment_id)
    if not path.exists():
        return {}
    try:
        runs = json.loads(path.read_bytes())["runs"]
        if not isinstance(runs, dict) or not all(isinstance(t, int | float) for t in runs.values()):
            raise ValueError("runs is not a mapping of run ids to times")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BadInputError(f"the compaction manifest is damaged ({type(exc).__name__}: {exc}); python -m platform.index "
                            f"--experiment {experiment_id} rebuilds it from the logs", where=str(path)) from None
    return runs


def _write_manifest(index_dir: Path, experiment_id: str, runs: dict[str, float]) -> None:
    path = manifest_path(index_dir, experiment_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps({"runs": runs}, sort_keys=True, indent=1))
    os.replace(tmp, path)


def _read_partition_files(files: list[Path]) -> pa.Table:
    """The rows of some files of one partition, without the partition column: ``experiment_id`` lives
    in the folder name only (hive readers such as pyarrow.dataset and polars refuse a file that
    also holds it; compacted files written before this fix did, as a dictionary column). Files with
    different columns (a source's own signals, fragments written before a column was added) are
    merged by column name, NULL where a file lacks a column."""
    tables = [pq.read_table(str(f), partitioning=None) for f in files]
    data = tables[0] if len(tables) == 1 else pa.concat_tables(tables, promote_options="default")
    return data.drop_columns(["experiment_id"]) if "experiment_id" in data.column_names else data


def _swap_partition(index_dir: Path, table: str, experiment_id: str, table_data, keep_fragments: bool) -> None:  # noqa: ANN001
    partition = index_dir / table / f"experiment_id={experiment_id}"
    scratch = index_dir / ".scratch" / f"{table}-{experiment_id}-{os.getpid()}"
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True)
    if keep_fragments:  # the run fragments that are not part of this compaction stay as they are
        for fragment in partition.glob("run-*.parquet"):
            os.link(fragment, scratch / fragment.name)
    if table_data is not None and table_data.num_rows:
        strings = [f.name for f in table_data.schema if pa.types.is_string(f.type) or pa.types.is_dictionary(f.type)]
        pq.write_table(table_data, scratch / COMPACTED, compression="zstd", row_group_size=ROW_GROUP_ROWS,
                       use_dictionary=strings or True)
    old = index_dir / ".scratch" / f"old-{table}-{experiment_id}-{os.getpid()}"
    if partition.exists():
        os.replace(partition, old)
    os.replace(scratch, partition)
    shutil.rmtree(old, ignore_errors=True)


def compact(root: str | Path, experiment_id: str) -> int:
    """Merge the experiment's fragments, table by table; returns the number of files it replaced."""
    index_dir = Path(root) / "index"
    runs = compacted_runs(index_dir, experiment_id)
    replaced = 0
    now = time.time()
    new_runs: set[str] = set()
    for table in TABLES:
        if table == "experiments":
            continue
        partition = index_dir / table / f"experiment_id={experiment_id}"
        files = sorted(partition.glob("*.parquet")) if partition.exists() else []
        if not files:
            continue
        new_runs |= {f.stem.removeprefix("run-") for f in files if f.name != COMPACTED}
        replaced += len(files)
        _swap_partition(index_dir, table, experiment_id, _read_partition_files(files), keep_fragments=False)
    _write_manifest(index_dir, experiment_id, runs | {run: now for run in new_runs})
    return replaced


def remove_compacted_run(index_dir: Path, experiment_id: str, run_id: str) -> None:
    """Take one run's rows out of the experiment's compacted files (before it is re-indexed or deleted)."""
    runs = compacted_runs(index_dir, experiment_id)
    if run_id not in runs:
        return
    for table in TABLES:
        path = index_dir / table / f"experiment_id={experiment_id}" / COMPACTED
        if table == "experiments" or not path.exists():
            continue
        data = _read_partition_files([path])
        _swap_partition(index_dir, table, experiment_id, data.filter(pc.not_equal(data["run_id"], run_id)),
                        keep_fragments=True)
    del runs[run_id]
    _write_manifest(index_dir, experiment_id, runs)
