"""Storage roots: a local folder, or an object store (``s3://``, ``gs://``) through a local mirror.

    store = Storage.open("s3://bucket/racing")        # or "runs", or a Path
    path = store.local / "logs" / exp / run / "r0000.mcap"   # write here, as under a local root
    store.push(f"logs/{exp}/{run}")                   # then publish what this process wrote
    store.pull("index", delete=True)                  # and fetch what the others published

Every process reads and writes files under ``store.local`` with the storage layout's relative
names. For a local root that folder *is* the root and ``push``/``pull`` do nothing. For an
object-store root it is a mirror (``$RACING_CACHE/<scheme>/<bucket>/<prefix>``, default
``~/.cache/racing``): a process uploads what it wrote and downloads what it needs. Objects are
written whole, so no reader sees half a file, and the layout's deterministic names make a
retried upload replace the first one. The filesystem comes from pyarrow (credentials and
endpoint from the usual environment: ``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``, ... for S3 and
S3-compatible stores such as MinIO; Google's default credentials for GCS).

DuckDB reads the mirror's copy of the index (its httpfs extension cannot be installed offline),
so the catalog is always a local file.
"""

from __future__ import annotations

import functools
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim.errors import BadInputError

REMOTE_SCHEMES = ("s3", "gs")
DEFAULT_CACHE = Path("~/.cache/racing")
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
"""Experiment, run, rollout and task ids: one path component each (no ``/``, no leading ``.``)."""


def check_id(value: object, what: str = "experiment id", *, where: str | None = None) -> str:
    """``value`` if it is an id (:data:`ID_PATTERN`), else BadInputError: every id that comes from a
    command line or a file passes here before a path is built from it."""
    if not isinstance(value, str) or not ID_PATTERN.fullmatch(value):
        shown = repr(value) if not isinstance(value, str) or len(value) <= 80 else repr(value[:80] + "...")
        raise BadInputError(f"{what} {shown} is not an id (1 to 128 letters, digits, _ . -, starting with a letter "
                            "or digit)", where=where or what)
    return value


def path_under(root: Path, *parts: str) -> Path:
    """``root / parts...``, refused (BadInputError) unless it lies inside ``root`` once resolved
    (``..``, absolute parts and symbolic links out of the root included). The one check of every
    path the platform builds from an id or reads from a file (an index, a manifest)."""
    base = Path(root).resolve()
    path = base.joinpath(*parts)
    resolved = path.resolve()
    if resolved != base and base not in resolved.parents:
        raise BadInputError(f"{path} lies outside the storage root {base}", where="/".join(map(str, parts)) or str(root))
    return path


def is_remote(location: str | Path) -> bool:
    return "://" in str(location)


@functools.lru_cache(maxsize=8)
def _filesystem(uri: str) -> tuple[Any, str]:
    """pyarrow's filesystem of an object-store URI, made once per process (opening one may ask the
    store for the bucket's region: done once, not at every Storage.open of the same root)."""
    import pyarrow.fs as pafs

    return pafs.FileSystem.from_uri(uri)


@dataclass(frozen=True)
class RemoteFile:
    relative: str  # path under the storage root, with /
    size: int
    mtime_s: float


