"""One code style for the package: ruff's lint rules and formatter (configured in pyproject.toml).

Run by the suite (and so by ``.ci/run``) so that a change that breaks the style fails CI like any
other regression. Fix locally with ``.venv/bin/ruff check --fix . && .venv/bin/ruff format .``.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _ruff() -> list[str]:
    beside = Path(sys.executable).with_name("ruff")  # the venv's own ruff (the dev extra installs it)
    if beside.exists():
        return [str(beside)]
    found = shutil.which("ruff")
    if found is None:
        pytest.skip("ruff is not installed (bash scripts/setup.sh --dev installs it)")
    return [found]


@pytest.mark.parametrize(
    "args", [["check", "--output-format", "concise"], ["format", "--check"]], ids=["lint", "format"]
)
def test_ruff(args: list[str]) -> None:
    run = subprocess.run([*_ruff(), *args, "."], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, f"ruff {args[0]} found problems:\n{run.stdout}\n{run.stderr}"


# The pair and stream core reads as named steps, each a short function (docs/design.md, "The pair and
# the stream"): a function that grows past this is split, not waved through.
MAX_FUNCTION_LINES = 60
SHORT_FUNCTION_PACKAGES = ("runtime", "app", "adapt")


def long_functions(root: Path, packages: tuple[str, ...], limit: int) -> list[str]:
    """``path:line name (N lines)`` for every function (with its docstring) longer than ``limit`` lines."""
    import ast

    found = []
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    lines = node.end_lineno - node.lineno + 1
                    if lines > limit:
                        found.append(f"{path.relative_to(root)}:{node.lineno} {node.name} ({lines} lines)")
    return found


def test_no_long_function_in_the_core() -> None:
    too_long = long_functions(ROOT, SHORT_FUNCTION_PACKAGES, MAX_FUNCTION_LINES)
    assert not too_long, f"functions over {MAX_FUNCTION_LINES} lines (split them into named steps):\n" + "\n".join(
        too_long
    )


def test_the_length_check_can_fail(tmp_path: Path) -> None:
    (tmp_path / "runtime").mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(60))
    (tmp_path / "runtime" / "long.py").write_text(f"def short():\n    return 1\n\n\ndef long():\n{body}\n")
    assert long_functions(tmp_path, ("runtime",), MAX_FUNCTION_LINES) == ["runtime/long.py:5 long (61 lines)"]


def test_the_readme_stays_a_users_page() -> None:
    """README.md: what it is, quick start, commands, config, API, architecture, links; measurements and
    their history live in docs/ (a README that grows past this has taken some back)."""
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines (at most 250: move measurements to docs/)"
    links = [part.split(")", 1)[0] for part in " ".join(lines).split("](")[1:]]
    missing = [link for link in links if not link.startswith("http") and not (ROOT / link.split("#")[0]).exists()]
    assert not missing, f"README.md links to files that do not exist: {missing}"
