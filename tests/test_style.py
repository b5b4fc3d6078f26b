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
