"""Kalibr camchain YAML (``camchain.yaml`` / ``camchain-imucam.yaml``)::

    cam0:
      camera_model: pinhole
      intrinsics: [fu, fv, pu, pv]
      distortion_model: radtan            # radtan (k1, k2, r1, r2), equidistant (k1..k4) or none
      distortion_coeffs: [k1, k2, r1, r2]
      resolution: [width, height]
      rostopic: /cam0/image_raw           # optional
      T_cam_imu: 4x4 list of rows         # optional (camchain-imucam)
      T_cn_cnm1: 4x4 list of rows         # optional (cam1 and up: previous camera -> this camera)
      T_cam_lidar: 4x4 list of rows       # optional, not Kalibr itself: LiDAR -> camera (or T_lidar_cam)

Only the ``pinhole`` camera model maps onto :class:`Camera` (omni, ds, eucm are refused). Kalibr's
radtan has 4 coefficients; a camera with k3 (or more) cannot be written as radtan.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.calib.camera import EQUIDISTANT, Camera, intrinsic_matrix
from dinoreg_edge.calib.extrinsics import validate_transform
from dinoreg_edge.calib.formats._common import (
    checked,
    dump_yaml,
    fail,
    floats,
    integer,
    load_yaml,
    numbers,
    require_key,
)
from dinoreg_edge.core.transforms import invert_transform

FORMAT = "kalibr camchain"
CAMERA_KEY = re.compile(r"^cam\d+$")


@dataclass(frozen=True, eq=False)
class KalibrCamera:
    """One ``camN`` entry of a camchain.

    Attributes:
        camera: the intrinsics (``name`` is the entry key, e.g. ``cam0``).
        T_cam_imu: optional (4, 4) IMU -> camera.
        T_cn_cnm1: optional (4, 4) previous camera (cam N-1) -> this camera.
        T_cam_lidar: optional (4, 4) LiDAR -> camera.
        rostopic: optional image topic.
        extra: other keys of the entry (cam_overlaps, timeshift_cam_imu, ...), kept for writing back.
    """

    camera: Camera
    T_cam_imu: np.ndarray | None = None
    T_cn_cnm1: np.ndarray | None = None
    T_cam_lidar: np.ndarray | None = None
    rostopic: str | None = None
    extra: Mapping[str, Any] | None = None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, KalibrCamera):
            return NotImplemented

        def same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
            return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))

        return (
            self.camera == other.camera
            and same(self.T_cam_imu, other.T_cam_imu)
            and same(self.T_cn_cnm1, other.T_cn_cnm1)
            and same(self.T_cam_lidar, other.T_cam_lidar)
            and self.rostopic == other.rostopic
            and dict(self.extra or {}) == dict(other.extra or {})
        )

    __hash__ = None  # type: ignore[assignment]


_KNOWN = {
    "camera_model",
    "intrinsics",
    "distortion_model",
    "distortion_coeffs",
    "resolution",
    "rostopic",
    "T_cam_imu",
    "T_cn_cnm1",
    "T_cam_lidar",
    "T_lidar_cam",
}


def _transform(entry: Mapping[str, Any], key: str, path: Any, cam: str) -> np.ndarray | None:
    if key not in entry:
        return None
    values = numbers(entry[key], FORMAT, path, f"{cam}.{key}", 16)
    return checked(FORMAT, path, lambda: validate_transform(values.reshape(4, 4), f"{cam}.{key}"))


def _parse_entry(cam: str, entry: Any, path: Any) -> KalibrCamera:
    if not isinstance(entry, Mapping):
        raise fail(FORMAT, path, f"{cam!r}: expected a mapping, got {type(entry).__name__}")
    model = str(require_key(entry, "camera_model", FORMAT, path, cam))
    if model != "pinhole":
        raise fail(FORMAT, path, f"{cam}.camera_model: only 'pinhole' is supported, got {model!r:.80}")
    fu, fv, pu, pv = numbers(require_key(entry, "intrinsics", FORMAT, path, cam), FORMAT, path, f"{cam}.intrinsics", 4)
    res = require_key(entry, "resolution", FORMAT, path, cam)
    if not isinstance(res, (list, tuple)) or len(res) != 2:
        raise fail(FORMAT, path, f"key '{cam}.resolution': expected [width, height], got {res!r:.80}")
    width = integer(res[0], FORMAT, path, f"{cam}.resolution")
    height = integer(res[1], FORMAT, path, f"{cam}.resolution")
    dist_model = str(require_key(entry, "distortion_model", FORMAT, path, cam))
    if dist_model not in ("radtan", "equidistant", "none"):
        raise fail(
            FORMAT, path, f"{cam}.distortion_model: expected radtan, equidistant or none, got {dist_model!r:.80}"
        )
    if dist_model == "none":
        coeffs = np.zeros(4)
        if "distortion_coeffs" in entry and np.any(
            numbers(entry["distortion_coeffs"], FORMAT, path, f"{cam}.distortion_coeffs") != 0
        ):
            raise fail(FORMAT, path, f"{cam}.distortion_coeffs: non-zero coefficients with distortion_model none")
    else:
        coeffs = numbers(
            require_key(entry, "distortion_coeffs", FORMAT, path, cam), FORMAT, path, f"{cam}.distortion_coeffs", 4
        )
    model = "equidistant" if dist_model == "equidistant" else "radtan"
    camera = checked(
        FORMAT,
        path,
        lambda: Camera(
            K=intrinsic_matrix(fu, fv, pu, pv),
            image_size=(width, height),
            distortion=coeffs,
            distortion_model=model,
            name=cam,
        ),
    )
    T_cam_lidar = _transform(entry, "T_cam_lidar", path, cam)
    if T_cam_lidar is None and "T_lidar_cam" in entry:
        T_cam_lidar = invert_transform(_transform(entry, "T_lidar_cam", path, cam))
    rostopic = entry.get("rostopic")
    extra = {k: v for k, v in entry.items() if k not in _KNOWN}
    return KalibrCamera(
        camera,
        _transform(entry, "T_cam_imu", path, cam),
        _transform(entry, "T_cn_cnm1", path, cam),
        T_cam_lidar,
        None if rostopic is None else str(rostopic),
        extra or None,
    )


def parse_kalibr_camchain(data: Any, path: Any = "<dict>") -> dict[str, KalibrCamera]:
    """Entries (``cam0``, ``cam1``, ... in file order) of an already parsed camchain mapping."""
    if not isinstance(data, Mapping):
        raise fail(FORMAT, path, f"expected a YAML mapping of camN entries, got {type(data).__name__}")
    cams = [k for k in data if isinstance(k, str) and CAMERA_KEY.match(k)]
    if not cams:
        raise fail(FORMAT, path, f"missing key 'cam0' (no camN entries; top-level keys: {list(data)})")
    return {cam: _parse_entry(cam, data[cam], path) for cam in cams}


def read_kalibr_camchain(path: str | os.PathLike[str]) -> dict[str, KalibrCamera]:
    """Read every camera of a camchain file."""
    path = Path(path)
    return parse_kalibr_camchain(load_yaml(path, FORMAT), path)


def read_kalibr_camera(path: str | os.PathLike[str], camera: str = "cam0") -> KalibrCamera:
    """Read one entry (default ``cam0``)."""
    chain = read_kalibr_camchain(path)
    if camera not in chain:
        raise fail(FORMAT, path, f"missing key {camera!r} (cameras in the file: {list(chain)})")
    return chain[camera]


def _entry_dict(entry: KalibrCamera, path: Any, cam: str) -> dict[str, Any]:
    c = entry.camera
    if c.skew != 0:
        raise fail(FORMAT, path, f"{cam}: Kalibr intrinsics [fu, fv, pu, pv] cannot hold skew {c.skew!r}")
    D = c.distortion
    if c.distortion_model == EQUIDISTANT:
        model, coeffs = "equidistant", D
    else:
        if np.any(D[4:] != 0):
            raise fail(
                FORMAT,
                path,
                f"{cam}: Kalibr radtan holds 4 coefficients (k1, k2, r1, r2); "
                f"this camera has k3..k6 = {D[4:].tolist()}",
            )
        model, coeffs = "radtan", D[:4]
    out: dict[str, Any] = {
        "camera_model": "pinhole",
        "intrinsics": [c.fx, c.fy, c.cx, c.cy],
        "distortion_model": model,
        "distortion_coeffs": floats(coeffs),
        "resolution": [c.width, c.height],
    }
    if entry.rostopic is not None:
        out["rostopic"] = entry.rostopic
    for key in ("T_cam_imu", "T_cn_cnm1", "T_cam_lidar"):
        T = getattr(entry, key)
        if T is not None:
            out[key] = [floats(row) for row in validate_transform(T, f"{cam}.{key}")]
    out.update(dict(entry.extra or {}))
    return out


def write_kalibr_camchain(
    path: str | os.PathLike[str], cameras: Mapping[str, KalibrCamera] | KalibrCamera | Camera
) -> None:
    """Write a camchain. A single Camera / KalibrCamera becomes ``cam0``."""
    if isinstance(cameras, Camera):
        cameras = KalibrCamera(cameras)
    if isinstance(cameras, KalibrCamera):
        cameras = {"cam0": cameras}
    data = {}
    for cam, entry in cameras.items():
        if not CAMERA_KEY.match(cam):
            raise fail(FORMAT, path, f"camera keys must look like cam0, cam1, ...; got {cam!r:.80}")
        data[cam] = _entry_dict(entry, path, cam)
    dump_yaml(Path(path), data)
