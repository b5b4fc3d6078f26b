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

import getpass
import os
import stat
import tempfile
from pathlib import Path
from typing import Any

CACHE_ENV = "DINOREG_CACHE_DIR"


def project_cache_dir() -> Path:
    """``$DINOREG_CACHE_DIR``, else ``$XDG_CACHE_HOME/dinoreg-edge``, else ``~/.cache/dinoreg-edge``, else
    (``HOME`` empty or unset, or that folder cannot be made or written) a private temporary folder.

    The folder chosen from ``XDG_CACHE_HOME`` / ``HOME`` is created; ``$DINOREG_CACHE_DIR`` is the
    user's own choice and is returned as given.
    """
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or (os.environ.get("HOME") and str(Path(os.environ["HOME"]) / ".cache"))
    if base:
        folder = Path(base) / "dinoreg-edge"
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError:  # a read-only filesystem, a HOME that is a file, no permission
            return _temporary_cache()
        if os.access(folder, os.W_OK):
            return folder
    return _temporary_cache()


def _temporary_cache() -> Path:
    """``<tmp>/dinoreg-edge-<user>``, made private (0700); a fresh one when that name is someone else's."""
    user = str(os.getuid()) if hasattr(os, "getuid") else getpass.getuser()
    folder = Path(tempfile.gettempdir()) / f"dinoreg-edge-{user}"
    try:
        folder.mkdir(mode=0o700, exist_ok=True)
        info = folder.lstat()
    except OSError:
        return Path(tempfile.mkdtemp(prefix="dinoreg-edge-"))
    mine = not hasattr(os, "getuid") or info.st_uid == os.getuid()
    if not stat.S_ISDIR(info.st_mode) or not mine or info.st_mode & 0o077:  # a shared /tmp: not trusted
        return Path(tempfile.mkdtemp(prefix="dinoreg-edge-"))
    return folder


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
