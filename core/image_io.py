"""Reading colour and depth images with clear errors (OpenCV decoding), shared by every package.

Truncated and corrupt PNG / JPEG files are refused: OpenCV decodes a damaged JPEG without complaint
(random bytes in its middle leave ~40 % of the pixels wrong; a cut file comes out half grey), which
would be a silent wrong answer.

* A JPEG the decoder warns about is refused with the decoder's words. libjpeg reports the damage it
  decodes around ("Corrupt JPEG data: premature end of data segment", "... bad Huffman code",
  "Premature end of JPEG file", ...) only as a line on stderr, and OpenCV has no hook for it (nor
  does Pillow, whose decoder drops these warnings: it misses a file cut and given an end marker), so
  a JPEG decode listens on file descriptor 2 (:func:`_jpeg_warnings`): the decoder's warning lines are
  kept for the error, anything else written there meanwhile (another thread's log) is passed on.
* A JPEG without an end-of-image marker, a PNG without IEND: refused before decoding.
* A JPEG cut short and given an end marker whose last MCU (8x8 or 16x16 pixel block) decodes to
  exactly (128, 128, 128), libjpeg's fill for missing data, is refused too (the second line of
  defence, for a process without a stderr to listen on). A genuine photo never ends in an exactly
  uniform 128 block; a synthetic image with a flat 128 grey corner would, and is refused with a
  message that says why.

Limits, checked before anything is decoded (a FIFO would block the read forever, ``/dev/zero``
would fill the memory, a small PNG can declare a 100 000 x 100 000 image):

* only regular files are read (not FIFOs, devices, directories);
* at most :data:`MAX_IMAGE_BYTES` (256 MiB) per file;
* at most :data:`MAX_IMAGE_PIXELS` (50 megapixels) per image, read from the PNG / JPEG / TIFF
  header before decoding (other formats: checked after decoding, the byte limit bounds them).

:func:`image_size` reads that header alone, so that a caller can refuse an image that does not fit
(its calibration, its partner) before paying for the decode (a 9000x9000 JPEG takes ~14 s here).
"""

from __future__ import annotations

import contextlib
import os
import struct
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from dinoreg_edge.core.files import FileProblem, read_regular_file
from dinoreg_edge.errors import InputError

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"
_JPEG_SOI = b"\xff\xd8"
_JPEG_EOI = b"\xff\xd9"
# JPEG writers may pad a few bytes after the end-of-image marker; a truncated file has none at all.
_JPEG_TAIL = 64
# 7-Scenes / 3DMatch / TUM store invalid depth as 0; some 7-Scenes files also use 65535.
INVALID_DEPTH_RAW = (0, 65535)
#: Largest image file read, in bytes (a 100-megapixel 16-bit PNG is ~200 MB at worst).
MAX_IMAGE_BYTES = 256 * 1024 * 1024
#: Largest image decoded, in pixels (width x height): a 48-megapixel 8000x6000 sensor fits, 160x a
#: 640x480 frame. Its decode takes ~9 s on a 2-core box and 150 MB (colour) / 200 MB (float depth):
#: more is no camera the runtime serves, only a stall or an out-of-memory on the edge box.
MAX_IMAGE_PIXELS = 50_000_000
# libjpeg's fill value for the MCUs of a truncated scan (zero DCT coefficients -> level 128).
_JPEG_FILL = 128
# JPEG start-of-frame markers (SOF0..SOF15 without DHT C4, JPG C8, DAC CC): they carry the size.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# How libjpeg(-turbo)'s warnings begin (jerror.h, the JWRN_* messages): it decodes on after each and
# prints only the first of a file on stderr. Any of them means the pixels are not the file's.
_LIBJPEG_WARNINGS = (
    "Corrupt JPEG data",  # extraneous bytes, premature end of data segment, bad Huffman / arithmetic code, ...
    "Premature end of JPEG file",
    "Inconsistent progression sequence",
    "Invalid SOS parameters for sequential JPEG",
    "Unknown Adobe color transform code",
    "Warning: unknown JFIF revision number",
    "Application transferred too many scanlines",
)
_STDERR = 2
# One decode at a time listens on stderr (two would restore each other's descriptor wrongly).
_stderr_lock = threading.Lock()


class ImageReadError(InputError):
    """An image file that is missing, truncated or not what was expected."""


