"""Headless matplotlib for the project's figures, its caches kept in the project's own cache folder.

matplotlib writes a font cache (and reads a config folder) under ``~/.cache/matplotlib`` and
``~/.config/matplotlib`` the first time it is imported. The project points ``MPLCONFIGDIR`` at its
own declared cache, :func:`project_cache_dir` ``/ "matplotlib"`` (README "Privacy": the one place
outside an output folder the project writes to), unless the user set ``MPLCONFIGDIR`` already.
"""

from __future__ import annotations

import os
from typing import Any

from dinoreg_edge.core.paths import project_cache_dir


def headless_pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (no display needed).

    Raises:
        ImportError: matplotlib is not installed (callers say what needs it).
    """
    os.environ.setdefault("MPLCONFIGDIR", str(project_cache_dir() / "matplotlib"))
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt
