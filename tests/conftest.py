"""Shared fixtures: the real data folders (tests skip with a reason when they are absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from realdata import KITTI, REDKITCHEN, TINY_SEED, require

# OpenMP threads that sleep instead of spinning while they wait (before torch loads): on a box where
# anything else runs beside the suite a spinning training step takes ten times as long and trips the
# timeout (the training scripts set the same, scripts/train_recipe.sh).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


@pytest.fixture(scope="session")
def redkitchen() -> Path:
    return require(REDKITCHEN)


@pytest.fixture(scope="session")
def kitti() -> Path:
    return require(KITTI)


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory):
    """A random-init tiny bundle (seed 7) exported once per test session and verified on real frames."""
    from dinoreg_edge.export.command import run_export

    require(REDKITCHEN)
    out = tmp_path_factory.mktemp("bundle") / "tiny"
    manifest = run_export(None, out, "tiny", None, True, TINY_SEED, REDKITCHEN, 2)
    return out, manifest
