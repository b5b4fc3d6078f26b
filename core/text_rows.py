"""Whitespace-separated numeric text files (TUM lists and trajectories, KITTI poses, Redwood logs).

One reader for the line-oriented text formats recordings come with: blank lines and ``#`` comments
are skipped, commas count as separators, and every error names the file, the line and what was
expected. Callers pass the error class their layer raises (all derive from :class:`InputError`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dinoreg_edge.errors import InputError


def read_numeric_lines(
    path: Path, what: str, columns: int | Sequence[int] | None = None, error: type[InputError] = InputError
) -> list[tuple[int, list[str]]]:
    """Whitespace-split lines of a text file, skipping blank lines and ``#`` comments.

    Args:
        path: the text file.
        what: how errors name the file ("tum groundtruth", "kitti poses", ...).
        columns: accepted token counts per line (None: any).
        error: the exception class raised.

    Returns:
        (1-based line number, tokens) per data line.
    """
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{what} {path}: cannot read it ({getattr(exc, 'strerror', None) or exc})") from None
    allowed = None if columns is None else ({columns} if isinstance(columns, int) else set(columns))
    out = []
    for no, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        tokens = s.replace(",", " ").split()
        if allowed is not None and len(tokens) not in allowed:
            raise error(f"{what} {path}, line {no}: expected {sorted(allowed)} columns, got {len(tokens)}: {s!r}")
        out.append((no, tokens))
    return out


def parse_floats(
    tokens: Sequence[str], path: Path, no: int, what: str, error: type[InputError] = InputError
) -> np.ndarray:
    """Tokens of line ``no`` as a float64 array (``error`` naming the file and line otherwise)."""
    try:
        return np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        raise error(f"{what} {path}, line {no}: expected numbers, got {' '.join(tokens)!r}") from None
