"""calib/: cameras, extrinsics, calibration files, perturbations.

References are independent of the code under test: OpenCV's projectPoints (pinhole, distortion,
fisheye), KITTI's own P2 @ R0_rect @ Tr_velo_to_cam formula parsed here by hand, cv2.resize for the
pixel-centre convention, and hand-written files in each format's published layout.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from realdata import KITTI, REDKITCHEN, require

from dinoreg_edge.calib.camera import CalibrationError, Camera, intrinsic_matrix
from dinoreg_edge.calib.extrinsics import (
    CameraLidarCalibration,
    RigidTransform,
    rotation_about_axis,
    rotation_angle_deg,
    validate_transform,
)
from dinoreg_edge.calib.formats import (
    KalibrCamera,
    KittiCalib,
    detect_format,
    kitti_from_camera_lidar,
    load_calibration,
    load_camera,
    read_kalibr_camchain,
    read_kitti_calib,
    read_opencv_yaml,
    read_ros_camera_info,
    save_calibration,
    write_3dmatch_intrinsics,
    write_kalibr_camchain,
    write_kitti_calib,
)
from dinoreg_edge.calib.perturb import (
    add_pixel_noise,
    perturb_focal,
    perturb_principal_point,
    perturb_rotation,
    perturb_translation,
    pixel_noise,
)
from dinoreg_edge.calib.projection import project_points
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.mapping import spatial_mapping

FRAMES = ("000000", "000001")
DIST5 = np.array([-0.28, 0.07, 1e-3, -5e-4, -0.01])


def _camera(dist=DIST5, model="plumb_bob", **kw) -> Camera:
    return Camera(intrinsic_matrix(520.5, 518.25, 322.7, 241.3), (640, 480), dist, model, **kw)


def _random_points(rng: np.random.Generator, n: int, max_tan: float) -> np.ndarray:
    z = rng.uniform(0.5, 20.0, n)
    xy = rng.uniform(-max_tan, max_tan, (n, 2)) * z[:, None]
    return np.column_stack([xy, z])


def _kitti_raw(path: Path) -> dict[str, np.ndarray]:
    """The test's own parser: KEY: numbers lines."""
    out = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            key, values = line.split(":", 1)
            out[key.strip()] = np.array(values.split(), dtype=np.float64)
    return out


