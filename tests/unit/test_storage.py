"""Storage roots without a server: a local root is its own mirror; bad URIs are refused early."""

from __future__ import annotations

import pytest

from datasets.storage import Storage
from sim.errors import BadInputError


def test_a_local_root_is_its_own_mirror(tmp_path):
    store = Storage.open(tmp_path / "runs")
    assert not store.remote and store.local == (tmp_path / "runs").resolve() and store.uri == str(store.local)
    (store.local / "logs/e/r").mkdir(parents=True)
    (store.local / "logs/e/r/a.mcap").write_bytes(b"a")
    assert store.push("logs") == 0 and store.pull("logs", delete=True) == 0  # nothing to copy
    assert (store.local / "logs/e/r/a.mcap").exists()
    assert store.uri_of("logs/e/r/a.mcap") == str(store.local / "logs/e/r/a.mcap")
    assert store.fetch(store.uri_of("logs/e/r/a.mcap")) == store.local / "logs/e/r/a.mcap"
    assert store.relative(store.local / "logs/e/r/a.mcap") == "logs/e/r/a.mcap"
    assert store.relative("/elsewhere/x") is None
    assert store.exists(store.local / "logs/e/r/a.mcap") and not store.exists(store.local / "nope")
    assert [f.relative for f in store.list("logs")] == ["logs/e/r/a.mcap"]
    assert Storage.of(store) is store and Storage.of(str(tmp_path / "runs")) == store


@pytest.mark.parametrize("uri", ["ftp://host/x", "s3://", "gs:///"])
def test_unsupported_or_bucketless_uris_are_refused(uri):
    with pytest.raises(BadInputError, match="storage"):
        Storage.open(uri)


def test_the_mirror_of_an_object_store_lies_under_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")  # opening contacts nothing
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "x")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "y")
    store = Storage.open("s3://bucket/some/prefix/", cache=tmp_path)
    assert store.remote and store.uri == "s3://bucket/some/prefix"
    assert store.local == tmp_path.resolve() / "s3" / "bucket" / "some" / "prefix"
    assert store.uri_of("index/x.parquet") == "s3://bucket/some/prefix/index/x.parquet"
    assert store.relative("s3://bucket/some/prefix/logs/a.mcap") == "logs/a.mcap"
    assert store.relative("s3://other/logs/a.mcap") is None
