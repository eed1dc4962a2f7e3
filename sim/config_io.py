"""Load YAML into typed pydantic models, with errors that name the file, line and field path.

YAML is read with a safe loader. A validation error becomes a :class:`~sim.errors.BadInputError`
whose message lists every problem as ``file:line: field.path: reason``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import pydantic
import yaml

from sim.errors import BadInputError

ModelT = TypeVar("ModelT", bound=pydantic.BaseModel)


class _LineLoader(yaml.SafeLoader):
    """A safe loader that remembers the line of every mapping key and sequence item."""


class _DuplicateKeyError(Exception):
    def __init__(self, key: object, line: int) -> None:
        self.key, self.line = key, line


def _construct_mapping(loader: _LineLoader, node: yaml.MappingNode) -> dict:
    loader.flatten_mapping(node)
    mapping = {}
    lines = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        if key in mapping:
            raise _DuplicateKeyError(key, key_node.start_mark.line + 1)
        mapping[key] = loader.construct_object(value_node, deep=True)
        lines[key] = value_node.start_mark.line + 1
    return _LinedDict(mapping, lines, node.start_mark.line + 1)


def _construct_sequence(loader: _LineLoader, node: yaml.SequenceNode) -> list:
    items = [loader.construct_object(child, deep=True) for child in node.value]
    return _LinedList(items, [child.start_mark.line + 1 for child in node.value], node.start_mark.line + 1)


class _LinedDict(dict):
    def __init__(self, data: dict, lines: dict, line: int) -> None:
        super().__init__(data)
        self.lines = lines
        self.line = line

    def __reduce__(self) -> tuple:  # copies and pickles are plain dicts
        return (dict, (dict(self),))


class _LinedList(list):
    def __init__(self, data: list, lines: list[int], line: int) -> None:
        super().__init__(data)
        self.lines = lines
        self.line = line

    def __reduce__(self) -> tuple:  # copies and pickles are plain lists
        return (list, (list(self),))


_LineLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_LineLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_SEQUENCE_TAG, _construct_sequence)


def read_yaml(path: str | Path) -> Any:
    """Parse a YAML file safely; mappings and lists remember their line numbers."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise BadInputError(f"cannot read file: {exc.strerror or exc}", where=str(path)) from exc
    return parse_yaml(text, source=str(path))


def parse_yaml(text: str, *, source: str = "<string>") -> Any:
    """Parse YAML text safely; a syntax error names the source and line."""
    try:
        return yaml.load(text, Loader=_LineLoader)  # noqa: S506 - _LineLoader is a SafeLoader
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = f":{mark.line + 1}" if mark is not None else ""
        raise BadInputError(f"YAML syntax error: {exc.problem or exc}", where=f"{source}{line}") from exc
    except yaml.YAMLError as exc:
        raise BadInputError(f"YAML error: {exc}", where=source) from exc
    except _DuplicateKeyError as exc:
        raise BadInputError(f"duplicate key {exc.key!r}", where=f"{source}:{exc.line}") from None


def line_of(data: Any, loc: tuple[Any, ...]) -> int | None:
    """The line of the deepest node on ``loc`` that the YAML loader recorded."""
    line = getattr(data, "line", None)
    node = data
    for key in loc:
        lines = getattr(node, "lines", None)
        if isinstance(node, dict) and key in node:
            line = lines.get(key, line) if lines else line
            node = node[key]
        elif isinstance(node, list) and isinstance(key, int) and 0 <= key < len(node):
            line = lines[key] if lines else line
            node = node[key]
        else:
            break
    return line


def _data_path(data: Any, loc: tuple[Any, ...]) -> tuple[Any, ...]:
    """``loc`` without the tags pydantic inserts for unions (``jobs.0.train.name`` -> ``jobs.0.name``)."""
    path: list[Any] = []
    node = data
    for i, key in enumerate(loc):
        if isinstance(node, dict) and key not in node and i + 1 < len(loc) and isinstance(key, str):
            continue  # a union member's tag, not a key of the data
        path.append(key)
        if isinstance(node, dict):
            node = node.get(key)
        elif isinstance(node, list) and isinstance(key, int) and 0 <= key < len(node):
            node = node[key]
        else:
            node = None
    return tuple(path)


def format_validation_error(error: pydantic.ValidationError, data: Any, source: str, *, prefix: tuple = ()) -> str:
    """One line per problem: ``source:line: field.path: message`` (``prefix``: where in ``data`` the
    validated value lies, for a part validated on its own)."""
    problems = []
    for item in error.errors(include_url=False):
        loc = _data_path(data, (*prefix, *item["loc"]))
        line = line_of(data, loc)
        field = ".".join(str(part) for part in loc) or "(top level)"
        where = f"{source}:{line}" if line else source
        problems.append(f"{where}: {field}: {item['msg']}")
    return "\n".join(problems)


def validate(model: type[ModelT], data: Any, *, source: str) -> ModelT:
    """Validate parsed data against ``model``, raising :class:`BadInputError` naming every problem."""
    try:
        return model.model_validate(data)
    except pydantic.ValidationError as exc:
        raise BadInputError(
            f"invalid {model.__name__}:\n{format_validation_error(exc, data, source)}", where=source
        ) from None


def load_model(model: type[ModelT], path: str | Path) -> ModelT:
    """Read a YAML file and validate it against ``model``."""
    return validate(model, read_yaml(path), source=str(path))