def _kitti_frame(frame: str):
    root = require(KITTI)
    calib = load_calibration(root / "calib" / f"{frame}.txt", image_path=root / "image_2" / f"{frame}.png")
    points = np.fromfile(root / "velodyne" / f"{frame}.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
    return root, calib, points.astype(np.float64)


# ----------------------------------------------------------------------------- (a) KITTI projection
@pytest.mark.parametrize("frame", FRAMES)
def test_kitti_projection_matches_opencv_and_kitti_formula(frame):
    root, calib, pts = _kitti_frame(frame)
    image = cv2.imread(str(root / "image_2" / f"{frame}.png"))
    assert calib.camera.image_size == (image.shape[1], image.shape[0])
    uv, z, in_image = calib.project_lidar(pts)
    front = z > 0

    # KITTI's formula, from a parser written here: P2 @ R0_rect @ Tr_velo_to_cam @ [x; 1].
    raw = _kitti_raw(root / "calib" / f"{frame}.txt")
    R0 = np.eye(4)
    R0[:3, :3] = raw["R0_rect"].reshape(3, 3)
    Tr = np.vstack([raw["Tr_velo_to_cam"].reshape(3, 4), [0, 0, 0, 1]])
    h = np.column_stack([pts, np.ones(len(pts))]) @ (raw["P2"].reshape(3, 4) @ R0 @ Tr).T
    assert np.array_equal(h[:, 2] > 0, front)  # same depth sign (h_z is the camera-2 depth)
    np.testing.assert_allclose(h[:, 2], z, rtol=0, atol=1e-12)
    err_kitti = np.abs(h[front, :2] / h[front, 2:3] - uv[front]).max()

    # OpenCV with the composed transform (rotation passed as its 3x3 matrix: exact).
    T = calib.T_cam_lidar
    K = np.array(calib.camera.K)
    ref, _ = cv2.projectPoints(pts[front], np.ascontiguousarray(T[:3, :3]), T[:3, 3].copy(), K, np.zeros(5))
    err_cv2 = np.abs(ref.reshape(-1, 2) - uv[front]).max()

    # OpenCV with a Rodrigues vector: cv2.Rodrigues orthonormalises the rotation, and KITTI's is
    # orthonormal to ~5e-8 only, so in-image points move by ~1e-5 px; projecting with that
    # orthonormal rotation ourselves agrees with OpenCV again.
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    ref_r, _ = cv2.projectPoints(pts[front], rvec, T[:3, 3].copy(), K, np.zeros(5))
    err_rod = np.abs(ref_r.reshape(-1, 2) - uv[front])[in_image[front]].max()
    R_orth, _ = cv2.Rodrigues(rvec)
    uv_orth, _, _ = calib.camera.project(pts @ R_orth.T + T[:3, 3])
    err_rod_orth = np.abs(ref_r.reshape(-1, 2) - uv_orth[front])[in_image[front]].max()

    uv_rt, z_rt = project_points(pts, K, T)  # the runtime's pinhole projection
    err_runtime = np.abs(uv_rt[front] - uv[front]).max()

    print(
        f"\nKITTI {frame}: {len(pts)} points, {front.sum()} in front, {in_image.sum()} in the "
        f"{calib.camera.width}x{calib.camera.height} image; max |uv diff| px over points in front: "
        f"KITTI formula {err_kitti:.3g}, cv2.projectPoints(R) {err_cv2:.3g}, runtime {err_runtime:.3g}; "
        f"in image: cv2 Rodrigues rvec {err_rod:.3g} (same rotation orthonormalised: {err_rod_orth:.3g})"
    )
    assert err_kitti <= 1e-6
    assert err_cv2 <= 1e-6
    assert err_runtime <= 1e-6
    assert err_rod <= 1e-4 and err_rod_orth <= 1e-6
    assert in_image.sum() > 15000


# ----------------------------------------------------------------------------- (b) distortion
@pytest.mark.parametrize(
    "dist", [DIST5, np.array([0.1, -0.05, 2e-3, 1e-3, 0.01, 0.05, -0.02, 0.01])], ids=["plumb_bob5", "rational8"]
)
def test_distorted_projection_matches_opencv(dist):
    cam = _camera(dist)
    pts = _random_points(np.random.default_rng(0), 5000, 0.7)
    uv, z, in_image = cam.project(pts)
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), np.array(cam.K), np.array(cam.distortion))
    err = np.abs(ref.reshape(-1, 2) - uv).max()
    print(
        f"\ndistortion {dist.size} coeffs: max |ours - cv2.projectPoints| = {err:.3g} px over {len(pts)} points "
        f"({in_image.sum()} in image)"
    )
    assert err <= 1e-6
    # undistortion inverts it for the points inside the image
    back = cam.undistort_points(uv[in_image])
    ideal = pts[in_image, :2] / pts[in_image, 2:] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
    err_und = np.abs(back - ideal).max()
    print(f"undistort_points round trip: {err_und:.3g} px")
    assert err_und <= 1e-6


def test_fisheye_projection_matches_opencv():
    cam = _camera(np.array([0.05, -0.01, 3e-3, -1e-3]), "equidistant")
    pts = _random_points(np.random.default_rng(1), 5000, 2.0)
    uv, _, _ = cam.project(pts)
    ref, _ = cv2.fisheye.projectPoints(
        pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.array(cam.K), np.array(cam.distortion)
    )
    err = np.abs(ref.reshape(-1, 2) - uv).max()
    print(f"\nfisheye: max |ours - cv2.fisheye.projectPoints| = {err:.3g} px")
    assert err <= 1e-6
    back = cam.undistort_points(uv, normalized=True)
    assert np.abs(back - pts[:, :2] / pts[:, 2:]).max() <= 1e-8


