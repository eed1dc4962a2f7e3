"""catalog.duckdb opens in the DuckDB CLI users have (1.5.x, from the dev extras: pip ``duckdb-cli``)."""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from datasets import connect, run_query
from datasets.catalog import CATALOG_FILE, build_catalog

CLI_MAX_STORAGE_VERSION = 68  # the newest storage version DuckDB CLI 1.5.x reads


def storage_version(path: Path) -> int:
    """The storage version in a DuckDB file's main header: checksum (8 bytes), b"DUCK", version (uint64)."""
    header = path.read_bytes()[:20]
    assert header[8:12] == b"DUCK", f"{path} is not a DuckDB file"
    return struct.unpack("<Q", header[12:20])[0]


def duckdb_cli() -> str | None:
    beside = Path(sys.executable).parent / "duckdb"  # the venv's (make install), else one on PATH
    return str(beside) if beside.is_file() else shutil.which("duckdb")


@pytest.fixture(scope="module")
def catalog(indexed_storage, tmp_path_factory):
    root = tmp_path_factory.mktemp("catalog")
    shutil.copytree(indexed_storage / "index", root / "index")
    return build_catalog(root)


def test_the_catalog_is_written_in_a_storage_version_older_clis_read(catalog):
    assert catalog.name == CATALOG_FILE
    assert storage_version(catalog) <= CLI_MAX_STORAGE_VERSION


def test_the_duckdb_cli_opens_the_catalog_and_queries_its_views(catalog):
    cli = duckdb_cli()
    if cli is None:
        pytest.skip("no DuckDB CLI: `make install` installs the dev extras (pip duckdb-cli)")
    version = subprocess.run([cli, "--version"], capture_output=True, text=True, timeout=60)
    assert version.returncode == 0 and version.stdout.startswith("v1."), version.stdout + version.stderr
    sql = "SELECT count(*) AS n, count(DISTINCT rollout_id) AS rollouts FROM lap_times"
    done = subprocess.run([cli, "-readonly", "-json", str(catalog), "-c", sql], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    expected = run_query(connect(catalog.parent), sql).to_pylist()
    assert json.loads(done.stdout) == expected and expected[0]["n"] > 0
