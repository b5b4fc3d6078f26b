"""Reading a YAML or JSON document a user wrote, within bounds: one loader for every reader.

Calibration YAML, ``deploy.yaml``, a bundle's ``manifest.json`` and the pairs file all come from
users, so a hostile file must end in one short :class:`DocumentError`, never in a traceback, a
RecursionError or gigabytes of memory. The bounds:

- size: the file is read with :func:`core.files.read_regular_file` (a regular file, at most
  ``max_bytes``), then decoded as strict UTF-8;
- depth: no document nests deeper than :data:`MAX_DEPTH` (Python's recursion limit is reached by
  the parsers and by whatever walks the result long before the file is large);
- alias expansion (YAML): the document, every alias counted as the collection it stands for, has at
  most :data:`MAX_YAML_NODES` nodes, and no alias refers to the collection it is inside;
- duplicate keys (YAML): refused, naming the key and its lines (PyYAML would keep the last one);
- messages: one line, quoting at most :data:`MAX_QUOTED_CHARS` of the input.

YAML is parsed by PyYAML's safe loader only (tags such as ``!!python/object`` are refused, never
run); JSON by ``pydantic_core.from_json``, which has its own nesting limit instead of recursing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic_core import from_json

from dinoreg_edge.core.files import FileProblem, read_regular_file
from dinoreg_edge.errors import InputError

#: Largest document read, in bytes. A deploy.yaml, a calibration file or a manifest is a few
#: kilobytes; 16 MiB leaves room for generated files with long comments or lists.
MAX_DOCUMENT_BYTES = 16 * 1024 * 1024
#: Deepest nesting of lists / mappings. The package's documents are at most ~6 levels deep (a
#: manifest's model config, a pairs file's 4x4 rows); 64 stays far below Python's recursion limit.
MAX_DEPTH = 64
#: Most YAML nodes once aliases are expanded. A calibration or deploy file has tens to hundreds; an
#: alias bomb (8 levels of 9 aliases, under 1 KB) has 43 million, which a message or numpy expands.
MAX_YAML_NODES = 100_000
#: Most characters of the input a message quotes (a tag, a key, a parser's view of the problem).
MAX_QUOTED_CHARS = 200


class DocumentError(InputError):
    """A document that was not read: ``str()`` is ``"<source>: <detail>"``.

    ``kind``: 'unreadable' (missing, not a regular file, too large, not UTF-8), 'syntax' (not valid
    YAML / JSON, or a tag the safe loader refuses) or 'limit' (too deep, too many nodes, a duplicate
    key), so a caller can word its own error around ``detail``.
    """

    def __init__(self, source: Any, detail: str, kind: str) -> None:
        super().__init__(f"{source}: {detail}")
        self.source, self.detail, self.kind = source, detail, kind


def shorten(text: str, limit: int = MAX_QUOTED_CHARS) -> str:
    """``text`` on one line, at most ``limit`` characters (``...`` where it was cut)."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def read_text(path: str | Path, max_bytes: int = MAX_DOCUMENT_BYTES) -> str:
    """A text file as strict UTF-8 (ASCII is UTF-8), at most ``max_bytes`` bytes."""
    try:
        data = read_regular_file(path, max_bytes=max_bytes)
    except FileProblem as problem:
        raise DocumentError(path, _file_problem(problem, max_bytes), "unreadable") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        detail = f"not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}); binary, or another encoding?"
        raise DocumentError(path, detail, "unreadable") from None


def _file_problem(problem: FileProblem, max_bytes: int) -> str:
    if problem.kind == "missing":
        return "file not found"
    if problem.kind == "not_regular":
        return f"is {problem.detail}, not a regular file"
    if problem.kind == "too_large":
        return f"{problem.detail}, larger than the {max_bytes} bytes a document may have"
    return f"cannot read file ({problem.detail})"


def load_yaml(path: str | Path, max_bytes: int = MAX_DOCUMENT_BYTES) -> Any:
    """The YAML document of a file (see the module docstring for the bounds)."""
    return parse_yaml(read_text(path, max_bytes), path)


def parse_yaml(text: str, source: Any) -> Any:
    """The YAML document of ``text``; errors name ``source`` (a path) and the line."""
    loader = _BoundedLoader(text)
    try:
        return loader.get_single_data()
    except _LimitError as exc:
        raise DocumentError(source, str(exc), "limit") from None
    except yaml.YAMLError as exc:
        raise DocumentError(source, f"not valid YAML: {_yaml_problem(exc)}", "syntax") from None
    finally:
        loader.dispose()


