"""Helpers shared by the calibration file readers and writers: error messages, YAML, numbers."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from dinoreg_edge.calib.camera import CalibrationError
from dinoreg_edge.core import documents

T = TypeVar("T")
# A calibration file holds a camera or a few (a Kalibr camchain): kilobytes. 1 MiB is far more.
MAX_CALIBRATION_BYTES = 1024 * 1024


def fail(fmt: str, path: Any, message: str) -> CalibrationError:
    """The error for a problem in a file: ``"<format> <path>: <message>"``."""
    return CalibrationError(f"{fmt} {path}: {message}")


def checked(fmt: str, path: Any, build: Callable[[], T]) -> T:
    """Run ``build`` (a Camera / transform constructor) and prefix its CalibrationError with the file."""
    try:
        return build()
    except CalibrationError as exc:
        raise fail(fmt, path, str(exc)) from None


def require_key(data: Mapping[str, Any], key: str, fmt: str, path: Any, where: str = "") -> Any:
    """``data[key]``, or CalibrationError ``"<fmt> <path>: missing key '<key>'"``."""
    if not isinstance(data, Mapping) or key not in data:
        inside = f" in {where!r}" if where else ""
        raise fail(fmt, path, f"missing key {key!r}{inside}")
    return data[key]


def numbers(value: Any, fmt: str, path: Any, key: str, count: int | None = None) -> np.ndarray:
    """Flat float64 array from a YAML list (or list of lists); checks the element count if given."""
    try:
        arr = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise fail(fmt, path, f"key {key!r}: expected a list of numbers, got {value!r:.80}") from None
    if count is not None and arr.size != count:
        raise fail(fmt, path, f"key {key!r}: expected {count} numbers, got {arr.size}")
    if not np.isfinite(arr).all():
        raise fail(fmt, path, f"key {key!r}: contains non-finite values: {arr.tolist()!s:.120}")
    return arr


def integer(value: Any, fmt: str, path: Any, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise fail(fmt, path, f"key {key!r}: expected an integer, got {value!r:.80}")
    if not np.isfinite(value) or float(value) != int(value):
        raise fail(fmt, path, f"key {key!r}: expected an integer, got {value!r:.80}")
    return int(value)


def floats(values: np.ndarray) -> list[float]:
    """Python floats (YAML / JSON safe; PyYAML writes them with repr, which round-trips exactly)."""
    return [float(v) for v in np.asarray(values, dtype=np.float64).reshape(-1)]


def load_yaml(path: Path, fmt: str) -> Any:
    """Parse a YAML file with the bounded safe loader (:mod:`core.documents`: files come from users)."""
    return parse_yaml(read_text(path, fmt), path, fmt)


def parse_yaml(text: str, path: Path, fmt: str) -> Any:
    """The YAML document of a calibration file's text; a bad one is a CalibrationError naming the file."""
    try:
        return documents.parse_yaml(text, path)
    except documents.DocumentError as exc:
        raise fail(fmt, path, exc.detail) from None


def dump_yaml(path: Path, data: Any, header: str = "") -> None:
    """Write ``data`` with ``yaml.safe_dump``: block mappings, flow-style number lists."""
    import yaml

    text = yaml.safe_dump(data, default_flow_style=None, sort_keys=False, width=1000)
    Path(path).write_text(header + text)


def read_text(path: Path, fmt: str) -> str:
    """The file as UTF-8 text (every calibration format is text; ASCII is UTF-8), of bounded size."""
    try:
        return documents.read_text(path, MAX_CALIBRATION_BYTES)
    except documents.DocumentError as exc:
        raise fail(fmt, path, exc.detail) from None


def num_str(value: float) -> str:
    """Shortest text that reads back as exactly the same float64."""
    return repr(float(value))