def test_distortion_fold_over_is_not_in_image():
    # r_d = r (1 - 0.5 r^2) peaks at r = sqrt(2/3); a point at r = 1.2 folds back to r_d = 0.336.
    cam = _camera(np.array([-0.5, 0, 0, 0, 0]))
    assert cam.max_valid_radius == pytest.approx(math.sqrt(2 / 3), abs=1e-3)
    pts = np.array([[1.2, 0.0, 1.0], [0.3, 0.0, 1.0], [0.0, 0.0, -1.0]])
    uv, z, in_image = cam.project(pts)
    assert -0.5 <= uv[0, 0] < cam.width - 0.5  # lands in the image ...
    assert in_image.tolist() == [False, True, False]  # ... but is marked outside
    assert np.isnan(uv[2]).all()


# ----------------------------------------------------------------------------- (c) formats
def test_read_real_redkitchen_intrinsics():
    path = require(REDKITCHEN) / "camera-intrinsics.txt"
    assert detect_format(path) == "3dmatch"
    cam = load_calibration(path)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (585.0, 585.0, 320.0, 240.0)
    assert cam.image_size == (640, 480) and not cam.is_distorted
    assert load_camera(path, image_size=(320, 240)).image_size == (320, 240)


ODD = intrinsic_matrix(585.123456789012345, 584.987654321, 320.1234567, 239.87654321)


@pytest.mark.parametrize(
    "fmt, suffix, camera",
    [
        ("3dmatch", ".txt", Camera(ODD, (640, 480))),
        ("ros", ".yaml", Camera(ODD, (640, 480), DIST5, name="narrow_stereo")),
        ("ros", ".yaml", Camera(ODD, (640, 480), np.arange(1, 9) * 1e-3, "rational_polynomial")),
        ("ros", ".yaml", Camera(ODD, (640, 480), [0.1, 0.01, -0.001, 1e-4], "equidistant", name="fish")),
        ("opencv", ".yaml", Camera(ODD, (1280, 720), DIST5, name="left", frame_id="cam_left")),
        ("opencv", ".xml", Camera(ODD, (1280, 720), DIST5)),
        ("opencv", ".json", Camera(ODD, (1280, 720), [0.1, 0.01, -0.001, 1e-4], "equidistant")),
        ("kalibr", ".yaml", Camera(ODD, (752, 480), [-0.28, 0.07, 1e-4, -2e-5], "radtan", name="cam0")),
        ("kalibr", ".yaml", Camera(ODD, (752, 480), [0.1, 0.01, -0.001, 1e-4], "equidistant", name="cam0")),
    ],
)
def test_format_round_trip(tmp_path, fmt, suffix, camera):
    path = tmp_path / f"calib{suffix}"
    save_calibration(path, camera, fmt)
    assert detect_format(path) == fmt
    back = load_calibration(path, image_size=camera.image_size)
    assert back == camera, (back, camera)


def test_kitti_round_trips(tmp_path):
    src = require(KITTI) / "calib" / "000000.txt"
    raw = read_kitti_calib(src)
    assert raw.variant == "object" and sorted(raw.P) == [0, 1, 2, 3] and raw.Tr_imu_to_velo is not None
    write_kitti_calib(tmp_path / "obj.txt", raw)
    assert read_kitti_calib(tmp_path / "obj.txt") == raw

    # odometry layout (P0..P3, Tr): T_cam_lidar = [I | t_i] @ Tr
    odo = KittiCalib(raw.P, raw.Tr_velo_to_cam, None, None, "odometry")
    write_kitti_calib(tmp_path / "odo.txt", odo)
    text = (tmp_path / "odo.txt").read_text()
    assert "\nTr: " in text and "R0_rect" not in text
    back = read_kitti_calib(tmp_path / "odo.txt")
    assert back == odo
    cl = load_calibration(tmp_path / "odo.txt", camera=3, image_size=(1242, 375))
    t3 = np.linalg.solve(raw.P[3][:, :3], raw.P[3][:, 3])
    expected = np.vstack([raw.Tr_velo_to_cam, [0, 0, 0, 1]])
    expected[:3, 3] += t3
    np.testing.assert_allclose(cl.T_cam_lidar, expected, atol=1e-15)

    # any CameraLidarCalibration -> KITTI file -> the same calibration, exactly
    calib = load_calibration(src, image_size=(1242, 375))
    save_calibration(tmp_path / "mine.txt", calib, "kitti")
    assert load_calibration(tmp_path / "mine.txt", image_size=(1242, 375)) == calib
    assert kitti_from_camera_lidar(calib, variant="odometry").variant == "odometry"


