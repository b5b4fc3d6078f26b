"""Output paths checked before the work that fills them, so a long run never fails at its last step."""

from __future__ import annotations

import os
from pathlib import Path

from dinoreg_edge.errors import InputError


def check_output_file(path: str | Path, what: str, suffix: str | None = None, create_folder: bool = True) -> Path:
    """``path`` as a file the command may write: not an existing folder, with ``suffix``, in a folder that
    exists or (``create_folder``) is created now, and writable (an existing file, else its folder).

    Args:
        path: the file to be written.
        what: the option or field that names it, for the message (e.g. ``"--figure"``).
        suffix: the required extension (e.g. ``".png"``), case-insensitive; None accepts any.
        create_folder: create a missing folder (else refuse it).

    Raises:
        InputError: naming ``what``, the path and what was expected.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(
            f"{what} {path}: is a folder; expected a file path" + (f" ending in {suffix}" if suffix else "")
        )
    if suffix is not None and path.suffix.lower() != suffix.lower():
        raise InputError(f"{what} {path}: expected a {suffix} file, got {path.suffix or 'no extension'!r}")
    for parent in path.parents:
        if parent.exists() and not parent.is_dir():
            raise InputError(f"{what} {path}: {parent} is a file, not a folder")
        if parent.is_dir():
            break
    if not create_folder and not path.parent.is_dir():
        raise InputError(f"{what} {path}: folder {path.parent} does not exist")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{what} {path}: cannot create its folder ({exc.strerror or exc})") from None
    _check_writable(path, what)
    return path


def _check_writable(path: Path, what: str) -> None:
    """Refuse ``path`` when this process may not write it: an existing file it may not open for writing,
    or, for a new file, a folder it may not create a file in (the writers open the path directly)."""
    if path.exists():
        if not os.access(path, os.W_OK):
            raise InputError(f"{what} {path}: not writable (the file exists and this user may not replace it)")
    elif not os.access(path.parent, os.W_OK | os.X_OK):
        raise InputError(f"{what} {path}: not writable (this user may not create files in {path.parent})")
