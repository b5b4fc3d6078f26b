"""The TUM RGB-D benchmark layout (``rgbd_dataset_freiburg*``): lists, association, poses, cameras.

Layout::

    rgb.txt           "timestamp filename" lines (filename relative to the folder), '#' comments
    depth.txt         same, for 16-bit depth PNGs (5000 units per metre)
    groundtruth.txt   optional "timestamp tx ty tz qx qy qz qw" (camera-to-world, metres)
    rgb/, depth/      the images

Colour and depth are captured at different instants, so frames are built by **association**,
like TUM's ``associate.py``: every (rgb, depth) pair with |t_rgb - t_depth| <= max_dt is a
candidate; candidates are accepted greedily from the smallest time difference, each rgb and each
depth image used at most once; the frames are then ordered by rgb time. A frame's timestamp is
its rgb timestamp (TUM's depth images are registered to the rgb pixel grid).

Ground-truth pose at the rgb timestamp: **interpolated** (linear in translation, slerp in
rotation) between the two ground-truth samples around it when both are within ``max_dt``;
otherwise the **nearest** sample if it is within ``max_dt``; otherwise None (the motion-capture
system lost the camera).

Intrinsics: a calibration file in the folder (``calibration.yaml``, ``camera-intrinsics.txt``, ...)
wins; otherwise, when the folder name says which benchmark sensor recorded it (``freiburg1`` /
``fr1``, ``freiburg2`` / ``fr2``, ``freiburg3`` / ``fr3``), the benchmark's published colour-camera
calibration is used (:data:`PUBLISHED_CAMERAS`, logged); otherwise the intrinsics are unknown and
the caller must be given them. This module is the one reader of the layout, for the pairs builder
(training and benchmark pairs) and for the replay source.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from dinoreg_edge.calib.camera import Camera
from dinoreg_edge.calib.formats.discovery import find_calibration
from dinoreg_edge.core.text_rows import parse_floats, read_numeric_lines
from dinoreg_edge.data.scans import ScanFrame
from dinoreg_edge.errors import InputError

log = logging.getLogger(__name__)

TUM_DEPTH_FACTOR = 5000.0  # raw depth units per metre
TUM_MAX_DT = 0.02  # seconds: association tolerance (rgb <-> depth, image <-> ground truth)
RGB_LIST, DEPTH_LIST, GROUNDTRUTH = "rgb.txt", "depth.txt", "groundtruth.txt"
TUM_IMAGE_SIZE = (640, 480)

# The benchmark's published colour-camera calibrations ("File Formats" / "Intrinsic Camera
# Calibration of the Kinect" of the TUM RGB-D benchmark): fx, fy, cx, cy in pixels and the
# distortion d0..d4 in OpenCV order (k1, k2, p1, p2, k3). freiburg3's images were undistorted
# by the benchmark's authors, so its coefficients are zero.
PUBLISHED_CAMERAS: dict[str, tuple[tuple[float, float, float, float], tuple[float, ...]]] = {
    "freiburg1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
}
_SENSOR_RE = re.compile(r"(?:freiburg|fr)([123])(?![0-9])", re.IGNORECASE)


def read_tum_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """(timestamps (N,) float64 seconds, file names) of a TUM ``rgb.txt`` / ``depth.txt``."""
    rows = read_numeric_lines(path, "tum list", columns=None)
    ts, names = [], []
    for no, tokens in rows:
        if len(tokens) < 2:
            raise InputError(f"tum list {path}, line {no}: expected 'timestamp filename', got {' '.join(tokens)!r}")
        ts.append(parse_floats(tokens[:1], path, no, "tum list")[0])
        names.append(tokens[1])
    return np.asarray(ts, dtype=np.float64), names


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (N,), poses (N, 4, 4) float64 camera-to-world) of a TUM trajectory file, time-sorted."""
    rows = read_numeric_lines(path, "tum groundtruth", columns=8)
    if not rows:
        return np.zeros(0), np.zeros((0, 4, 4))
    vals = np.stack([parse_floats(t, path, no, "tum groundtruth") for no, t in rows])
    norms = np.linalg.norm(vals[:, 4:8], axis=1)
    if not np.all(np.isfinite(vals)) or np.any(norms < 1e-9):
        bad = int(np.argmax(~np.isfinite(vals).all(axis=1) | (norms < 1e-9)))
        raise InputError(f"tum groundtruth {path}, line {rows[bad][0]}: non-finite value or zero quaternion")
    order = np.argsort(vals[:, 0], kind="stable")
    vals = vals[order]
    poses = np.tile(np.eye(4), (len(vals), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(vals[:, 4:8]).as_matrix()  # scipy order: qx qy qz qw
    poses[:, :3, 3] = vals[:, 1:4]
    return vals[:, 0], poses


def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt: float) -> list[tuple[int, int]]:
    """One-to-one nearest-time matching of two timestamp lists (TUM ``associate.py`` semantics).

    Candidates are all (i, j) with |t_a[i] - t_b[j]| <= max_dt; they are accepted from the
    smallest difference up (ties: lower i, then lower j), skipping any whose i or j is taken.

    Returns:
        (i, j) index pairs sorted by t_a[i].
    """
    t_a = np.asarray(t_a, dtype=np.float64)
    t_b = np.asarray(t_b, dtype=np.float64)
    order_b = np.argsort(t_b, kind="stable")
    sb = t_b[order_b]
    lo = np.searchsorted(sb, t_a - max_dt, side="left")
    hi = np.searchsorted(sb, t_a + max_dt, side="right")
    cand: list[tuple[float, int, int]] = []
    for i in range(t_a.size):
        for k in range(lo[i], hi[i]):
            d = abs(t_a[i] - sb[k])
            if d <= max_dt:
                cand.append((d, i, int(order_b[k])))
    cand.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    pairs = []
    for _, i, j in cand:
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        pairs.append((i, j))
    pairs.sort(key=lambda p: (t_a[p[0]], p[0]))
    return pairs


def interpolate_pose(t: float, gt_t: np.ndarray, gt_poses: np.ndarray, max_dt: float) -> np.ndarray | None:
    """Pose (4, 4) at time ``t`` from a time-sorted trajectory (see the module docstring), or None."""
    n = gt_t.size
    if n == 0:
        return None
    k = int(np.searchsorted(gt_t, t, side="left"))
    if k < n and gt_t[k] == t:
        return gt_poses[k].copy()
    if 0 < k < n and t - gt_t[k - 1] <= max_dt and gt_t[k] - t <= max_dt:
        t0, t1 = gt_t[k - 1], gt_t[k]
        a = (t - t0) / (t1 - t0)
        P = np.eye(4)
        P[:3, 3] = (1 - a) * gt_poses[k - 1, :3, 3] + a * gt_poses[k, :3, 3]
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(gt_poses[k - 1 : k + 1, :3, :3]))
        P[:3, :3] = slerp([a]).as_matrix()[0]
        return P
    near = [j for j in (k - 1, k) if 0 <= j < n]
    j = min(near, key=lambda j: abs(gt_t[j] - t))
    return gt_poses[j].copy() if abs(gt_t[j] - t) <= max_dt else None


