"""Name -> definition registries backed by YAML files, with errors that list the known names."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Generic, TypeVar

import pydantic

from sim.config_io import load_model
from sim.errors import BadInputError, UnknownNameError

SpecT = TypeVar("SpecT", bound=pydantic.BaseModel)


class FileRegistry(Generic[SpecT]):
    """YAML files ``<directory>/<name>.yaml`` validated into ``spec_type``; also accepts a path."""

    def __init__(self, kind: str, directory: Path, spec_type: type[SpecT]) -> None:
        self.kind = kind
        self.directory = directory
        self.spec_type = spec_type
        self._cache: dict[str, SpecT] = {}

    def names(self) -> list[str]:
        return sorted(path.stem for path in self.directory.glob("*.yaml"))

    def load(self, name_or_path: str | Path) -> SpecT:
        """The spec of a registered name, or of a YAML file given by its path."""
        key = str(name_or_path)
        if key in self._cache:
            return self._cache[key]
        if key.endswith((".yaml", ".yml")) or "/" in key:
            path = Path(key)
            if not path.is_file():
                raise BadInputError(f"{self.kind} file not found", where=key)
        else:
            path = self.directory / f"{key}.yaml"
            if not path.is_file():
                raise UnknownNameError(self.kind, key, self.names())
        spec = load_model(self.spec_type, path)
        name = getattr(spec, "name", None)
        if path.parent == self.directory and name != path.stem:
            raise BadInputError(f"name {name!r} does not match the file name {path.stem!r}", where=str(path))
        self._cache[key] = spec
        return spec


class NameRegistry(Generic[SpecT]):
    """An in-code registry of named factories (dynamics models, controllers)."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._items: dict[str, Callable] = {}

    def register(self, name: str, item: Callable) -> Callable:
        if name in self._items:
            raise ValueError(f"{self.kind} {name!r} is registered twice")
        self._items[name] = item
        return item

    def names(self) -> list[str]:
        return sorted(self._items)

    def get(self, name: str) -> Callable:
        try:
            return self._items[name]
        except KeyError:
            raise UnknownNameError(self.kind, name, self.names()) from None