@dataclass(frozen=True)
class Storage:
    """A storage root (see the module's docstring); picklable as its URI."""

    uri: str
    """What to hand to another process: the object-store URI, or the local root's absolute path."""
    local: Path
    """Where this process reads and writes (the root itself, or its mirror)."""
    _fs: Any = field(default=None, compare=False, repr=False)
    _base: str = ""

    @classmethod
    def open(cls, location: str | Path, *, cache: str | Path | None = None) -> Storage:
        text = str(location)
        if not is_remote(text):
            path = Path(text).expanduser().resolve()
            return cls(str(path), path)
        scheme, _, rest = text.partition("://")
        if scheme not in REMOTE_SCHEMES:
            raise BadInputError(f"storage {text!r}: only local paths and {', '.join(s + '://' for s in REMOTE_SCHEMES)} "
                                "URIs are supported", where="--storage")
        rest = rest.strip("/")
        if not rest:
            raise BadInputError(f"storage {text!r} names no bucket", where="--storage")
        try:
            filesystem, base = _filesystem(f"{scheme}://{rest}")
        except (OSError, ValueError) as exc:
            raise BadInputError(f"storage {text!r}: {exc}", where="--storage") from exc
        mirror = Path(cache or os.environ.get("RACING_CACHE") or DEFAULT_CACHE).expanduser().resolve() / scheme / rest
        return cls(f"{scheme}://{rest}", mirror, filesystem, base.rstrip("/"))

    @classmethod
    def of(cls, root: Storage | str | Path) -> Storage:
        return root if isinstance(root, Storage) else cls.open(root)

    def __reduce__(self) -> tuple[Any, ...]:
        return (Storage.open, (self.uri,))

    @property
    def remote(self) -> bool:
        return self._fs is not None

    def uri_of(self, relative: str) -> str:
        """The name another process resolves with :meth:`fetch`: a URI, or a local absolute path."""
        return f"{self.uri}/{relative}" if self.remote else str(self.local / relative)

    def relative(self, name: str | Path) -> str | None:
        """``name`` (a URI of this store, a path under its root or mirror, or a relative path) relative
        to the root; None if it lies elsewhere."""
        text = str(name)
        if text.startswith(self.uri + "/"):
            return text[len(self.uri) + 1:]
        if is_remote(text):
            return None
        path = Path(text)
        if not path.is_absolute():
            return path.as_posix()
        try:
            return path.resolve().relative_to(self.local).as_posix()
        except ValueError:
            return None

    # -- object-store side -------------------------------------------------------------------------

    def _key(self, relative: str) -> str:
        return f"{self._base}/{relative.strip('/')}" if relative.strip("/") else self._base

    def list(self, relative: str) -> list[RemoteFile]:
        """Every file under ``relative`` (a folder or one file) in the store itself."""
        if not self.remote:
            base = self.local / relative
            files = [base] if base.is_file() else sorted(p for p in base.rglob("*") if p.is_file()) if base.is_dir() else []
            return [RemoteFile(p.relative_to(self.local).as_posix(), p.stat().st_size, p.stat().st_mtime) for p in files]
        import pyarrow.fs as pafs

        key = self._key(relative)
        info = self._fs.get_file_info(key)
        if info.type == pafs.FileType.File:
            infos = [info]
        elif info.type == pafs.FileType.Directory:
            infos = [i for i in self._fs.get_file_info(pafs.FileSelector(key, recursive=True, allow_not_found=True))
                     if i.type == pafs.FileType.File]
        else:
            infos = []
        start = len(self._base) + 1
        return [RemoteFile(i.path[start:], int(i.size or 0), i.mtime.timestamp() if i.mtime else 0.0)
                for i in sorted(infos, key=lambda i: i.path)]

    def exists(self, name: str | Path) -> bool:
        """Whether a file (a URI of this store or a local path) exists where it is kept."""
        relative = self.relative(name)
        if relative is None:
            return Path(str(name)).is_file()
        return (self.local / relative).is_file() if not self.remote else bool(self.list(relative))

    def push(self, *relatives: str, delete: bool = False) -> int:
        """Upload local files or folders the store lacks or holds in another version (size or time),
        replacing what it holds under the same names; ``delete`` also removes the store's files
        under those folders that the mirror lacks. Uploaded files get the store's modification
        time locally, as pulled ones do, so neither a later push nor a later pull moves them again.
        Returns the number of files uploaded."""
        if not self.remote:
            return 0
        sent = 0
        for relative in relatives:
            source = self.local / relative
            files = [source] if source.is_file() else sorted(p for p in source.rglob("*") if p.is_file()) if source.is_dir() else []
            stored = {f.relative: f for f in self.list(relative)}
            keep, uploaded = set(), []
            for path in files:
                if path.name.startswith("."):  # a temporary file of a writer in progress
                    continue
                name = path.relative_to(self.local).as_posix()
                keep.add(name)
                if _same(path.stat(), stored.get(name)):  # this version is in the store already
                    continue
                with path.open("rb") as src, self._fs.open_output_stream(self._key(name)) as dst:
                    while chunk := src.read(8 << 20):
                        dst.write(chunk)
                uploaded.append(name)
            sent += len(uploaded)
            if uploaded:
                self._stamp(relative, uploaded)
            if delete:
                for name in stored:
                    if name not in keep:
                        self._fs.delete_file(self._key(name))
        return sent

    def _stamp(self, relative: str, names: list[str]) -> None:
        """Give just-uploaded local files the store's times (not a file that grew meanwhile)."""
        now = {f.relative: f for f in self.list(relative)}
        touched: dict[Path, float] = {}
        for name in names:
            item, path = now.get(name), self.local / name
            if item is not None and path.is_file() and path.stat().st_size == item.size:
                os.utime(path, (item.mtime_s, item.mtime_s))
                touched[path.parent] = max(touched.get(path.parent, 0.0), item.mtime_s)
        _stamp_folders(touched)

    def remove(self, relative: str) -> None:
        """Delete one file from the store (and the mirror) if it is there."""
        (self.local / relative).unlink(missing_ok=True)
        if self.remote and self.list(relative):
            self._fs.delete_file(self._key(relative))

    def pull(self, *relatives: str, delete: bool = False) -> int:
        """Download files or folders the mirror lacks or holds in another version (size or time);
        ``delete`` also removes the mirror's files under those folders that the store lacks.
        Files land under a temporary name and are renamed into place. Returns the number fetched."""
        if not self.remote:
            return 0
        fetched = 0
        for relative in relatives:
            stored = self.list(relative)
            names = set()
            touched: dict[Path, float] = {}
            for item in stored:
                names.add(item.relative)
                target = self.local / item.relative
                if target.is_file() and _same(target.stat(), item):
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                tmp = target.with_name(f".{target.name}.pull{os.getpid()}")
                with self._fs.open_input_stream(self._key(item.relative)) as src, tmp.open("wb") as dst:
                    while chunk := src.read(8 << 20):
                        dst.write(chunk)
                os.utime(tmp, (item.mtime_s, item.mtime_s))  # the store's time: a later pull sees it unchanged
                os.replace(tmp, target)
                touched[target.parent] = max(touched.get(target.parent, 0.0), item.mtime_s)
                fetched += 1
            if delete:
                base = self.local / relative
                for path in sorted(base.rglob("*")) if base.is_dir() else []:
                    if path.is_file() and path.relative_to(self.local).as_posix() not in names:
                        path.unlink()
            _stamp_folders(touched)
        return fetched

    def fetch(self, name: str | Path) -> Path:
        """A local path for a file named by its URI or path: downloaded into the mirror if needed."""
        relative = self.relative(name)
        if relative is None:
            path = Path(str(name))
            if is_remote(name):
                raise BadInputError(f"{name} is not under the storage {self.uri}")
            return path
        if self.remote and not self.pull(relative) and not (self.local / relative).is_file():
            raise BadInputError(f"{self.uri_of(relative)} does not exist")
        return self.local / relative

    def tune_storage(self, relative: str) -> tuple[str, Any]:
        """``(storage_path, storage_filesystem)`` for Ray Tune's RunConfig."""
        if not self.remote:
            return str(self.local / relative), None
        return self._key(relative), self._fs


def _same(local: os.stat_result, stored: RemoteFile | None) -> bool:
    """Whether a mirror file is the store's version: same size, and the store's time stamped on it."""
    return stored is not None and local.st_size == stored.size and abs(local.st_mtime - stored.mtime_s) < 1e-3


def _stamp_folders(touched: dict[Path, float]) -> None:
    """Folders as old as their newest stamped file: the indexer compares a run folder's time too."""
    for folder, mtime in touched.items():
        os.utime(folder, (mtime, mtime))