def is_tum(folder: Path) -> bool:
    """Whether ``folder`` is a TUM RGB-D sequence (it holds ``rgb.txt`` and ``depth.txt``)."""
    return (Path(folder) / RGB_LIST).is_file() and (Path(folder) / DEPTH_LIST).is_file()


@dataclass(frozen=True)
class TUMEntry:
    """One associated frame: its rgb / depth times (seconds) and files."""

    rgb_t: float
    rgb: Path
    depth_t: float
    depth: Path

    def __str__(self) -> str:
        return f"{self.rgb.name} + {self.depth.name}"


@dataclass(frozen=True)
class TUMSequence:
    """A TUM folder, read: associated frames in rgb-time order, the ground truth, what was unmatched."""

    folder: Path
    entries: list[TUMEntry]
    gt_times: np.ndarray  # (M,) seconds
    gt_poses: np.ndarray  # (M, 4, 4) camera-to-world
    unmatched: tuple[int, int]  # (rgb, depth) images left without a partner
    max_dt: float

    def image_size(self) -> tuple[int, int] | None:
        """(width, height) of the first readable colour image, or None when none can be read."""
        from dinoreg_edge.calib.formats import image_size_of

        for entry in self.entries:
            try:
                return image_size_of(entry.rgb)
            except ValueError:  # an unreadable image: the frame is skipped when loaded, try the next
                continue
        return None

    def pose(self, position: int) -> np.ndarray | None:
        """Ground-truth pose (4, 4) camera-to-world at entry ``position``'s rgb time, or None."""
        return interpolate_pose(self.entries[position].rgb_t, self.gt_times, self.gt_poses, self.max_dt)


