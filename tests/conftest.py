"""Shared fixtures: the real data folders (tests skip with a reason when they are absent)."""
from __future__ import annotations

from pathlib import Path

import pytest
from realdata import KITTI, REDKITCHEN, require


@pytest.fixture(scope="session")
def redkitchen() -> Path:
    return require(REDKITCHEN)


@pytest.fixture(scope="session")
def kitti() -> Path:
    return require(KITTI)