def test_kalibr_chain_with_extrinsics_round_trip(tmp_path):
    T_imu = np.eye(4)
    T_imu[:3, :3] = rotation_about_axis([0.3, -1.0, 0.2], 0.7)
    T_imu[:3, 3] = [0.01, -0.065, 0.002]
    T_pair = np.eye(4)
    T_pair[:3, 3] = [-0.11, 0.0004, 0.0007]
    T_lidar = np.eye(4)
    T_lidar[:3, :3] = rotation_about_axis([1, 0, 0], -math.pi / 2)
    T_lidar[:3, 3] = [0.0, -0.08, -0.05]
    chain = {
        "cam0": KalibrCamera(
            Camera(ODD, (752, 480), [-0.28, 0.07, 1e-4, -2e-5], "radtan", name="cam0"),
            T_cam_imu=T_imu,
            T_cam_lidar=T_lidar,
            rostopic="/cam0/image_raw",
            extra={"cam_overlaps": [1], "timeshift_cam_imu": 0.0012},
        ),
        "cam1": KalibrCamera(
            Camera(ODD, (752, 480), [-0.27, 0.06, 1e-4, 1e-5], "radtan", name="cam1"),
            T_cn_cnm1=T_pair,
            rostopic="/cam1/image_raw",
        ),
    }
    path = tmp_path / "camchain-imucam.yaml"
    write_kalibr_camchain(path, chain)
    assert read_kalibr_camchain(path) == chain
    cl = load_calibration(path)
    assert isinstance(cl, CameraLidarCalibration) and np.array_equal(cl.T_cam_lidar, T_lidar)
    assert load_calibration(path, camera="cam1") == chain["cam1"].camera


def test_camera_dict_round_trip():
    cam = _camera(name="c", frame_id="f")
    assert Camera.from_dict(json.loads(json.dumps(cam.to_dict()))) == cam


def test_hand_written_files_in_published_layouts(tmp_path):
    (tmp_path / "ros.yaml").write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: narrow_stereo\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
        "  data: [525.0, 0, 319.5, 0, 525.0, 239.5, 0, 0, 1]\ndistortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.1, -0.2, 0.001, 0.002, 0.0]\n"
        "rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
        "projection_matrix:\n  rows: 3\n  cols: 4\n  data: [525.0, 0, 319.5, 0, 0, 525.0, 239.5, 0, 0, 0, 1, 0]\n"
    )
    (tmp_path / "ocv.yml").write_text(
        "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n   rows: 3\n"
        "   cols: 3\n   dt: d\n   data: [ 525., 0., 319.5, 0., 525., 239.5, 0., 0., 1. ]\n"
        "distortion_coefficients: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n"
        "   data: [ 0.1, -0.2, 1.0e-03, 2.0e-03, 0. ]\n"
    )
    (tmp_path / "camchain.yaml").write_text(
        "cam0:\n  cam_overlaps: [1]\n  camera_model: pinhole\n  distortion_coeffs: [0.1, -0.2, 0.001, 0.002]\n"
        "  distortion_model: radtan\n  intrinsics: [525.0, 525.0, 319.5, 239.5]\n  resolution: [640, 480]\n"
        "  rostopic: /cam0/image_raw\n"
    )
    expected = Camera(intrinsic_matrix(525.0, 525.0, 319.5, 239.5), (640, 480), [0.1, -0.2, 0.001, 0.002, 0.0])
    assert read_ros_camera_info(tmp_path / "ros.yaml") == expected.replace(name="narrow_stereo")
    assert read_opencv_yaml(tmp_path / "ocv.yml") == expected
    assert load_camera(tmp_path / "camchain.yaml") == expected.replace(name="cam0")
    assert [detect_format(tmp_path / n) for n in ("ros.yaml", "ocv.yml", "camchain.yaml")] == [
        "ros",
        "opencv",
        "kalibr",
    ]


