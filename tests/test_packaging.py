"""Every sub-package folder is listed in pyproject.toml, so a non-editable install ships it."""

from __future__ import annotations

from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]
SKIP = {"tests", ".venv", "build", "scripts", ".ci", "models"}
DATA_PACKAGES = {"dinoreg_edge.models"}  # folders of package data, listed so setuptools installs them quietly


def test_all_subpackages_are_listed():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {"dinoreg_edge"}
    for init in ROOT.rglob("__init__.py"):
        rel = init.parent.relative_to(ROOT)
        if rel.parts and (rel.parts[0] in SKIP or rel.parts[0].startswith(".")):
            continue
        found.add(".".join(("dinoreg_edge", *rel.parts)))
    found |= DATA_PACKAGES
    assert found == listed, f"not listed: {sorted(found - listed)}; listed but absent: {sorted(listed - found)}"
