"""Error types of the runtime (re-exported from :mod:`dinoreg_edge.errors`, shared by all packages)."""
from __future__ import annotations

from ..errors import GeometryError, InputError

__all__ = ["GeometryError", "InputError"]