def read_tum_sequence(folder: str | Path, max_dt: float = TUM_MAX_DT) -> TUMSequence:
    """Read a TUM folder's lists and ground truth and associate rgb with depth.

    Raises:
        InputError: the folder, ``rgb.txt`` or ``depth.txt`` is missing or a list is malformed.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"TUM sequence folder not found: {folder}")
    for name in (RGB_LIST, DEPTH_LIST):
        if not (folder / name).is_file():
            raise InputError(f"TUM sequence {folder}: no {name} (expected 'timestamp filename' lines)")
    if not (max_dt >= 0):
        raise InputError(f"max_dt must be >= 0 seconds, got {max_dt!r}")
    rgb_t, rgb_names = read_tum_list(folder / RGB_LIST)
    depth_t, depth_names = read_tum_list(folder / DEPTH_LIST)
    gt_times, gt_poses = np.zeros(0), np.zeros((0, 4, 4))
    if (folder / GROUNDTRUTH).is_file():
        gt_times, gt_poses = read_tum_trajectory(folder / GROUNDTRUTH)
    pairs = associate(rgb_t, depth_t, max_dt)
    entries = [
        TUMEntry(float(rgb_t[i]), folder / rgb_names[i], float(depth_t[j]), folder / depth_names[j]) for i, j in pairs
    ]
    return TUMSequence(
        folder, entries, gt_times, gt_poses, (rgb_t.size - len(pairs), depth_t.size - len(pairs)), float(max_dt)
    )


def published_sensor(folder: str | Path) -> str | None:
    """``freiburg1`` / ``freiburg2`` / ``freiburg3`` when the folder's name says so (``fr1``, ...), else None."""
    m = _SENSOR_RE.search(Path(folder).resolve().name)
    return f"freiburg{m.group(1)}" if m else None


def published_camera(sensor: str, image_size: tuple[int, int] = TUM_IMAGE_SIZE) -> Camera:
    """The benchmark's published calibration of ``sensor`` (a key of :data:`PUBLISHED_CAMERAS`)."""
    if sensor not in PUBLISHED_CAMERAS:
        raise InputError(f"unknown TUM sensor {sensor!r}; expected one of {', '.join(PUBLISHED_CAMERAS)}")
    (fx, fy, cx, cy), dist = PUBLISHED_CAMERAS[sensor]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return Camera(K=K, image_size=image_size, distortion=np.asarray(dist, np.float64), name=f"tum-{sensor}")


def tum_camera(folder: str | Path, image_size: tuple[int, int] | None) -> tuple[Camera, str] | None:
    """The camera of a TUM folder and where it came from, or None when unknown.

    A calibration file in the folder wins; then the published calibration of the sensor the folder
    name gives (logged, since it is an inference from a name). ``image_size`` (width, height) is
    used for calibration files that do not state one and checked against the published 640x480.
    """
    from dinoreg_edge.calib.formats import load_camera

    folder = Path(folder)
    path = find_calibration(folder)
    if path is not None:
        return load_camera(path, image_size=image_size), str(path)
    sensor = published_sensor(folder)
    if sensor is None:
        return None
    if image_size is not None and tuple(image_size) != TUM_IMAGE_SIZE:
        raise InputError(
            f"TUM sequence {folder}: the name says {sensor}, whose published calibration is for "
            f"640x480 images, but the images are {image_size[0]}x{image_size[1]}; put a "
            "calibration.yaml in the folder"
        )
    log.info(
        "TUM sequence %s: no calibration file, using the published %s colour-camera intrinsics "
        "(the folder name says %s)",
        folder,
        sensor,
        sensor,
    )
    return published_camera(sensor), f"published TUM {sensor} calibration (from the folder name)"


def no_intrinsics_message(folder: Path) -> str:
    """The error text for a TUM folder whose camera is unknown."""
    return (
        f"TUM sequence {folder}: no intrinsics. There is no calibration file in it and its name does not "
        "say which benchmark sensor recorded it (freiburg1 / fr1, freiburg2 / fr2, freiburg3 / fr3); give "
        "the calibration (deploy.yaml 'calibration:', K=<file | (3, 3) matrix>) or put calibration.yaml "
        "or camera-intrinsics.txt in the folder"
    )


def list_tum_frames(
    folder: str | Path, max_dt: float = TUM_MAX_DT, require_pose: bool = True
) -> tuple[TUMSequence, list[ScanFrame], list[int]]:
    """The associated frames that have a ground-truth pose, as :class:`ScanFrame` (index = position);
    with ``require_pose=False`` every associated frame (NaN pose where the ground truth has none).

    Returns:
        (the sequence, frames with a pose, positions skipped for having none).
    """
    seq = read_tum_sequence(folder, max_dt)
    frames, skipped = [], []
    for position, entry in enumerate(seq.entries):
        pose = seq.pose(position)
        if pose is None and not require_pose:
            pose = np.full((4, 4), np.nan)
        if pose is None:
            skipped.append(position)
            continue
        frames.append(ScanFrame(position, entry.rgb, entry.depth, pose))
    return seq, frames, skipped
