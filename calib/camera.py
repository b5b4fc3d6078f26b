"""Pinhole camera with OpenCV lens distortion: intrinsics, image size, projection, resizing, cropping.

Pixel convention (shared with ``runtime/mapping.py``): pixel centres sit at integer coordinates,
u = column, v = row, and pixel u covers [u - 1/2, u + 1/2). An image of width W therefore spans
the continuous interval [-1/2, W - 1/2) horizontally. Resizing an image from W to W' maps the
image *edges* onto each other (what ``cv2.resize`` does), so a position u becomes
u' = (u + 1/2) * W' / W - 1/2, and the principal point moves the same way.

Distortion models (coefficients in OpenCV order, applied to normalised coordinates x = X/Z, y = Y/Z):

* ``plumb_bob`` (aliases ``radtan``, ``rational_polynomial``, ``opencv``): OpenCV's standard model,
  (k1, k2, p1, p2[, k3[, k4, k5, k6]]). Stored as 5 coefficients, or 8 when k4..k6 are not all zero.
* ``equidistant`` (aliases ``fisheye``, ``kannala_brandt``): OpenCV's ``cv2.fisheye`` model
  (k1, k2, k3, k4) on the angle theta = atan(r).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from dinoreg_edge.core.depth import MAX_FOCAL_PX, MIN_FOCAL_PX
from dinoreg_edge.errors import InputError

PLUMB_BOB = "plumb_bob"
EQUIDISTANT = "equidistant"
_MODEL_ALIASES = {
    "plumb_bob": PLUMB_BOB,
    "radtan": PLUMB_BOB,
    "rational_polynomial": PLUMB_BOB,
    "opencv": PLUMB_BOB,
    "none": PLUMB_BOB,
    "equidistant": EQUIDISTANT,
    "fisheye": EQUIDISTANT,
    "kannala_brandt": EQUIDISTANT,
}

# K[2] must be [0, 0, 1]; values this close are snapped to it (files print "1.000000e+00" etc.).
_K_ROW_TOL = 1e-9

# Plausibility bounds: finite but absurd values (a focal length of 1e300, a 1e11-pixel-wide image)
# are typos or corrupted files, and they overflow later (projections, float32 maps), far from the
# file that caused them. The bounds are loose enough for any real camera.
#: Largest image width / height in pixels (JPEG's own limit; the widest camera sensors are ~15 000 px).
MAX_IMAGE_SIDE = 65535
#: Largest focal length as a multiple of the larger image side: fx = 1000 W is a ~0.06 degree field of view.
MAX_FOCAL_PER_SIDE = 1000.0
#: Smallest focal length as a multiple of the larger image side: fx = W / 100 is a 177.7 degree pinhole field
#: of view (real wide-angle lenses stay below ~170 degrees, fx > W / 23); a K normalised by the image size
#: (fx ~ 1) is below it.
MIN_FOCAL_PER_SIDE = 0.01
#: Largest |coefficient| of a distortion model. Real lenses have |k| < ~10 (plumb_bob), < ~100 with the
#: rational model's k1..k6, < 1 for fisheye; 1000 only catches nonsense.
MAX_DISTORTION_COEFF = 1000.0


class CalibrationError(InputError):
    """A calibration (camera, extrinsics or calibration file) that is invalid or cannot be read."""


def canonical_distortion_model(name: str) -> str:
    """Canonical model name (``plumb_bob`` or ``equidistant``) of a ROS / Kalibr / OpenCV model name."""
    key = str(name).strip().lower()
    if key not in _MODEL_ALIASES:
        raise CalibrationError(
            f"distortion_model: unsupported model {name!r}; expected one of {sorted(_MODEL_ALIASES)}"
        )
    return _MODEL_ALIASES[key]


def _as_int(value: Any, what: str) -> int:
    if isinstance(value, (bool, np.bool_)):
        raise CalibrationError(f"{what}: expected an integer, got {value!r}")
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise CalibrationError(f"{what}: expected an integer, got {value!r}") from None
    if not math.isfinite(f) or f != int(f):
        raise CalibrationError(f"{what}: expected an integer, got {value!r}")
    return int(f)


def _float_array(value: Any, what: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{what}: expected numbers, got {value!r} ({exc})") from None
    return arr


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, dtype=np.float64, copy=True)
    arr.setflags(write=False)
    return arr


def _canonical_distortion(coeffs: np.ndarray, model: str) -> np.ndarray:
    n = coeffs.size
    if model == EQUIDISTANT:
        if n not in (0, 4):
            raise CalibrationError(
                f"distortion: the equidistant (fisheye) model takes 4 coefficients (k1, k2, k3, k4), got {n}"
            )
        return np.zeros(4) if n == 0 else coeffs
    if n not in (0, 4, 5, 8):
        raise CalibrationError(
            "distortion: the plumb_bob model takes 4, 5 or 8 coefficients "
            f"(k1, k2, p1, p2[, k3[, k4, k5, k6]]), got {n}"
        )
    out = np.zeros(8)
    out[:n] = coeffs
    # One stored form per camera, so equal cameras compare equal whatever file they came from.
    return out if np.any(out[5:] != 0) else out[:5]


def _first_fold(radius: np.ndarray, distorted: np.ndarray) -> float:
    """Smallest sampled radius after which the distorted radius stops increasing (inf if never)."""
    with np.errstate(invalid="ignore"):
        bad = ~(np.diff(distorted) > 0) | ~np.isfinite(distorted[1:])
    if not bad.any():
        return math.inf
    return float(radius[int(np.argmax(bad))])


def _check_focal_lengths(K: np.ndarray, width: int, height: int) -> None:
    """fx, fy within the image-relative bounds (``MIN/MAX_FOCAL_PER_SIDE``) and core.depth's pixel bounds."""
    side = max(width, height)
    low = max(MIN_FOCAL_PX, MIN_FOCAL_PER_SIDE * side)
    high = min(MAX_FOCAL_PX, MAX_FOCAL_PER_SIDE * side)
    fx, fy = float(K[0, 0]), float(K[1, 1])
    if not (low <= fx <= high and low <= fy <= high):
        raise CalibrationError(
            f"K: focal lengths fx={fx!r}, fy={fy!r} are implausible for a {width}x{height} image; expected each "
            f"in [{low:g}, {high:g}] pixels (at least {MIN_FOCAL_PER_SIDE:g} and at most {MAX_FOCAL_PER_SIDE:g} x "
            "the larger side)"
        )


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera with optional lens distortion.

    Attributes:
        K: (3, 3) float64 intrinsics in pixels [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (s = skew, usually 0).
        image_size: (width, height) in pixels.
        distortion: float64 coefficients in OpenCV order (see the module docstring); zeros by default.
        distortion_model: ``plumb_bob`` or ``equidistant`` (aliases are mapped to these).
        name: optional camera name (ROS ``camera_name``, Kalibr ``cam0`` ...).
        frame_id: optional coordinate frame id.

    Arrays are copied and made read-only. Invalid values raise :class:`CalibrationError` naming the
    field. Two cameras are equal when every field is exactly equal.
    """

    K: np.ndarray
    image_size: tuple[int, int]
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))
    distortion_model: str = PLUMB_BOB
    name: str | None = None
    frame_id: str | None = None

    def __post_init__(self) -> None:
        K = _float_array(self.K, "K")
        if K.shape != (3, 3):
            raise CalibrationError(f"K: expected a (3, 3) matrix, got shape {K.shape}")
        if not np.isfinite(K).all():
            raise CalibrationError(f"K: contains non-finite values: {K.tolist()}")
        if abs(K[1, 0]) > _K_ROW_TOL or np.abs(K[2] - [0.0, 0.0, 1.0]).max() > _K_ROW_TOL:
            raise CalibrationError(
                f"K: expected K[1, 0] = 0 and last row [0, 0, 1], got K[1, 0]={float(K[1, 0])!r}, K[2]={K[2].tolist()}"
            )
        K[1, 0] = 0.0
        K[2] = [0.0, 0.0, 1.0]

        size = self.image_size
        if isinstance(size, (str, bytes)) or not hasattr(size, "__len__") or len(size) != 2:
            raise CalibrationError(f"image_size: expected (width, height), got {size!r}")
        width = _as_int(size[0], "image_size width")
        height = _as_int(size[1], "image_size height")
        if width <= 0 or height <= 0:
            raise CalibrationError(f"image_size: width and height must be positive, got ({width}, {height})")
        if width > MAX_IMAGE_SIDE or height > MAX_IMAGE_SIDE:
            raise CalibrationError(
                f"image_size: ({width}, {height}) is not a camera image size; expected width "
                f"and height <= {MAX_IMAGE_SIDE} pixels"
            )
        _check_focal_lengths(K, width, height)
        if abs(K[0, 1]) > K[0, 0]:
            raise CalibrationError(
                f"K: skew K[0, 1]={float(K[0, 1])!r} is larger than fx={float(K[0, 0])!r} "
                "(more than a 45 degree shear); expected |skew| <= fx (usually 0)"
            )

        cx, cy = K[0, 2], K[1, 2]
        if not (-width <= cx <= 2 * width and -height <= cy <= 2 * height):
            raise CalibrationError(
                f"K: principal point ({float(cx)!r}, {float(cy)!r}) lies far outside the {width}x{height} image "
                f"(allowed cx in [{-width}, {2 * width}], cy in [{-height}, {2 * height}]); "
                "wrong image size or a matrix for another resolution?"
            )

        model = canonical_distortion_model(self.distortion_model)
        dist = _float_array(self.distortion, "distortion").reshape(-1)
        if not np.isfinite(dist).all():
            raise CalibrationError(f"distortion: contains non-finite values: {dist.tolist()}")
        if dist.size and np.abs(dist).max() > MAX_DISTORTION_COEFF:
            raise CalibrationError(
                f"distortion: implausible coefficients {dist.tolist()}; expected each within "
                f"+-{MAX_DISTORTION_COEFF:g} (real lenses stay far below)"
            )
        dist = _canonical_distortion(dist, model)

        for attr in ("name", "frame_id"):
            value = getattr(self, attr)
            if value is not None and not isinstance(value, str):
                raise CalibrationError(f"{attr}: expected a string or None, got {value!r}")

        object.__setattr__(self, "K", _readonly(K))
        object.__setattr__(self, "image_size", (width, height))
        object.__setattr__(self, "distortion", _readonly(dist))
        object.__setattr__(self, "distortion_model", model)

    # ------------------------------------------------------------------ basic properties
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def skew(self) -> float:
        return float(self.K[0, 1])

    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def image_hw(self) -> tuple[int, int]:
        """(height, width), the order ``runtime/mapping.py`` takes."""
        return self.image_size[1], self.image_size[0]

    @property
    def is_distorted(self) -> bool:
        return bool(np.any(self.distortion != 0))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            np.array_equal(self.K, other.K)
            and self.image_size == other.image_size
            and self.distortion_model == other.distortion_model
            and np.array_equal(self.distortion, other.distortion)
            and self.name == other.name
            and self.frame_id == other.frame_id
        )

    __hash__ = None  # type: ignore[assignment]  # mutable-looking arrays: not hashable

    def __repr__(self) -> str:
        return (
            f"Camera(fx={self.fx:.6g}, fy={self.fy:.6g}, cx={self.cx:.6g}, cy={self.cy:.6g}, "
            f"image_size={self.image_size}, distortion_model={self.distortion_model!r}, "
            f"distortion={self.distortion.tolist()}, name={self.name!r})"
        )

    def replace(self, **changes: Any) -> Camera:
        """Copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------ resolution changes
    def scaled(self, new_width: int, new_height: int) -> Camera:
        """The camera of the image resized to ``new_width`` x ``new_height`` (e.g. with ``cv2.resize``).

        Image edges map onto each other (pixel centres at integers, see the module docstring):
        fx' = fx * sx, cx' = (cx + 1/2) * sx - 1/2 with sx = new_width / width (same for y);
        skew scales with sx. Distortion acts on normalised coordinates and does not change.
        """
        new_width = _as_int(new_width, "new_width")
        new_height = _as_int(new_height, "new_height")
        if new_width <= 0 or new_height <= 0:
            raise CalibrationError(f"scaled: new size must be positive, got ({new_width}, {new_height})")
        sx = new_width / self.width
        sy = new_height / self.height
        K = np.array(self.K)
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return dataclasses.replace(self, K=K, image_size=(new_width, new_height))

    def cropped(self, x0: int, y0: int, width: int, height: int) -> Camera:
        """The camera of the crop ``image[y0:y0 + height, x0:x0 + width]`` (must lie inside the image)."""
        x0, y0 = _as_int(x0, "x0"), _as_int(y0, "y0")
        width, height = _as_int(width, "width"), _as_int(height, "height")
        if x0 < 0 or y0 < 0 or width <= 0 or height <= 0 or x0 + width > self.width or y0 + height > self.height:
            raise CalibrationError(
                f"cropped: crop (x0={x0}, y0={y0}, width={width}, height={height}) is empty or leaves the "
                f"{self.width}x{self.height} image"
            )
        K = np.array(self.K)
        K[0, 2] -= x0
        K[1, 2] -= y0
        return dataclasses.replace(self, K=K, image_size=(width, height))

    # ------------------------------------------------------------------ projection
    @cached_property
    def max_valid_radius(self) -> float:
        """Largest undistorted radius (r = |(x, y)| for plumb_bob, theta = atan(r) for equidistant)
        up to which the radial distortion keeps increasing (inf when undistorted / never folds).

        Beyond it a polynomial distortion model folds back and would map points far outside the
        field of view into the image, so :meth:`project` marks them as outside.
        """
        if not self.is_distorted:
            return math.inf
        d = self.distortion
        if self.distortion_model == EQUIDISTANT:
            theta = np.linspace(0.0, math.pi / 2, 20001)
            t2 = theta * theta
            theta_d = theta * (1 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))
            return _first_fold(theta, theta_d)
        # r up to 20 (87 degrees off axis) covers any real lens; sampled densely near the axis.
        r = np.concatenate([np.linspace(0.0, 2.0, 20001), np.linspace(2.0, 20.0, 18001)[1:]])
        k = np.zeros(8)
        k[: d.size] = d
        r2 = r * r
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            num = 1 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]))
            den = 1 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]))
            rd = r * num / den
        return _first_fold(r, rd)

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Apply the lens distortion to normalised coordinates (N, 2) -> distorted (N, 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        x, y = xy[:, 0], xy[:, 1]
        d = self.distortion
        if not self.is_distorted:
            return xy.copy()
        r2 = x * x + y * y
        if self.distortion_model == EQUIDISTANT:
            r = np.sqrt(r2)
            theta = np.arctan(r)
            t2 = theta * theta
            theta_d = theta * (1 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))
            # theta_d / r -> 1 as r -> 0 (the optical axis itself).
            with np.errstate(divide="ignore", invalid="ignore"):
                scale = np.where(r > 1e-12, theta_d / r, 1.0)
            return np.stack([x * scale, y * scale], axis=1)
        k = np.zeros(8)
        k[: d.size] = d
        k1, k2, p1, p2, k3, k4, k5, k6 = k
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Project points given in the camera frame into the (distorted) image.

        Args:
            points_cam: (N, 3) points in metres in the camera frame (z forward).

        Returns:
            uv: (N, 2) float64 pixel positions (u = column, v = row); NaN where z <= 0.
            z: (N,) float64 depth in metres.
            in_image: (N,) bool, z > 0 and uv inside [-1/2, W - 1/2) x [-1/2, H - 1/2) (the image
                area with pixel centres at integers, as in ``runtime/mapping.py``), and within
                :attr:`max_valid_radius` for distorted cameras.
        """
        pts = as_points(points_cam, "points_cam")
        z = pts[:, 2].copy()
        front = z > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = pts[:, :2] / z[:, None]
        xy[~front] = np.nan
        xy_d = self.distort_normalized(xy)
        K = self.K
        uv = np.empty_like(xy_d)
        uv[:, 0] = K[0, 0] * xy_d[:, 0] + K[0, 1] * xy_d[:, 1] + K[0, 2]
        uv[:, 1] = K[1, 1] * xy_d[:, 1] + K[1, 2]
        with np.errstate(invalid="ignore"):
            in_image = front & np.isfinite(uv).all(axis=1)
            in_image &= (uv[:, 0] >= -0.5) & (uv[:, 0] < self.width - 0.5)
            in_image &= (uv[:, 1] >= -0.5) & (uv[:, 1] < self.height - 0.5)
            if self.is_distorted:
                r = np.hypot(xy[:, 0], xy[:, 1])
                radius = np.arctan(r) if self.distortion_model == EQUIDISTANT else r
                in_image &= radius < self.max_valid_radius
        return uv, z, in_image

    def undistort_points(self, uv: np.ndarray, normalized: bool = False) -> np.ndarray:
        """Remove the lens distortion from pixel positions.

        Args:
            uv: (N, 2) distorted pixel positions.
            normalized: return normalised coordinates (x, y) = (X/Z, Y/Z) instead of undistorted
                pixels (K applied again).

        Returns:
            (N, 2) float64. Solved iteratively with OpenCV (up to 100 iterations, 1e-15 tolerance in normalised units),
            so positions near or beyond :attr:`max_valid_radius` are not reliable.
        """
        import cv2

        pix = np.asarray(uv, dtype=np.float64)
        if pix.ndim != 2 or pix.shape[1] != 2:
            raise InputError(f"uv: expected an (N, 2) array of pixel positions, got shape {pix.shape}")
        if pix.shape[0] == 0:
            return np.zeros((0, 2))
        K = self.K
        # Normalise here (OpenCV ignores skew) and let OpenCV invert the distortion with K = I.
        yd = (pix[:, 1] - K[1, 2]) / K[1, 1]
        xd = (pix[:, 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        if not self.is_distorted:
            xy = np.stack([xd, yd], axis=1)
        else:
            src = np.ascontiguousarray(np.stack([xd, yd], axis=1).reshape(-1, 1, 2))
            D = np.array(self.distortion)
            eye = np.eye(3)
            if self.distortion_model == EQUIDISTANT:
                criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
                xy = cv2.fisheye.undistortPoints(src, eye, D, R=eye, P=eye, criteria=criteria)
            else:
                criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
                xy = cv2.undistortPoints(src, eye, D, R=eye, P=eye, criteria=criteria)
            xy = xy.reshape(-1, 2).astype(np.float64)
        if normalized:
            return xy
        return np.stack([K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]], axis=1)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain-Python (JSON / YAML safe) description; :meth:`from_dict` reads it back exactly."""
        out: dict[str, Any] = {
            "K": [[float(v) for v in row] for row in self.K],
            "image_size": [self.width, self.height],
            "distortion_model": self.distortion_model,
            "distortion": [float(v) for v in self.distortion],
        }
        if self.name is not None:
            out["name"] = self.name
        if self.frame_id is not None:
            out["frame_id"] = self.frame_id
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Camera:
        """Camera from :meth:`to_dict`'s layout (``K``, ``image_size`` required; the rest optional)."""
        if not isinstance(data, Mapping):
            raise CalibrationError(f"camera dict: expected a mapping, got {type(data).__name__}")
        for key in ("K", "image_size"):
            if key not in data:
                raise CalibrationError(f"camera dict: missing key {key!r}")
        unknown = set(data) - {"K", "image_size", "distortion", "distortion_model", "name", "frame_id"}
        if unknown:
            raise CalibrationError(f"camera dict: unknown keys {sorted(unknown)}")
        return cls(
            K=data["K"],
            image_size=tuple(data["image_size"]),
            distortion=data.get("distortion", np.zeros(5)),
            distortion_model=data.get("distortion_model", PLUMB_BOB),
            name=data.get("name"),
            frame_id=data.get("frame_id"),
        )


def as_points(points: np.ndarray, what: str) -> np.ndarray:
    """(N, 3) float64 view/copy of ``points``; InputError naming ``what`` for another shape."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{what}: expected an (N, 3) array of points, got shape {pts.shape}")
    return pts


def intrinsic_matrix(fx: float, fy: float, cx: float, cy: float, skew: float = 0.0) -> np.ndarray:
    """(3, 3) float64 K from its entries."""
    return np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


__all__: Sequence[str] = (
    "CalibrationError",
    "Camera",
    "as_points",
    "EQUIDISTANT",
    "PLUMB_BOB",
    "canonical_distortion_model",
    "intrinsic_matrix",
)