# ----------------------------------------------------------------------------- (d) validation
K_OK = intrinsic_matrix(500.0, 500.0, 320.0, 240.0)


def _bad_K(**entries):
    K = K_OK.copy()
    for key, value in entries.items():
        K[int(key[1]), int(key[2])] = value
    return K


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"K": _bad_K(k00=0.0)}, ["K", "fx=0.0"]),
        ({"K": _bad_K(k11=-5.0)}, ["K", "fy=-5.0"]),
        ({"K": np.eye(3)[:2]}, ["K", "(2, 3)"]),
        ({"K": _bad_K(k02=np.nan)}, ["K", "non-finite"]),
        ({"K": _bad_K(k21=0.5)}, ["K", "last row", "0.5"]),
        ({"K": _bad_K(k02=5000.0)}, ["principal point", "5000"]),
        ({"image_size": (0, 480)}, ["image_size", "(0, 480)"]),
        ({"image_size": (640.5, 480)}, ["image_size width", "640.5"]),
        ({"distortion": np.zeros(6)}, ["distortion", "got 6"]),
        ({"distortion": [0.1, np.inf, 0, 0]}, ["distortion", "non-finite"]),
        ({"distortion_model": "omni"}, ["distortion_model", "'omni'"]),
    ],
)
def test_camera_validation_names_the_field(kwargs, words):
    args = {"K": K_OK, "image_size": (640, 480), **kwargs}
    with pytest.raises(CalibrationError) as info:
        Camera(**args)
    for word in words:
        assert word in str(info.value), (word, str(info.value))
    assert isinstance(info.value, InputError) and isinstance(info.value, ValueError)


def _rot(scale=1.0, flip=False):
    T = np.eye(4)
    T[:3, :3] = rotation_about_axis([1, 2, 3], 0.4) * scale
    if flip:
        T[:3, 0] *= -1
    return T


@pytest.mark.parametrize(
    "T, words",
    [
        (np.eye(3), ["T_cam_lidar", "(3, 3)"]),
        (_rot(1.01), ["not orthonormal", "0.0201", "0.0001"]),
        (_rot(flip=True), ["determinant -1", "reflection"]),
        (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), ["last row", "[0.0, 0.0, 1.0, 1.0]"]),
        (np.full((4, 4), np.nan), ["non-finite"]),
    ],
)
def test_transform_validation_names_the_check(T, words):
    with pytest.raises(CalibrationError) as info:
        CameraLidarCalibration(Camera(K_OK, (640, 480)), T)
    for word in words:
        assert word in str(info.value), (word, str(info.value))


def test_transform_accepts_small_rounding_and_3x4():
    R = rotation_about_axis([0, 0, 1], 0.3) + 2e-5  # 7-digit files are ~1e-7 off; this (~5e-5) still passes
    assert validate_transform(np.column_stack([R, [1, 2, 3]])).shape == (4, 4)
    T = RigidTransform.from_rt(rotation_about_axis([1, 1, 0], 1.0), [0.5, -1, 2])
    pts = np.random.default_rng(3).normal(size=(10, 3))
    np.testing.assert_allclose(T.inverse().apply(T.apply(pts)), pts, atol=1e-12)
    np.testing.assert_allclose((T @ T.inverse()).matrix, np.eye(4), atol=1e-12)
    np.testing.assert_allclose((T @ T).apply(pts), T.apply(T.apply(pts)), atol=1e-12)


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


ROS_OK = (
    "image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [500, 0, 320, 0, 500, 240, 0, 0, 1]}\n"
    "distortion_model: plumb_bob\ndistortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n"
)


