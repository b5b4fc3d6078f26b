"""The package's layers as a per-package allow-list (README "Architecture", docs/design.md "Layers").

:data:`ALLOWED` says, for every package, which other ``dinoreg_edge`` packages it may import. An AST
walk reads every ``import`` / ``from ... import`` of every module at any depth (an import inside a
function is still a dependency), relative imports resolved to absolute ones, and fails naming the
file, line and edge of each import the list does not allow. The same list governs strings that name
modules (registries whose values are module paths, ``importlib.import_module`` calls, the lazy
public API map): each must name a module that exists, and one its holder's package may import.
Neither the modules of one package (module-level imports) nor the packages import in a cycle, and
the edge packages never import torch, not even lazily.

``python tests/test_layers.py`` prints the current graph, the registry strings and the lazy imports
that stand in for a cyclic module-level import.
"""

from __future__ import annotations

import ast
import functools
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]  # the repository root is the dinoreg_edge package
PACKAGE = "dinoreg_edge"
SKIP_DIRS = {"tests", ".venv", ".git", "build", "dist", "models", "scripts", ".ci"}

# Lowest first: the README's Architecture table (checked below). ALLOWED only ever points down it.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("base", ("errors", "version", "telemetry")),
    ("core", ("core",)),
    ("calib", ("calib",)),
    ("data", ("data",)),
    ("devices", ("devices",)),
    ("runtime", ("runtime",)),
    ("model", ("model",)),
    ("export", ("export", "quantize")),
    ("app", ("app",)),
    ("adapt", ("adapt",)),
    ("bench", ("bench",)),
    ("cli", ("cli",)),
    ("api", ("__init__",)),
)
RANK = {unit: rank for rank, (_, units) in enumerate(LAYERS) for unit in units}

BASE = frozenset({"errors", "telemetry", "version"})
EDGE = frozenset({"core", "calib", "data", "devices", "runtime"})  # what an edge box runs: torch-free
TORCH_SIDE = frozenset({"model", "export", "quantize"})

# package -> the other packages it may import (its own package is always allowed). The intended
# layering, not today's graph widened to fit: an import outside it fails, naming file, line and edge.
ALLOWED: dict[str, frozenset[str]] = {
    # the base modules are leaves: they import nothing of the package
    "errors": frozenset(),
    "telemetry": frozenset(),
    "version": frozenset(),
    "core": BASE,
    "calib": BASE | {"core"},
    # the pairs file, scan layouts, TUM (its published cameras are calib.Camera)
    "data": BASE | {"core", "calib"},
    # replay readers and the recorder read and write data's scan layouts (3DMatch, TUM)
    "devices": BASE | {"core", "calib", "data"},
    # torch-free inference: frames come in as arrays and a calib.Camera, never via devices or data
    "runtime": BASE | {"core", "calib"},
    # the reference model: runtime's preprocessing, data's pairs and synthetic training rooms
    "model": BASE | {"core", "calib", "data", "devices", "runtime"},
    "export": BASE | {"core", "calib", "data", "devices", "runtime", "model"},
    "quantize": BASE | {"core", "calib", "data", "devices", "runtime"},
    # the application loop; export only for the on-demand 'untrained:' bundle (lazy, torch optional)
    "app": BASE | {"core", "calib", "data", "devices", "runtime", "export"},
    # learning a site from a recording: the runtime's tracker, then training, export and quantization
    "adapt": BASE | EDGE | TORCH_SIDE | {"app"},
    # the measuring layer consumes everything below the command line
    "bench": BASE | EDGE | TORCH_SIDE | {"app", "adapt"},
    "cli": BASE | EDGE | TORCH_SIDE | {"app", "adapt", "bench"},
    # the public API: the names it re-exports lazily (its _EXPORTS map)
    "__init__": BASE | {"calib", "devices", "runtime"},
}

# Imports in runtime/ or app/ that break ALLOWED and cannot be fixed here (those files are being
# refactored elsewhere): (file, imported module). This set only shrinks: an entry whose import is
# gone fails test_known_violations_only_shrink until it is removed. Empty today.
KNOWN_VIOLATIONS: frozenset[tuple[str, str]] = frozenset()

TORCH = frozenset({"torch", "torchvision", "transformers"})  # transformers imports torch
MODULE_PATH = re.compile(r"dinoreg_edge(?:\.\w+)+(?::\w+)?")


