"""Headless matplotlib for the project's figures, its caches kept in the project's own cache folder.

matplotlib writes a font cache (and reads a config folder) under ``~/.cache/matplotlib`` and
``~/.config/matplotlib`` the first time it is imported. The project points ``MPLCONFIGDIR`` at its
own declared cache, :func:`project_cache_dir` ``/ "matplotlib"`` (README "Privacy": the one place
outside an output folder the project writes to), unless the user set ``MPLCONFIGDIR`` already.

Without a usable home (``HOME`` empty or unset, or a read-only home where ``~/.cache`` cannot be
made) the cache is a private folder in the temporary directory, chosen quietly: matplotlib would
otherwise warn twice and make a ``/tmp/matplotlib-XXXX`` of its own, and an empty ``HOME`` would put
the cache at ``/.cache`` under the filesystem root.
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
