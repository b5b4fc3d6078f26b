"""Reading a file a user named, safely: a regular file only, a bounded size, no blocking on a FIFO.

One implementation for every reader that must not be fooled by what a path points at (images,
bundle subgraphs). Problems come back as :class:`FileProblem` with a ``kind``, so each caller words
its own one-line error (naming its option or bundle entry).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path


class FileProblem(Exception):
    """Why a file was not read. ``kind``: 'missing', 'unreadable', 'link', 'not_regular' or 'too_large';
    ``detail``: the OS message, or what the path is instead ('a directory', 'a FIFO (named pipe)', ...)."""

    def __init__(self, kind: str, detail: str = "") -> None:
        super().__init__(f"{kind}: {detail}" if detail else kind)
        self.kind, self.detail = kind, detail


def describe_mode(mode: int) -> str:
    """What a non-regular file is, in words."""
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    return "a socket or other special file"


def read_regular_file(path: str | Path, follow_links: bool = True, max_bytes: int | None = None) -> bytes:
    """The bytes of a regular file, checked before it is opened and again on the open descriptor.

    Args:
        path: the file.
        follow_links: False refuses a symbolic link (kind 'link') instead of reading its target.
        max_bytes: refuse a file larger than this (kind 'too_large'); at most this + 1 bytes are
            read, so a file that grows while it is read stays bounded.

    Raises:
        FileProblem: see its kinds.
    """
    try:
        info = os.stat(path) if follow_links else os.lstat(path)
    except FileNotFoundError:
        raise FileProblem("missing") from None
    except OSError as exc:
        raise FileProblem("unreadable", exc.strerror or str(exc)) from None
    if stat.S_ISLNK(info.st_mode):
        raise FileProblem("link")
    if not stat.S_ISREG(info.st_mode):
        raise FileProblem("not_regular", describe_mode(info.st_mode))
    if max_bytes is not None and info.st_size > max_bytes:
        raise FileProblem("too_large", f"{info.st_size} bytes")
    # O_NONBLOCK: a FIFO swapped in after the check is not waited on; O_NOFOLLOW: nor is a link followed
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0)
    if not follow_links:
        flags |= getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise FileProblem("missing") from None
    except OSError as exc:
        raise FileProblem(
            "link" if not follow_links and os.path.islink(path) else "unreadable", exc.strerror or str(exc)
        ) from None
    with os.fdopen(fd, "rb") as f:
        mode = os.fstat(f.fileno()).st_mode
        if not stat.S_ISREG(mode):
            raise FileProblem("not_regular", describe_mode(mode))
        data = f.read() if max_bytes is None else f.read(max_bytes + 1)
    if max_bytes is not None and len(data) > max_bytes:
        raise FileProblem("too_large", f"more than {max_bytes} bytes")
    return data