# ---------------------------------------------------------------------------------------- the scan
@dataclass(frozen=True)
class Import:
    file: str  # relative to the package root, posix
    line: int
    module: str  # absolute dotted name: a module file of the package where one matches, else as written
    text: str
    lazy: bool  # inside a function or lambda: runs when called, not at import time
    typing_only: bool  # under ``if TYPE_CHECKING:``


@dataclass(frozen=True)
class RegistryString:
    file: str
    line: int
    text: str  # the string as written (an f-string resolved)
    module: str
    attribute: str | None  # "module:attribute", a lazy map's key, or import_module(...).attribute
    kind: str


@dataclass
class Scan:
    root: Path
    modules: dict[str, str] = field(default_factory=dict)  # dotted module name -> relative file
    defined: dict[str, set[str]] = field(default_factory=dict)  # module -> its top-level names
    imports: list[Import] = field(default_factory=list)  # every import (external ones too)
    strings: list[RegistryString] = field(default_factory=list)
    dynamic: list[str] = field(default_factory=list)  # import_module calls whose target is a variable
    unresolved: list[str] = field(default_factory=list)  # import_module f-strings no registry resolves

    def package_imports(self) -> Iterator[Import]:
        return (i for i in self.imports if i.module == PACKAGE or i.module.startswith(PACKAGE + "."))


def unit_of_file(relative: str) -> str:
    """``calib/formats/kitti.py`` -> ``calib``; ``errors.py`` -> ``errors``; ``__init__.py`` -> ``__init__``."""
    parts = relative.split("/")
    return parts[0] if len(parts) > 1 else parts[0].removesuffix(".py")