@pytest.mark.parametrize(
    "name, text, words",
    [
        (
            "ros.yaml",
            ROS_OK.replace("camera_matrix: {rows: 3, cols: 3, data: [500, 0, 320, 0, 500, 240, 0, 0, 1]}\n", ""),
            ["ros camera_info", "missing key 'camera_matrix'"],
        ),
        ("ros.yaml", ROS_OK.replace("image_height: 480\n", ""), ["missing key 'image_height'"]),
        (
            "ros.yaml",
            ROS_OK.replace("data: [500, 0, 320,", "data: [.nan, 0, 320,"),
            ["camera_matrix.data", "non-finite"],
        ),
        (
            "ros.yaml",
            ROS_OK.replace("320, 0, 500, 240, 0, 0, 1]", "320, 0, 500, 240, 0, 0]"),
            ["expected 9 numbers, got 8"],
        ),
        ("ros.yaml", ROS_OK.replace("data: [500, 0, 320,", "data: [-500, 0, 320,"), ["ros camera_info", "fx=-500"]),
        (
            "ocv.yaml",
            "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n",
            ["opencv filestorage", "missing key 'camera_matrix'"],
        ),
        (
            "chain.yaml",
            "cam0:\n  camera_model: pinhole\n  resolution: [640, 480]\n  distortion_model: radtan\n",
            ["kalibr camchain", "missing key 'intrinsics' in 'cam0'"],
        ),
        (
            "chain.yaml",
            "cam0:\n  camera_model: omni\n  intrinsics: [1, 500, 500, 320, 240]\n",
            ["only 'pinhole'", "'omni'"],
        ),
        (
            "kitti.txt",
            "P2: 1 0 0 0 0 1 0 0 0 0 1 0\nTr_velo_to_cam: 1 0 0 0 0 1 0 0 0 0 1 0\n",
            ["missing key 'R0_rect'"],
        ),
        (
            "kitti.txt",
            "P2: 1 0 0 0 0 1 0 0 0 0 1\nTr: 1 0 0 0 0 1 0 0 0 0 1 0\n",
            ["'P2'", "expected 12 numbers", "got 11"],
        ),
        ("kitti.txt", "P2: 700 0 600 0 0 700 180 0 0 0 1 0\nTr: 1 0 0 0 0 1 0 0 0 0 -1 0\n", ["Tr", "determinant -1"]),
        ("intr.txt", "585 0 320\n0 585 240\n0 0\n", ["3dmatch", "expected 9 numbers", "got 8"]),
        ("notes.txt", "hello: world\n", ["unknown format"]),
        ("empty.yaml", "", ["unknown format"]),
        ("list.yaml", "- 1\n- 2\n", ["unknown format"]),
    ],
)
def test_file_errors_name_the_key(tmp_path, name, text, words):
    path = _write(tmp_path, name, text)
    with pytest.raises(CalibrationError) as info:
        load_calibration(path)
    for word in words:
        assert word in str(info.value), (word, str(info.value))
    if "unknown format" not in words:
        assert str(path) in str(info.value)


def test_other_load_errors(tmp_path):
    with pytest.raises(CalibrationError, match="does not exist"):
        load_calibration(tmp_path / "missing.yaml")
    ros = _write(tmp_path, "ros.yaml", ROS_OK)
    with pytest.raises(CalibrationError, match="unknown calibration format 'matlab'"):
        load_calibration(ros, format="matlab")
    with pytest.raises(CalibrationError, match="640x480 images but 1280x720"):
        load_calibration(ros, image_size=(1280, 720))
    with pytest.raises(CalibrationError, match="missing key 'cam3'"):
        load_calibration(
            _write(
                tmp_path,
                "c.yaml",
                "cam0:\n  camera_model: pinhole\n  intrinsics: [500, 500, 320, 240]\n"
                "  distortion_model: none\n  resolution: [640, 480]\n",
            ),
            camera="cam3",
        )
    with pytest.raises(CalibrationError, match="k3..k6"):
        save_calibration(tmp_path / "k.yaml", _camera(), "kalibr")
    with pytest.raises(CalibrationError, match="distortion"):
        write_3dmatch_intrinsics(tmp_path / "d.txt", _camera())