def _read_bytes(path: Path, what: str) -> bytes:
    try:
        data = read_regular_file(path, max_bytes=MAX_IMAGE_BYTES)
    except FileProblem as problem:
        if problem.kind == "missing":
            raise ImageReadError(f"{what} not found: {path}") from None
        if problem.kind == "not_regular":
            raise ImageReadError(f"{path}: is {problem.detail}, not a regular image file") from None
        if problem.kind == "too_large":
            raise ImageReadError(
                f"{path}: {problem.detail}, larger than the {MAX_IMAGE_BYTES // 2**20} MiB an image file may have"
            ) from None
        raise ImageReadError(f"{path}: cannot read it ({problem.detail})") from None
    if not data:
        raise ImageReadError(f"{path}: file is empty")
    if data.startswith(_PNG_MAGIC) and _PNG_IEND not in data[-64:]:
        raise ImageReadError(f"{path}: truncated PNG (no IEND chunk at the end)")
    if data.startswith(_JPEG_SOI) and _JPEG_EOI not in data[-_JPEG_TAIL:]:
        raise ImageReadError(f"{path}: truncated JPEG (no end-of-image marker)")
    header = _header_size(data)
    if header is not None:
        _check_pixels(path, *header[:2])
    return data


def _jpeg_frame(data: bytes) -> tuple[int, int, int, int] | None:
    """(width, height, MCU width, MCU height) in pixels from a JPEG's start-of-frame segment, or None."""
    pos = 2
    n = len(data)
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # TEM, RSTn: no length field
            pos += 2
            continue
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if marker in _JPEG_SOF:
            if pos + 10 > n:
                return None
            height, width, ncomp = struct.unpack_from(">HHB", data, pos + 5)
            if ncomp == 1:  # one component: the scan is not interleaved, an MCU is one 8x8 block
                return width, height, 8, 8
            factors = data[pos + 11 : pos + 10 + 3 * ncomp : 3]  # per component: id, (H << 4 | V), table
            hmax = max((b >> 4 for b in factors), default=1) or 1
            vmax = max((b & 0x0F for b in factors), default=1) or 1
            return width, height, 8 * hmax, 8 * vmax
        if marker == 0xDA:  # start of scan before any frame header: not a valid JPEG
            return None
        pos += 2 + length
    return None


