"""Output paths checked before the work that fills them, so a long run never fails at its last step;
the project's cache folder; one writer per folder (an advisory lock)."""

from __future__ import annotations

import getpass
import os
import stat
import tempfile
from pathlib import Path

from dinoreg_edge.errors import InputError

try:  # POSIX only; elsewhere the single-writer rule is the user's job
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]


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


CACHE_ENV = "DINOREG_CACHE_DIR"


def project_cache_dir() -> Path:
    """The project's one cache folder (README "Privacy"): ``$DINOREG_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/dinoreg-edge``, else ``~/.cache/dinoreg-edge``, else (``HOME`` empty or unset, or
    that folder cannot be made or written) a private temporary folder — never ``/.cache`` at the root.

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


def lock_exclusive(path: Path, busy: str, error: type[InputError] = InputError) -> int | None:
    """An exclusive advisory lock (``fcntl.flock``, not waiting) on ``path``: a folder itself (nothing
    is written into it) or a lock file, created. Returns its descriptor (release it with :func:`unlock`),
    None where ``fcntl`` is absent.

    Raises:
        ``error(busy)`` when another process (or another open in this one) holds the lock.
    """
    if fcntl is None:
        return None
    fd = os.open(path, os.O_RDONLY if path.is_dir() else os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise error(busy) from None
    return fd


def unlock(fd: int | None) -> None:
    """Release a :func:`lock_exclusive` lock (closing its descriptor releases the flock)."""
    if fd is not None:
        os.close(fd)


def _check_writable(path: Path, what: str) -> None:
    """Refuse ``path`` when this process may not write it: an existing file it may not open for writing,
    or, for a new file, a folder it may not create a file in (the writers open the path directly)."""
    if path.exists():
        if not os.access(path, os.W_OK):
            raise InputError(f"{what} {path}: not writable (the file exists and this user may not replace it)")
    elif not os.access(path.parent, os.W_OK | os.X_OK):
        raise InputError(f"{what} {path}: not writable (this user may not create files in {path.parent})")