# ----------------------------------------------------------------------------- (e) scaling
@pytest.mark.parametrize("dist", [np.zeros(5), DIST5], ids=["pinhole", "distorted"])
def test_scaled_camera_matches_scaled_pixels(dist):
    cam = _camera(dist)
    pts = _random_points(np.random.default_rng(2), 2000, 0.6)
    uv, _, _ = cam.project(pts)
    for w, h in [(320, 240), (224, 168), (1280, 960)]:
        small = cam.scaled(w, h)
        uv_s, _, _ = small.project(pts)
        s = np.array([w / cam.width, h / cam.height])
        err = np.abs(uv_s - ((uv + 0.5) * s - 0.5)).max()
        assert err <= 1e-9, (w, h, err)
    back = cam.scaled(320, 240).scaled(640, 480)
    np.testing.assert_allclose(back.K, cam.K, rtol=0, atol=1e-12)
    crop = cam.cropped(100, 50, 400, 300)
    uv_c, _, in_c = crop.project(pts)
    assert np.abs(uv_c - (uv - [100, 50])).max() <= 1e-9
    assert crop.image_size == (400, 300)
    with pytest.raises(CalibrationError, match="leaves"):
        cam.cropped(300, 0, 400, 300)


def test_pixel_centre_convention_matches_cv2_resize():
    # A smooth blob at a known sub-pixel position; its intensity centroid after cv2.resize to half
    # size must sit where Camera.scaled puts the principal point: (c + 1/2) / 2 - 1/2.
    H, W = 120, 160
    u0, v0 = 71.3, 52.8
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    img = np.exp(-((uu - u0) ** 2 + (vv - v0) ** 2) / (2 * 4.0**2))
    cam = Camera(intrinsic_matrix(100.0, 100.0, u0, v0), (W, H)).scaled(W // 2, H // 2)
    for interp in (cv2.INTER_AREA, cv2.INTER_LINEAR):
        small = cv2.resize(img, (W // 2, H // 2), interpolation=interp)
        vs, us = np.mgrid[0 : H // 2, 0 : W // 2]
        centroid = np.array([(small * us).sum(), (small * vs).sum()]) / small.sum()
        assert np.abs(centroid - [cam.cx, cam.cy]).max() < 1e-6, (interp, centroid, cam.cx, cam.cy)


# ----------------------------------------------------------------------------- (f) field of view
@pytest.mark.parametrize("frame", FRAMES)
def test_kitti_fov_mask(frame):
    root, calib, pts = _kitti_frame(frame)
    mask = calib.fov_mask(pts)
    raw = _kitti_raw(root / "calib" / f"{frame}.txt")
    R0 = np.eye(4)
    R0[:3, :3] = raw["R0_rect"].reshape(3, 3)
    Tr = np.vstack([raw["Tr_velo_to_cam"].reshape(3, 4), [0, 0, 0, 1]])
    h = np.column_stack([pts, np.ones(len(pts))]) @ (raw["P2"].reshape(3, 4) @ R0 @ Tr).T
    W, H = calib.camera.image_size
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]
    expected = (h[:, 2] > 0) & (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)
    assert np.array_equal(mask, expected)
    kept = calib.lidar_to_camera(pts[mask])
    assert (kept[:, 2] > 0).all()
    # the runtime's mapping agrees on which points have a pixel
    sm = spatial_mapping(pts, calib.camera.K, calib.camera.image_hw, (26, 87), 3, calib.T_cam_lidar)
    assert np.array_equal(sm.valid, mask)
    print(
        f"\nKITTI {frame}: fov_mask keeps {mask.sum()} of {len(pts)} points ({mask.mean():.1%}); "
        f"{(h[:, 2] <= 0).sum()} behind the camera; kept depth {kept[:, 2].min():.2f}..{kept[:, 2].max():.2f} m"
    )


# ----------------------------------------------------------------------------- perturbations
def test_perturbations_are_exact_and_deterministic():
    cam = _camera()
    f2 = perturb_focal(cam, 0.02)
    assert f2.fx == pytest.approx(cam.fx * 1.02, rel=1e-15) and f2.fy == pytest.approx(cam.fy * 1.02, rel=1e-15)
    assert (f2.cx, f2.cy) == (cam.cx, cam.cy)
    p = perturb_principal_point(cam, (3.0, -2.0))
    assert (p.cx - cam.cx, p.cy - cam.cy) == pytest.approx((3.0, -2.0))
    p5 = perturb_principal_point(cam, 5.0, np.random.default_rng(7))
    assert math.hypot(p5.cx - cam.cx, p5.cy - cam.cy) == pytest.approx(5.0)
    with pytest.raises(CalibrationError, match="rng"):
        perturb_principal_point(cam, 5.0)

    T = RigidTransform.from_rt(rotation_about_axis([0.2, 1, 0.1], 0.5), [0.3, -0.2, 1.0])
    calib = CameraLidarCalibration(Camera(K_OK, (640, 480)), T.matrix)
    r1 = perturb_rotation(calib, 1.5, np.random.default_rng(11))
    r2 = perturb_rotation(calib, 1.5, np.random.default_rng(11))
    assert r1 == r2 and r1 != perturb_rotation(calib, 1.5, np.random.default_rng(12))
    dR = r1.T_cam_lidar[:3, :3] @ calib.T_cam_lidar[:3, :3].T
    assert rotation_angle_deg(dR) == pytest.approx(1.5, abs=1e-9)
    tr = perturb_translation(T, 0.05, np.random.default_rng(5))
    assert isinstance(tr, RigidTransform)
    assert np.linalg.norm(tr.translation - T.translation) == pytest.approx(0.05, abs=1e-12)
    np.testing.assert_array_equal(tr.rotation, T.rotation)
    m = perturb_translation(T.matrix, 0.05, 5)
    np.testing.assert_array_equal(m, tr.matrix)

    noise = pixel_noise(200_000, 1.5, np.random.default_rng(0))
    assert noise.shape == (200_000, 2) and abs(noise.std() - 1.5) < 0.01 and abs(noise.mean()) < 0.01
    uv = np.zeros((4, 2))
    np.testing.assert_array_equal(add_pixel_noise(uv, 2.0, 3), add_pixel_noise(uv, 2.0, 3))
    np.testing.assert_array_equal(pixel_noise(3, 0.0, 0), np.zeros((3, 2)))


def _listed(text: str, start: str, end: str) -> list[str]:
    """The comma / 'and' separated items of ``text`` between ``start`` and the next ``end``."""
    body = " ".join(text.split(start, 1)[1].split(end, 1)[0].replace("`", "").split())
    return [item.strip() for part in body.split(",") for item in part.split(" and ") if item.strip()]


def test_format_registry_matches_formats_and_the_docs(tmp_path):
    """One registry (calib/formats/registry.py) serves detect / load / save and FORMATS, and the docs
    agree with it: docs/design.md's list of calibration files, README.md's extension table (and its list
    of formats wherever it gives one)."""
    from dinoreg_edge.calib.formats import FORMATS
    from dinoreg_edge.calib.formats.registry import DETECTION_ORDER, REGISTRY

    assert FORMATS == tuple(REGISTRY) == ("3dmatch", "ros", "opencv", "kalibr", "kitti")
    assert sorted(f.name for f in DETECTION_ORDER) == sorted(FORMATS)
    titles = [f.title for f in REGISTRY.values()]
    assert all(f.description.startswith(f.title) for f in REGISTRY.values())

    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    assert "`calib/formats/registry.py` `REGISTRY`" in readme  # "Where an extension goes"
    for line in (line for line in readme.splitlines() if "readers/writers for " in line):
        assert _listed(line, "readers/writers for ", " files") == titles, line
    items = _listed((root / "docs" / "design.md").read_text(), "**Calibration**:", ";")
    assert len(items) == len(titles) and all(i.startswith(t) for i, t in zip(items, titles)), items

    # every registered format that writes reads back through detection, and its detector claims it
    lidar = CameraLidarCalibration(
        Camera(K_OK, (640, 480)), RigidTransform.from_rt(rotation_about_axis([0, 1, 0], 0.1), [0.1, 0.0, 0.2]).matrix
    )
    for fmt in REGISTRY.values():
        if fmt.write is None:
            continue
        path = tmp_path / f"{fmt.name}.{'txt' if fmt.name in ('3dmatch', 'kitti') else 'yaml'}"
        save_calibration(path, lidar, fmt.name)
        assert detect_format(path) == fmt.name
        np.testing.assert_allclose(load_camera(path, image_size=(640, 480)).K, lidar.camera.K, rtol=1e-12)
    with pytest.raises(CalibrationError, match="unknown calibration format 'matlab'"):
        save_calibration(tmp_path / "x.m", lidar, "matlab")