def _tiff_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the first IFD of a classic TIFF (ImageWidth 256, ImageLength 257), or None."""
    order = {b"II": "<", b"MM": ">"}.get(data[:2])
    if order is None or len(data) < 8 or struct.unpack_from(order + "H", data, 2)[0] != 42:
        return None
    (ifd,) = struct.unpack_from(order + "I", data, 4)
    if ifd + 2 > len(data):
        return None
    (count,) = struct.unpack_from(order + "H", data, ifd)
    size: dict[int, int] = {}
    for k in range(count):
        entry = ifd + 2 + 12 * k
        if entry + 12 > len(data):
            break
        tag, typ = struct.unpack_from(order + "HH", data, entry)
        if tag in (256, 257):
            size[tag] = struct.unpack_from(order + ("H" if typ == 3 else "I"), data, entry + 8)[0]
    return (size[256], size[257]) if len(size) == 2 else None


def _header_size(data: bytes) -> tuple[int, int, int, int] | None:
    """(width, height, MCU width, MCU height) declared by a PNG / JPEG / TIFF header (MCU 0 if not JPEG)."""
    if data.startswith(_PNG_MAGIC) and data[12:16] == b"IHDR" and len(data) >= 24:
        width, height = struct.unpack_from(">II", data, 16)
        return width, height, 0, 0
    if data.startswith(_JPEG_SOI):
        return _jpeg_frame(data)
    tiff = _tiff_size(data)
    return None if tiff is None else (*tiff, 0, 0)


def image_size(path: str | Path, what: str = "image") -> tuple[int, int] | None:
    """(width, height) that a PNG / JPEG / TIFF file's header declares, without decoding it; None for
    another format. The file gets the checks of a read first (a regular file, not truncated, not over
    the byte or pixel limits), which raise :class:`ImageReadError` naming it."""
    size = _header_size(_read_bytes(Path(path), what))
    return None if size is None else (size[0], size[1])


def _check_pixels(path: Path, width: int, height: int) -> None:
    if width * height > MAX_IMAGE_PIXELS:
        raise ImageReadError(
            f"{path}: a {width}x{height} image ({width * height / 1e6:.0f} megapixels) is larger than "
            f"the {MAX_IMAGE_PIXELS / 1e6:.0f} megapixels an image may have"
        )


@contextlib.contextmanager
def _jpeg_warnings() -> Iterator[list[str]]:
    """The libjpeg warnings written on stderr (fd 2) while the block runs; other text there is passed on.

    Without a stderr (fd 2 closed) nothing is listened to: the decoder has nowhere to say anything.
    """
    said: list[str] = []
    with _stderr_lock:
        try:
            saved = os.dup(_STDERR)
        except OSError:
            yield said
            return
        with tempfile.TemporaryFile() as sink:
            os.dup2(sink.fileno(), _STDERR)
            try:
                yield said
            finally:
                os.dup2(saved, _STDERR)
                os.close(saved)
                sink.seek(0)
                for line in sink.read().decode("utf-8", "replace").splitlines(keepends=True):
                    if line.startswith(_LIBJPEG_WARNINGS):
                        said.append(line.strip())
                    else:
                        os.write(_STDERR, line.encode())


def _decode(path: Path, data: bytes, flags: int) -> np.ndarray:
    jpeg = data.startswith(_JPEG_SOI)
    with _jpeg_warnings() if jpeg else contextlib.nullcontext([]) as warnings:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is not None and jpeg:
        _check_jpeg_tail(path, data, image)  # first: "truncated" says more than the decoder's warning
    if warnings:
        raise ImageReadError(
            f"{path}: corrupt JPEG (the decoder says: {warnings[0]}): its pixels are not the picture's"
        )
    if image is None:
        raise ImageReadError(f"{path}: OpenCV cannot decode it as an image")
    _check_pixels(path, image.shape[1], image.shape[0])  # formats whose header is not read above
    return image


def _check_jpeg_tail(path: Path, data: bytes, image: np.ndarray) -> None:
    """Refuse a JPEG whose last MCU decoded to libjpeg's fill value (its scan data was cut short).

    The last MCU is the bottom-right block of the scan; for a JPEG that OpenCV rotated by its EXIF
    orientation the block checked is the bottom-right one of the rotated image.
    """
    frame = _jpeg_frame(data)
    mcu_w, mcu_h = (frame[2], frame[3]) if frame is not None else (16, 16)
    height, width = image.shape[:2]
    last = image[(height - 1) // mcu_h * mcu_h :, (width - 1) // mcu_w * mcu_w :]
    if last.size and bool((last == _JPEG_FILL).all()):
        raise ImageReadError(
            f"{path}: truncated JPEG (its last {mcu_w}x{mcu_h} block decodes to the uniform grey 128 that "
            "libjpeg fills missing data with: the file was cut and its end-of-image marker is not the real end)"
        )


def read_color(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 BGR colour image (grey images are expanded to 3 channels)."""
    path = Path(path)
    return _decode(path, _read_bytes(path, "colour image"), cv2.IMREAD_COLOR)


def read_depth(path: str | Path, depth_scale: float = 1000.0) -> np.ndarray:
    """(H, W) float32 depth in metres: raw / ``depth_scale``; raw 0 and 65535 -> 0 (invalid).

    Args:
        depth_scale: raw units per metre (1000 for millimetre PNGs such as 3DMatch / 7-Scenes,
            5000 for TUM RGB-D). Float images (e.g. TIFF in metres with scale 1) are accepted.
    """
    path = Path(path)
    if not depth_scale > 0:
        raise ImageReadError(f"depth scale must be > 0 (raw units per metre), got {depth_scale}")
    raw = _decode(path, _read_bytes(path, "depth image"), cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2:
        raise ImageReadError(f"{path}: a depth image must have one channel, this one has shape {raw.shape}")
    if raw.dtype == np.uint16:
        depth = raw.astype(np.float32) / np.float32(depth_scale)
        depth[np.isin(raw, INVALID_DEPTH_RAW)] = 0.0
        return depth
    if raw.dtype in (np.float32, np.float64):
        return raw.astype(np.float32) / np.float32(depth_scale)
    raise ImageReadError(f"{path}: depth must be 16-bit or float, got {raw.dtype} (an 8-bit image is not depth)")