def _where(mark: Any) -> str:
    return f"line {mark.line + 1}, column {mark.column + 1}"


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """A PyYAML error on one line: what went wrong and where, without the quoted snippet."""
    if not isinstance(exc, yaml.MarkedYAMLError):
        return shorten(str(exc))
    parts = []
    if exc.context:
        parts.append(shorten(exc.context) + (f" ({_where(exc.context_mark)})" if exc.context_mark else ""))
    if exc.problem:
        parts.append(shorten(exc.problem) + (f" ({_where(exc.problem_mark)})" if exc.problem_mark else ""))
    return ", ".join(parts) or shorten(str(exc))


class _LimitError(yaml.YAMLError):
    """A bound of this module was passed (its message is the detail)."""


class _BoundedLoader(yaml.SafeLoader):
    """PyYAML's safe loader that measures what it composes: depth, size with aliases expanded, keys."""

    def __init__(self, text: str) -> None:
        super().__init__(text)
        self._depth = 0
        self._measured: dict[int, tuple[int, int]] = {}  # id(node) -> (nodes, height), aliases expanded

    def compose_node(self, parent: Any, index: Any) -> Any:
        mark = self.peek_event().start_mark
        if self.check_event(yaml.AliasEvent):
            node = super().compose_node(parent, index)
            if id(node) not in self._measured:
                raise _LimitError(f"an alias refers to the collection it is inside ({_where(mark)})")
            self._check(self._measured[id(node)], mark)
            return node
        self._depth += 1
        if self._depth > MAX_DEPTH:
            raise _LimitError(f"nested deeper than {MAX_DEPTH} levels ({_where(mark)})")
        node = super().compose_node(parent, index)
        self._depth -= 1
        children = [self._measured[id(c)] for c in _children(node)]
        measure = (1 + sum(n for n, _ in children), 1 + max((h for _, h in children), default=0))
        self._measured[id(node)] = measure
        self._check(measure, mark)
        return node

    def _check(self, measure: tuple[int, int], mark: Any) -> None:
        nodes, height = measure
        if self._depth + height > MAX_DEPTH:  # an alias can put a deep collection deeper still
            raise _LimitError(f"nested deeper than {MAX_DEPTH} levels once aliases are expanded ({_where(mark)})")
        if nodes > MAX_YAML_NODES:
            raise _LimitError(f"its aliases expand it past {MAX_YAML_NODES} values ({_where(mark)}); an alias bomb?")

    def compose_mapping_node(self, anchor: Any) -> Any:
        node = super().compose_mapping_node(anchor)
        first: dict[tuple[str, str], Any] = {}
        for key, _ in node.value:
            if isinstance(key, yaml.ScalarNode):
                seen = first.setdefault((key.tag, key.value), key)
                if seen is not key:
                    raise _LimitError(
                        f"duplicate key {shorten(repr(key.value))} on line {key.start_mark.line + 1} "
                        f"(first on line {seen.start_mark.line + 1}); a key may appear once in a mapping"
                    )
        return node


def _children(node: Any) -> list[Any]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def load_json(path: str | Path, max_bytes: int = MAX_DOCUMENT_BYTES) -> Any:
    """The JSON document of a file, at most ``max_bytes`` bytes and :data:`MAX_DEPTH` levels deep."""
    text = read_text(path, max_bytes)
    try:
        doc = from_json(text)
    except ValueError as exc:
        problem = shorten(str(exc))
        if problem.startswith("recursion limit exceeded"):  # from_json's own limit, above MAX_DEPTH
            raise DocumentError(path, f"nested deeper than {MAX_DEPTH} levels", "limit") from None
        raise DocumentError(path, f"not valid JSON ({problem})", "syntax") from None
    if _depth(doc) > MAX_DEPTH:
        raise DocumentError(path, f"nested deeper than {MAX_DEPTH} levels", "limit")
    return doc


def _depth(doc: Any) -> int:
    """How deep lists and dicts nest in ``doc`` (a scalar is 0), without recursing."""
    deepest, stack = 0, [(doc, 1)]
    while stack:
        value, depth = stack.pop()
        children = value.values() if isinstance(value, dict) else value if isinstance(value, list) else None
        if children is None:
            continue
        deepest = max(deepest, depth)
        if depth <= MAX_DEPTH:  # one level past the bound is enough to refuse
            stack.extend((c, depth + 1) for c in children)
    return deepest
