"""Load YAML into typed pydantic models, with errors that name the file, line and field path.

YAML is read with a safe loader. A validation error becomes a :class:`~sim.errors.BadInputError`
whose message lists every problem as ``file:line: field.path: reason``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, TypeVar

import pydantic
import yaml

from sim.errors import BadInputError

ModelT = TypeVar("ModelT", bound=pydantic.BaseModel)
MAX_FILE_BYTES = 16 << 20
"""The largest YAML file read (a spec, a track, a drone): ``/dev/zero`` or a huge file is refused."""
MAX_NODES = 1_000_000
"""The most values a document may hold once every alias is expanded (a "billion laughs" bomb is tiny
as text and as parsed objects, which share the aliased nodes, but explodes when copied or validated)."""
MAX_DEPTH = 200
"""The deepest nesting of mappings and lists."""


class _LineLoader(yaml.SafeLoader):
    """A safe loader that remembers the line of every mapping key and sequence item, and refuses
    nesting deeper than MAX_DEPTH while it composes (before Python's recursion limit is reached)."""

    _depth = 0

    def compose_node(self, parent: yaml.Node | None, index: object) -> yaml.Node | None:
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark
                raise _TooDeepError(mark.line + 1)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


class _TooDeepError(Exception):
    def __init__(self, line: int) -> None:
        self.line = line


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
    """Parse a YAML file safely; mappings and lists remember their line numbers. Files above
    MAX_FILE_BYTES and text that is not UTF-8 are refused."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise BadInputError(f"cannot read file: {exc.strerror or exc}", where=str(path)) from exc
    if len(raw) > MAX_FILE_BYTES:
        raise BadInputError(f"file is larger than {MAX_FILE_BYTES >> 20} MiB: not a spec or config file", where=str(path))
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BadInputError(f"not UTF-8 text (byte {exc.start}: {raw[exc.start:exc.start + 1]!r})", where=str(path)) from None
    return parse_yaml(text, source=str(path))


def _check_size(node: yaml.Node, source: str) -> None:
    """Refuse a document deeper than MAX_DEPTH or holding more than MAX_NODES values with its aliases
    expanded; counted over the node graph (each shared node once), in time linear in the text."""
    sizes: dict[int, int] = {}
    stack: list[tuple[yaml.Node, int, bool]] = [(node, 1, False)]
    while stack:
        current, depth, children_done = stack.pop()
        key = id(current)
        if key in sizes and not children_done:
            continue
        if isinstance(current, yaml.ScalarNode):
            sizes[key] = 1
            continue
        children = ([n for pair in current.value for n in pair] if isinstance(current, yaml.MappingNode)
                    else list(current.value))
        if not children_done:
            if depth > MAX_DEPTH:
                raise BadInputError(f"nested deeper than {MAX_DEPTH} levels", where=f"{source}:{current.start_mark.line + 1}")
            sizes[key] = -1  # in progress: a node that contains itself (a recursive alias) is refused below
            stack.append((current, depth, True))
            for child in children:
                if sizes.get(id(child)) == -1:
                    raise BadInputError("a recursive alias (a node that contains itself)",
                                        where=f"{source}:{child.start_mark.line + 1}")
                if id(child) not in sizes:
                    stack.append((child, depth + 1, False))
            continue
        total = 1 + sum(sizes[id(child)] for child in children)
        if total > MAX_NODES:
            raise BadInputError(f"expands to more than {MAX_NODES:,} values (aliases expanded): an alias bomb?",
                                where=f"{source}:{current.start_mark.line + 1}")
        sizes[key] = total


_FLOW = re.compile(r"[\[\]{}]")


def _check_flow_depth(text: str, source: str) -> None:
    """Refuse flow collections (``[[[...]]]``) nested deeper than MAX_DEPTH before PyYAML's scanner,
    whose time grows with the square of the flow depth, sees them (brackets inside strings count too)."""
    depth = 0
    for match in _FLOW.finditer(text):
        depth += 1 if match.group() in "[{" else -1
        if depth > MAX_DEPTH:
            line = text.count("\n", 0, match.start()) + 1
            raise BadInputError(f"nested deeper than {MAX_DEPTH} levels", where=f"{source}:{line}")


def parse_yaml(text: str, *, source: str = "<string>") -> Any:
    """Parse YAML text safely; a syntax error names the source and line. Documents that nest
    deeper than MAX_DEPTH or expand (aliases included) to more than MAX_NODES values are refused."""
    _check_flow_depth(text, source)
    loader = _LineLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_size(node, source)
        return loader.construct_document(node)
    except _TooDeepError as exc:
        raise BadInputError(f"nested deeper than {MAX_DEPTH} levels", where=f"{source}:{exc.line}") from None
    except RecursionError:
        raise BadInputError(f"nested too deeply (more than {MAX_DEPTH} levels)", where=source) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = f":{mark.line + 1}" if mark is not None else ""
        raise BadInputError(f"YAML syntax error: {exc.problem or exc}", where=f"{source}{line}") from exc
    except yaml.YAMLError as exc:
        raise BadInputError(f"YAML error: {exc}", where=source) from exc
    except _DuplicateKeyError as exc:
        raise BadInputError(f"duplicate key {exc.key!r}", where=f"{source}:{exc.line}") from None
    finally:
        loader.dispose()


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


def _message(item: dict) -> str:
    """Pydantic's message without its own prefixes ("Value error, ..." for our validators' errors)."""
    message = item["msg"]
    for prefix in ("Value error, ", "Assertion failed, "):
        message = message.removeprefix(prefix)
    return message


def format_validation_error(error: pydantic.ValidationError, data: Any, source: str, *, prefix: tuple = ()) -> str:
    """One line per problem: ``source:line: field.path: message`` (``prefix``: where in ``data`` the
    validated value lies, for a part validated on its own)."""
    problems = []
    for item in error.errors(include_url=False):
        loc = _data_path(data, (*prefix, *item["loc"]))
        line = line_of(data, loc)
        field = ".".join(str(part) for part in loc) or "(top level)"
        where = f"{source}:{line}" if line else source
        problems.append(f"{where}: {field}: {_message(item)}")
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