def unit_of_module(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _module_name(relative: Path) -> str:
    parts = [PACKAGE, *relative.with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*.py") if not set(p.relative_to(root).parts[:-1]) & SKIP_DIRS and p.is_file())


def _top_level_names(tree: ast.Module) -> set[str]:
    names: set[str] = set()
    stack: list[ast.stmt] = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            for target in node.targets if isinstance(node, ast.Assign) else [node.target]:
                names |= {n.id for n in ast.walk(target) if isinstance(n, ast.Name)}
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
        elif isinstance(node, (ast.If, ast.Try, ast.With)):
            stack += [*node.body, *getattr(node, "orelse", []), *getattr(node, "finalbody", [])]
            stack += [s for h in getattr(node, "handlers", []) for s in h.body]
    return names


def _is_type_checking(node: ast.AST) -> bool:
    test = node.test if isinstance(node, ast.If) else None
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


class _ModuleWalker:
    """One module's imports and module-naming strings."""

    def __init__(self, scan: Scan, relative: str, module: str, source: str, tree: ast.Module) -> None:
        self.scan, self.relative, self.module, self.source, self.tree = scan, relative, module, source, tree
        self.lines = source.splitlines()
        is_package = relative.endswith("__init__.py")
        self.package = module.split(".") if is_package else module.split(".")[:-1]
        self.constants = {  # module-level NAME = "string": what an f-string may interpolate
            t.id: n.value.value
            for n in tree.body
            if isinstance(n, ast.Assign) and isinstance(n.value, ast.Constant) and isinstance(n.value.value, str)
            for t in n.targets
            if isinstance(t, ast.Name)
        }
        self.dicts = {  # module-level NAME = {...} (annotated or not): registries a loop may read
            t.id: n.value
            for n in tree.body
            if isinstance(n, (ast.Assign, ast.AnnAssign)) and isinstance(n.value, ast.Dict)
            for t in (n.targets if isinstance(n, ast.Assign) else [n.target])
            if isinstance(t, ast.Name)
        }

    def segment(self, node: ast.AST) -> str:
        """The node's source text on one line (ast.get_source_segment re-splits the file per call: slow)."""
        first, last = node.lineno - 1, node.end_lineno - 1
        lines = [line.encode() for line in self.lines[first : last + 1]]  # offsets count UTF-8 bytes
        lines[-1] = lines[-1][: node.end_col_offset]
        lines[0] = lines[0][node.col_offset :]
        return " ".join(line.decode().strip() for line in lines)

    # ------------------------------------------------------------------ imports
    def _resolve(self, node: ast.ImportFrom) -> str | None:
        if not node.level:
            return node.module or ""
        if node.level > len(self.package):
            return None
        base = self.package[: len(self.package) - node.level + 1]
        return ".".join(base + ([node.module] if node.module else []))

    def _add_import(self, node: ast.Import | ast.ImportFrom, lazy: bool, typing_only: bool) -> None:
        text = self.segment(node)
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            base = self._resolve(node)
            if base is None:
                return
            # ``from pkg import sub`` imports the module pkg.sub where there is one (or, from the
            # package itself, a package of LAYERS), else names defined in pkg
            targets = [
                f"{base}.{a.name}"
                if f"{base}.{a.name}" in self.scan.modules or (base == PACKAGE and a.name in RANK)
                else base
                for a in node.names
            ]
        for target in dict.fromkeys(targets):
            self.scan.imports.append(Import(self.relative, node.lineno, target, text, lazy, typing_only))

    # ------------------------------------------------------------------ strings
    def _value(self, node: ast.AST) -> tuple[str | None, str]:
        """(the whole string or None, its constant prefix) of a str constant or an f-string."""
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            return node.value, node.value
        if not isinstance(node, ast.JoinedStr):
            return None, ""
        out, whole = "", True
        for part in node.values:
            if isinstance(part, ast.Constant):
                piece = str(part.value)
            elif isinstance(part, ast.FormattedValue) and isinstance(part.value, ast.Name):
                piece = self.constants.get(part.value.id)
            else:
                piece = None
            if piece is None:
                whole = False
                break
            out += piece
        return (out if whole else None), out

    def _add_string(self, node: ast.AST, text: str, attribute: str | None, kind: str) -> None:
        module, _, attr = text.partition(":")
        self.scan.strings.append(RegistryString(self.relative, node.lineno, text, module, attr or attribute, kind))

    def _loop_values(self, node: ast.JoinedStr, loops: list[ast.For]) -> list[str] | None:
        """The strings an f-string ``prefix{name}suffix`` takes when ``name`` runs over a registry dict."""
        names = [p.value.id for p in node.values if isinstance(p, ast.FormattedValue) and isinstance(p.value, ast.Name)]
        if len(names) != 1 or names[0] in self.constants:
            return None
        for loop in reversed(loops):
            it, target = loop.iter, loop.target
            method = None
            if isinstance(it, ast.Call) and isinstance(it.func, ast.Attribute) and not it.args:
                method, it = it.func.attr, it.func.value
            registry = self.dicts.get(it.id) if isinstance(it, ast.Name) else None
            if registry is None or method not in (None, "keys", "values", "items"):
                continue
            if method == "items" and isinstance(target, ast.Tuple) and len(target.elts) == 2:
                slot = {e.id: i for i, e in enumerate(target.elts) if isinstance(e, ast.Name)}.get(names[0])
                column = None if slot is None else (registry.keys, registry.values)[slot]
            elif isinstance(target, ast.Name) and target.id == names[0]:
                column = registry.values if method == "values" else registry.keys
            else:
                continue
            if column is None or not all(isinstance(v, ast.Constant) and isinstance(v.value, str) for v in column):
                return None
            values = []
            for v in column:
                pieces = [v.value if isinstance(p, ast.FormattedValue) else str(p.value) for p in node.values]
                values.append("".join(pieces))
            return values
        return None

    def _import_module_call(
        self, node: ast.Call, parent: ast.AST | None, loops: list[ast.For], lazy: bool, typing_only: bool
    ) -> None:
        if not node.args:
            return
        arg = node.args[0]
        attribute = parent.attr if isinstance(parent, ast.Attribute) and parent.value is node else None
        whole, prefix = self._value(arg)
        where = f"{self.relative}:{node.lineno}"
        if whole is not None and not whole.startswith(PACKAGE + "."):
            # an outside module by name (``import_module("torch")``): an import like any other
            text = self.segment(node)
            self.scan.imports.append(Import(self.relative, node.lineno, whole, text, lazy, typing_only))
        elif whole is not None:
            self._add_string(
                arg, whole + (f":{attribute}" if attribute and ":" not in whole else ""), None, "import_module"
            )
        elif isinstance(arg, ast.JoinedStr) and (values := self._loop_values(arg, loops)) is not None:
            for value in values:
                self._add_string(
                    arg, value + (f":{attribute}" if attribute else ""), None, "import_module over a registry"
                )
        elif prefix:
            # no registry resolves it: at least the package its constant prefix names must be allowed
            self.scan.unresolved.append(f"{where}: {self.segment(arg)}")
            if prefix.startswith(PACKAGE + "."):
                self._add_string(arg, prefix.rstrip("."), None, "import_module prefix")
        else:
            self.scan.dynamic.append(f"{where}: import_module({self.segment(arg)})")

    # ------------------------------------------------------------------ the walk
    def walk(self) -> None:
        self._walk(self.tree, None, lazy=False, typing_only=False, loops=[])

    def _walk(self, node: ast.AST, parent: ast.AST | None, lazy: bool, typing_only: bool, loops: list[ast.For]) -> None:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            self._add_import(node, lazy, typing_only)
            return
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
            return  # a docstring
        if isinstance(node, ast.Call):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
            if name == "import_module":
                self._import_module_call(node, parent, loops, lazy, typing_only)
                return
            if name == "getLogger":
                return  # logger names are dotted like modules but name none
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values, strict=True):
                whole, _ = self._value(value) if value is not None else (None, "")
                is_name = isinstance(key, ast.Constant) and isinstance(key.value, str) and key.value.isidentifier()
                if whole and MODULE_PATH.fullmatch(whole) and ":" not in whole and is_name:
                    # the lazy ``__getattr__`` pattern: {"Registrar": "dinoreg_edge.runtime.pipeline"}
                    self._add_string(value, whole, key.value, "lazy attribute map")
                    continue
                if key is not None:
                    self._walk(key, node, lazy, typing_only, loops)
                self._walk(value, node, lazy, typing_only, loops)
            return
        if isinstance(node, (ast.Constant, ast.JoinedStr)):
            whole, _ = self._value(node)
            if whole and MODULE_PATH.fullmatch(whole):
                self._add_string(node, whole, None, "module path string")
            return
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            lazy = True
        if isinstance(node, ast.For):
            loops = [*loops, node]
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.body:
                self._walk(child, node, lazy, True, loops)
            for child in node.orelse:
                self._walk(child, node, lazy, typing_only, loops)
            return
        for child in ast.iter_child_nodes(node):
            self._walk(child, node, lazy, typing_only, loops)


def scan(root: Path) -> Scan:
    result = Scan(root)
    parsed = []
    for path in _files(root):
        relative = path.relative_to(root)
        source = path.read_text()
        tree = ast.parse(source, str(relative))
        module = _module_name(relative)
        result.modules[module] = relative.as_posix()
        result.defined[module] = _top_level_names(tree)
        parsed.append((relative.as_posix(), module, source, tree))
    for relative, module, source, tree in parsed:
        _ModuleWalker(result, relative, module, source, tree).walk()
    return result


@functools.lru_cache(maxsize=1)
def repository_scan() -> Scan:
    return scan(ROOT)


# ---------------------------------------------------------------------------------------- checks
def _edge_allowed(unit: str, target: str, allowed: dict[str, frozenset[str]]) -> bool:
    return target == unit or target in allowed.get(unit, frozenset())


def _why(unit: str, target: str, allowed: dict[str, frozenset[str]]) -> str:
    if unit not in allowed:
        return f"{unit} is not in ALLOWED"
    if target not in allowed:
        return f"dinoreg_edge.{target} is no package of ALLOWED"
    return f"{unit} -> {target}: not in ALLOWED['{unit}'] = {{{', '.join(sorted(allowed[unit]))}}}"


def layer_violations(
    s: Scan, allowed: dict[str, frozenset[str]] = ALLOWED, known: Iterable[tuple[str, str]] = KNOWN_VIOLATIONS
) -> list[str]:
    """``file:line: import  (edge)`` for every package import ALLOWED does not allow (known ones aside)."""
    known = set(known)
    problems = [
        f"{f}: its package {unit_of_file(f)} is not in ALLOWED"
        for f in s.modules.values()
        if unit_of_file(f) not in allowed
    ]
    for imp in s.package_imports():
        unit, target = unit_of_file(imp.file), unit_of_module(imp.module)
        if _edge_allowed(unit, target, allowed) or (imp.file, imp.module) in known or unit not in allowed:
            continue
        lazy = " [lazy]" if imp.lazy else ""
        problems.append(f"{imp.file}:{imp.line}: {imp.text}{lazy}  ({_why(unit, target, allowed)})")
    return problems


def stale_known_violations(
    s: Scan, allowed: dict[str, frozenset[str]] = ALLOWED, known: Iterable[tuple[str, str]] = KNOWN_VIOLATIONS
) -> list[str]:
    """Entries of the known set that no longer break the list (or are outside runtime/ and app/)."""
    present = {
        (i.file, i.module)
        for i in s.package_imports()
        if not _edge_allowed(unit_of_file(i.file), unit_of_module(i.module), allowed)
    }
    known = set(known)
    out = [f"{f} -> {m}: fixed, remove it from KNOWN_VIOLATIONS" for f, m in sorted(known - present)]
    outside = sorted((f, m) for f, m in known if unit_of_file(f) not in ("runtime", "app"))
    return out + [f"{f} -> {m}: only runtime/ and app/ may hold known violations" for f, m in outside]


def registry_problems(s: Scan, allowed: dict[str, frozenset[str]] = ALLOWED) -> list[str]:
    """Module-naming strings whose module (or attribute) does not exist, or whose holder may not import it."""
    problems = []
    for r in s.strings:
        where = f"{r.file}:{r.line}: {r.text!r} ({r.kind})"
        if r.module not in s.modules:
            problems.append(f"{where}: no module {r.module} (no {r.module.replace('.', '/')[len(PACKAGE) + 1 :]}.py)")
            continue
        if r.attribute and r.attribute not in s.defined[r.module]:
            problems.append(f"{where}: {r.module} ({s.modules[r.module]}) defines no {r.attribute}")
        unit, target = unit_of_file(r.file), unit_of_module(r.module)
        if not _edge_allowed(unit, target, allowed):
            problems.append(f"{where}: {_why(unit, target, allowed)}")
    return problems


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component with more than one node, as one cycle through it (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    out = []
    for component in components:  # one concrete cycle through the component's first node
        members, start = set(component), component[0]
        paths = {start: [start]}
        frontier = [start]
        while frontier and start not in {w for v in frontier for w in graph[v]}:
            nxt = []
            for v in frontier:
                for w in sorted(graph[v] & members):
                    if w not in paths:
                        paths[w] = [*paths[v], w]
                        nxt.append(w)
            frontier = nxt
        last = next(v for v in frontier if start in graph[v])
        out.append([*paths[last], start])
    return sorted(out)


def _module_graph(s: Scan) -> tuple[dict[str, set[str]], dict[tuple[str, str], Import]]:
    graph: dict[str, set[str]] = {m: set() for m in s.modules}
    where: dict[tuple[str, str], Import] = {}
    by_file = {f: m for m, f in s.modules.items()}
    for imp in s.package_imports():
        source = by_file[imp.file]
        if imp.lazy or imp.typing_only or imp.module not in s.modules or imp.module == source:
            continue
        if unit_of_module(source) == unit_of_module(imp.module):
            graph[source].add(imp.module)
            where.setdefault((source, imp.module), imp)
    return graph, where


def module_cycles(s: Scan) -> list[str]:
    """Cycles of module-level imports between the modules of one package (each edge with file:line)."""
    graph, where = _module_graph(s)
    return [
        " -> ".join(cycle)
        + "  ["
        + ", ".join(f"{where[a, b].file}:{where[a, b].line}" for a, b in zip(cycle, cycle[1:]))
        + "]"
        for cycle in _cycles(graph)
    ]


def lazy_cycle_breakers(s: Scan) -> list[str]:
    """Function-level imports inside one package that would close a cycle if they ran at module level."""
    graph, _ = _module_graph(s)
    by_file = {f: m for m, f in s.modules.items()}

    def reaches(a: str, b: str) -> bool:
        seen, todo = {a}, [a]
        while todo:
            v = todo.pop()
            if v == b:
                return True
            fresh = graph[v] - seen
            seen |= fresh
            todo += fresh
        return False

    out = []
    for imp in s.package_imports():
        source = by_file[imp.file]
        same = imp.module in s.modules and unit_of_module(source) == unit_of_module(imp.module)
        if imp.lazy and same and imp.module != source and reaches(imp.module, source):
            out.append(f"{imp.file}:{imp.line}: {imp.text}  ({imp.module} imports {source} back at module level)")
    return out


def package_graph(s: Scan) -> dict[str, set[str]]:
    """Package -> the packages it imports (any depth, lazy and typing-only imports included)."""
    graph: dict[str, set[str]] = {unit_of_file(f): set() for f in s.modules.values()}
    for imp in s.package_imports():
        unit, target = unit_of_file(imp.file), unit_of_module(imp.module)
        if target != unit:
            graph[unit].add(target)
            graph.setdefault(target, set())
    return graph


def package_cycles(s: Scan) -> list[str]:
    graph = package_graph(s)
    edges: dict[tuple[str, str], Import] = {}
    for imp in s.package_imports():
        edges.setdefault((unit_of_file(imp.file), unit_of_module(imp.module)), imp)
    return [
        " -> ".join(cycle)
        + "  ["
        + ", ".join(f"{edges[a, b].file}:{edges[a, b].line}" for a, b in zip(cycle, cycle[1:]))
        + "]"
        for cycle in _cycles(graph)
    ]


def torch_imports(s: Scan, packages: Iterable[str] = EDGE) -> list[str]:
    packages = set(packages)
    out = [
        f"{i.file}:{i.line}: {i.text}" + (" [lazy]" if i.lazy else "")
        for i in s.imports
        if unit_of_file(i.file) in packages and i.module.split(".")[0] in TORCH
    ]
    return out


# ---------------------------------------------------------------------------------------- the repository
def test_every_package_imports_only_what_it_is_allowed() -> None:
    problems = layer_violations(repository_scan())
    assert not problems, "imports outside ALLOWED (fix the import, or the layering on purpose):\n" + "\n".join(problems)


def test_known_violations_only_shrink() -> None:
    stale = stale_known_violations(repository_scan())
    assert not stale, "KNOWN_VIOLATIONS:\n" + "\n".join(stale)


def test_registry_strings_name_modules_that_exist_and_are_allowed() -> None:
    s = repository_scan()
    problems = registry_problems(s)
    assert not problems, "module-naming strings:\n" + "\n".join(problems)
    # the finder sees the registries it is meant to see (the command, source and public API maps)
    found = {(r.module, r.attribute) for r in s.strings}
    for expected in [
        ("dinoreg_edge.cli.demo", None),  # the module (its ``command``, or ``app`` for a command group)
        ("dinoreg_edge.cli.bench.trajectory", None),
        ("dinoreg_edge.devices.replay.tum", "TUMSource"),
        ("dinoreg_edge.devices.oak", "OakSource"),
        ("dinoreg_edge.runtime.stream", "StreamRegistrar"),
        ("dinoreg_edge.calib.formats", "load_calibration"),
    ]:
        assert expected in found, f"{expected} not found among {sorted(found, key=str)}"
    assert not s.unresolved, f"import_module f-strings that no registry resolves: {s.unresolved}"


def test_no_module_level_import_cycle_inside_a_package() -> None:
    cycles = module_cycles(repository_scan())
    assert not cycles, "module-level import cycles (make one import lazy, or move the shared part down):\n" + "\n".join(
        cycles
    )


def test_no_import_cycle_between_packages() -> None:
    cycles = package_cycles(repository_scan())
    assert not cycles, "packages importing one another:\n" + "\n".join(cycles)


def test_edge_packages_never_import_torch_not_even_lazily() -> None:
    """test_torch_free.py imports them with torch blocked; this also sees the imports inside functions."""
    found = torch_imports(repository_scan())
    assert not found, f"torch in {', '.join(sorted(EDGE))}:\n" + "\n".join(found)


def test_allow_list_runs_down_the_readme_layers() -> None:
    """ALLOWED covers every package of LAYERS and points only to lower layers (so it has no cycle)."""
    assert set(ALLOWED) == set(RANK), f"ALLOWED {sorted(ALLOWED)} != the layers' packages {sorted(RANK)}"
    upward = [
        f"{unit} -> {target}"
        for unit, targets in ALLOWED.items()
        for target in targets
        if target not in RANK or RANK[target] >= RANK[unit]
    ]
    assert not upward, f"ALLOWED points up or sideways in LAYERS: {upward}"
    assert {f for f, _ in KNOWN_VIOLATIONS} <= {f for f in repository_scan().modules.values()}


def test_readme_architecture_table_matches_the_layers() -> None:
    """The README's layer table is the living copy of LAYERS (same layers, same order, same packages)."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Architecture", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if re.match(r"^\| \d+ \|", line)]
    table = []
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        packages = tuple(re.findall(r"`([\w_]+)(?:/|\.py)?`", cells[2]))
        table.append((cells[1], packages))
    expected = [(name, tuple("__init__.py" if u == "__init__" else u for u in units)) for name, units in LAYERS]
    table = [(name, tuple("__init__.py" if p == "__init__" else p for p in pkgs)) for name, pkgs in table]
    assert table == expected, f"README Architecture table {table} != LAYERS {expected}"
    assert "ALLOWED" in section, "the README's Architecture section names the allow-list (tests/test_layers.py ALLOWED)"


def test_only_the_command_line_imports_typer() -> None:
    """Command-line declarations live in cli/ alone: the layers below are libraries a script can call."""
    s = repository_scan()
    offenders = [
        f"{i.file}:{i.line}" for i in s.imports if i.module.split(".")[0] == "typer" and unit_of_file(i.file) != "cli"
    ]
    assert not offenders, f"typer imported outside cli/: {offenders}"


# ---------------------------------------------------------------------------------------- each check can fail
def _tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root


@pytest.mark.parametrize(
    "planted, edge",
    [
        ("from dinoreg_edge.runtime.bundle import Bundle\n", "calib -> runtime"),
        ("def lazy():\n    from dinoreg_edge.bench import metrics\n", "calib -> bench"),
        ("from ...runtime import bundle\n", "calib -> runtime"),
        ("from ... import data\n", "calib -> data"),
        ("import dinoreg_edge\n", "calib -> __init__"),
        ("import dinoreg_edge.devices.base\n", "calib -> devices"),
    ],
)
def test_a_planted_forbidden_import_is_caught(tmp_path: Path, planted: str, edge: str) -> None:
    root = _tree(
        tmp_path,
        {
            "__init__.py": "",
            "errors.py": "",
            "calib/__init__.py": "from dinoreg_edge.errors import InputError\nfrom . import formats\n",
            "calib/formats/__init__.py": "from ..camera import Camera\nfrom ... import errors\n",
            "calib/camera.py": "from dinoreg_edge.core import transforms\n",
            "core/transforms.py": "",
            "runtime/bundle.py": "from dinoreg_edge.calib import camera\n",
            "calib/formats/bad.py": "import numpy\n" + planted,
        },
    )
    problems = layer_violations(scan(root))
    line = 1 + planted.count("\n")
    assert len(problems) == 1, problems
    assert problems[0].startswith(f"calib/formats/bad.py:{line}: ") and edge in problems[0], problems


def test_known_violations_are_skipped_and_must_shrink(tmp_path: Path) -> None:
    root = _tree(tmp_path, {"runtime/a.py": "def f():\n    from dinoreg_edge.data import pairs\n", "data/pairs.py": ""})
    s = scan(root)
    assert layer_violations(s) == ["runtime/a.py:2: from dinoreg_edge.data import pairs [lazy]  " + ALLOWED_MSG], (
        layer_violations(s)
    )
    known = {("runtime/a.py", "dinoreg_edge.data.pairs")}
    assert layer_violations(s, known=known) == [] and stale_known_violations(s, known=known) == []
    gone = known | {("app/b.py", "dinoreg_edge.bench.x")}
    assert stale_known_violations(s, known=gone) == [
        "app/b.py -> dinoreg_edge.bench.x: fixed, remove it from KNOWN_VIOLATIONS"
    ]
    outside = {("core/c.py", "dinoreg_edge.bench.x")}
    assert any("only runtime/ and app/" in p for p in stale_known_violations(s, known=outside))


ALLOWED_MSG = "(runtime -> data: not in ALLOWED['runtime'] = {calib, core, errors, telemetry, version})"


def test_unknown_packages_are_caught(tmp_path: Path) -> None:
    root = _tree(tmp_path, {"newpkg/b.py": "x = 1\n", "core/a.py": "from dinoreg_edge.newer import x\n"})
    problems = layer_violations(scan(root))
    assert "newpkg/b.py: its package newpkg is not in ALLOWED" in problems, problems
    assert any(p.startswith("core/a.py:1:") and "dinoreg_edge.newer is no package" in p for p in problems), problems


def test_bad_registry_strings_are_caught(tmp_path: Path) -> None:
    root = _tree(
        tmp_path,
        {
            "__init__.py": 'EXPORTS = {"Thing": "dinoreg_edge.runtime.a", "Gone": "dinoreg_edge.runtime.a"}\n',
            "runtime/a.py": "class Thing:\n    pass\n",
            "devices/__init__.py": "",
            "devices/registry.py": (
                'import importlib\nR = "dinoreg_edge.devices"\n'
                'SOURCES = [f"{R}.missing:Source", "dinoreg_edge.runtime.a:Thing", "dinoreg_edge.devices.registry:SOURCES"]\n'
                'log = __import__("logging").getLogger("dinoreg_edge.devices.nowhere")\n'
            ),
            "cli/__init__.py": (
                "import importlib\n"
                'COMMANDS: dict[str, str] = {"ok": "ok", "lost": "lost"}\n'
                "for _n, _m in COMMANDS.items():\n"
                '    importlib.import_module(f"dinoreg_edge.cli.{_m}").command\n'
                "def f(pkg):\n"
                '    return importlib.import_module(f"dinoreg_edge.bench.{pkg}"), importlib.import_module(pkg)\n'
            ),
            "cli/ok.py": "def command():\n    pass\n",
        },
    )
    s = scan(root)
    problems = registry_problems(s)
    expected = [
        "__init__.py:1: 'dinoreg_edge.runtime.a' (lazy attribute map): dinoreg_edge.runtime.a (runtime/a.py) defines no Gone",
        "cli/__init__.py:4: 'dinoreg_edge.cli.lost:command' (import_module over a registry): no module dinoreg_edge.cli.lost",
        "cli/__init__.py:6: 'dinoreg_edge.bench' (import_module prefix): no module dinoreg_edge.bench",
        "devices/registry.py:3: 'dinoreg_edge.devices.missing:Source' (module path string): no module",
        "devices/registry.py:3: 'dinoreg_edge.runtime.a:Thing' (module path string): devices -> runtime: not in ALLOWED",
    ]
    for e in expected:
        assert sum(p.startswith(e) for p in problems) == 1, (e, problems)
    assert len(problems) == len(expected), problems
    assert s.dynamic == ["cli/__init__.py:6: import_module(pkg)"], s.dynamic
    assert len(s.unresolved) == 1 and s.unresolved[0].startswith("cli/__init__.py:6: "), s.unresolved


def test_cycles_are_caught(tmp_path: Path) -> None:
    root = _tree(
        tmp_path,
        {
            "calib/a.py": "from dinoreg_edge.calib import b\n",
            "calib/b.py": "import dinoreg_edge.calib.c\n",
            "calib/c.py": "from . import a\n",
            "calib/d.py": "from dinoreg_edge.calib import a\n",  # into the cycle, not part of it
            "core/x.py": "from dinoreg_edge.core.y import f\n",
            "core/y.py": "def f():\n    from dinoreg_edge.core import x\n",  # lazy: breaks the cycle
            "core/t.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from dinoreg_edge.core import x\n",
            "core/u.py": "",
            "data/p.py": "from dinoreg_edge.devices import q\n",  # forbidden and cyclic
            "devices/q.py": "def load():\n    from dinoreg_edge.data import p\n",
        },
    )
    s = scan(root)
    cycles = module_cycles(s)
    assert cycles == [
        "dinoreg_edge.calib.a -> dinoreg_edge.calib.b -> dinoreg_edge.calib.c -> dinoreg_edge.calib.a"
        "  [calib/a.py:1, calib/b.py:1, calib/c.py:1]"
    ], cycles
    assert lazy_cycle_breakers(s) == [
        "core/y.py:2: from dinoreg_edge.core import x  (dinoreg_edge.core.x imports dinoreg_edge.core.y back at module level)"
    ]
    assert package_cycles(s) == ["data -> devices -> data  [data/p.py:1, devices/q.py:2]"], package_cycles(s)
    assert any(p.startswith("data/p.py:1:") and "data -> devices" in p for p in layer_violations(s))


def test_torch_in_an_edge_package_is_caught(tmp_path: Path) -> None:
    root = _tree(
        tmp_path,
        {
            "devices/a.py": "def f():\n    import torch.nn as nn\n",
            "runtime/b.py": "from torch import Tensor\n",
            "model/c.py": "import torch\n",
        },
    )
    assert torch_imports(scan(root)) == [
        "devices/a.py:2: import torch.nn as nn [lazy]",
        "runtime/b.py:1: from torch import Tensor",
    ]


# ---------------------------------------------------------------------------------------- the report
def _report() -> None:
    s = repository_scan()
    graph = package_graph(s)
    print("package graph (actual; * = allowed but unused):")
    for unit in sorted(graph, key=lambda u: (RANK.get(u, 99), u)):
        unused = sorted(ALLOWED.get(unit, frozenset()) - graph[unit] - {unit})
        print(f"  {unit:9} -> {', '.join(sorted(graph[unit], key=lambda u: RANK.get(u, 99)))}")
        if unused:
            print(f"  {'':9}  * {', '.join(unused)}")
    for title, lines in [
        ("violations", layer_violations(s)),
        ("known violations", sorted(f"{f} -> {m}" for f, m in KNOWN_VIOLATIONS)),
        ("registry strings", [f"{r.file}:{r.line}: {r.text!r} [{r.kind}] attr={r.attribute}" for r in s.strings]),
        ("registry problems", registry_problems(s)),
        ("dynamic import_module", s.dynamic),
        ("module cycles", module_cycles(s)),
        ("lazy imports that break a cycle", lazy_cycle_breakers(s)),
        ("package cycles", package_cycles(s)),
        ("torch in edge packages", torch_imports(s)),
    ]:
        print(f"{title}: {len(lines)}")
        for line in lines:
            print(f"  {line}")


if __name__ == "__main__":
    _report()
