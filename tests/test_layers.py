"""The package's layers: every import of every module runs downward (README "Architecture").

An AST walk reads every ``import`` / ``from ... import`` of every module, at any depth (imports
inside functions count: a lazy import is still a dependency), resolves it to a ``dinoreg_edge``
sub-package and fails with the offending file, line and import when it points to a higher layer,
or sideways to another package of the same layer.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]  # the repository root is the dinoreg_edge package

# Lowest first. A module may import its own package and any package of a lower layer, nothing else.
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
    ("bench", ("bench",)),
    ("cli", ("cli",)),
    ("api", ("__init__",)),
)
RANK = {unit: rank for rank, (_, units) in enumerate(LAYERS) for unit in units}
SKIP_DIRS = {"tests", ".venv", ".git", "build", "dist", "models", "scripts", ".ci"}


def _unit_of(relative: Path) -> str:
    """``calib/formats/kitti.py`` -> ``calib``; ``errors.py`` -> ``errors``; ``__init__.py`` -> ``__init__``."""
    return relative.parts[0] if len(relative.parts) > 1 else relative.stem


def _modules(root: Path) -> list[Path]:
    return sorted(
        p
        for p in root.rglob("*.py")
        if not (set(p.relative_to(root).parts[:-1]) & SKIP_DIRS) and p.relative_to(root).parts[0] not in SKIP_DIRS
    )


def _imported_units(tree: ast.AST, relative: Path) -> list[tuple[int, str, str]]:
    """(line, imported dinoreg_edge unit, import text) for every import of the package in a module."""
    package = ["dinoreg_edge", *relative.parts[:-1]]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            # ``from dinoreg_edge import calib`` imports the sub-package calib
            names = [f"{module}.{a.name}" for a in node.names] if module == "dinoreg_edge" else [module]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] != "dinoreg_edge":
                continue
            unit = parts[1] if len(parts) > 1 else "__init__"
            found.append((node.lineno, unit, ast.get_source_segment(_source_cache[relative], node) or name))
    return found


_source_cache: dict[Path, str] = {}


def find_layer_violations(root: Path) -> list[str]:
    """Every import that does not run downward, as ``file:line: import (layer a -> layer b)``."""
    problems = []
    for path in _modules(root):
        relative = path.relative_to(root)
        unit = _unit_of(relative)
        if unit not in RANK:
            problems.append(f"{relative}: not in any layer (add its package to LAYERS and the README's table)")
            continue
        _source_cache[relative] = source = path.read_text()
        for line, target, text in _imported_units(ast.parse(source, str(relative)), relative):
            if target == unit:
                continue
            if target not in RANK:
                problems.append(f"{relative}:{line}: {text}  (imports dinoreg_edge.{target}, which is in no layer)")
            elif RANK[target] > RANK[unit]:
                problems.append(f"{relative}:{line}: {text}  (upward: {unit} may not import {target})")
            elif RANK[target] == RANK[unit]:
                problems.append(f"{relative}:{line}: {text}  (sideways: {unit} and {target} share a layer)")
    return problems


def test_every_import_runs_downward() -> None:
    problems = find_layer_violations(ROOT)
    assert not problems, "imports against the layer order:\n" + "\n".join(problems)


@pytest.mark.parametrize(
    "planted, expected",
    [
        ("from dinoreg_edge.runtime.pipeline import Registrar\n", "upward: calib may not import runtime"),
        ("def lazy():\n    from dinoreg_edge.bench import metrics\n", "upward: calib may not import bench"),
        ("from ...runtime import bundle\n", "upward: calib may not import runtime"),
        ("import dinoreg_edge\n", "upward: calib may not import __init__"),
    ],
)
def test_a_planted_upward_import_is_caught(tmp_path: Path, planted: str, expected: str) -> None:
    tree = tmp_path / "pkg"
    for rel in ("calib/formats/__init__.py", "runtime/bundle.py", "errors.py"):
        (tree / rel).parent.mkdir(parents=True, exist_ok=True)
        (tree / rel).write_text("from dinoreg_edge.errors import InputError\n" if rel != "errors.py" else "")
    (tree / "calib" / "formats" / "bad.py").write_text("import numpy\n" + planted)
    problems = find_layer_violations(tree)
    line = 2 + planted.count("\n") - 1
    assert len(problems) == 1 and expected in problems[0] and f"calib/formats/bad.py:{line}:" in problems[0], problems


def test_sideways_and_unknown_packages_are_caught(tmp_path: Path) -> None:
    (tmp_path / "export").mkdir()
    (tmp_path / "export" / "a.py").write_text("from dinoreg_edge.quantize import policy\n")
    (tmp_path / "newpkg").mkdir()
    (tmp_path / "newpkg" / "b.py").write_text("x = 1\n")
    problems = find_layer_violations(tmp_path)
    assert any("sideways: export and quantize" in p for p in problems), problems
    assert any(p.startswith("newpkg/b.py: not in any layer") for p in problems), problems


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


def test_only_the_command_line_imports_typer() -> None:
    """Command-line declarations live in cli/ alone: the layers below are libraries a script can call."""
    offenders = []
    for path in _modules(ROOT):
        relative = path.relative_to(ROOT)
        if _unit_of(relative) == "cli":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            offenders += [f"{relative}:{node.lineno}" for n in names if n.split(".")[0] == "typer"]
    assert not offenders, f"typer imported outside cli/: {offenders}"
