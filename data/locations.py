"""Where the package's own files and the shared development data live (one definition for every layer)."""

from __future__ import annotations

from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parents[1]  # the repository root = the dinoreg_edge package
MODELS_DIR = PACKAGE_DIR / "models"  # committed default bundles
DEFAULT_DEPLOY = PACKAGE_DIR / "deploy.yaml"  # the example deployment
SHARED_DATA = PACKAGE_DIR.parent / "shared" / "data"  # ../shared/data (shared/data/README.md)
REDKITCHEN = SHARED_DATA / "redkitchen"  # the default real scan of benchmarks and export
