"""Replay readers: 3DMatch / 7-Scenes (real redkitchen), KITTI object (real), and TUM, KITTI odometry,
Redwood on small fixtures written here in the real file layouts. Independent references: cv2 /
numpy file reads, a brute-force association, closed-form trajectories, KITTI's own projection formula.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinoreg_edge.devices.base import Frame, FrameSource
from dinoreg_edge.devices.replay import (
    KittiSource,
    RedwoodSource,
    ReplayError,
    ThreeDMatchSource,
    TUMSource,
    associate,
    detect_format,
    open_source,
)
from dinoreg_edge.errors import InputError

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
REDKITCHEN = DATA / "redkitchen"
KITTI_OBJECT = DATA / "kitti-object"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not available: {path} is absent (see shared/data/README.md)")
    return path


def _copy_frames(dst: Path, numbers: list[int]) -> Path:
    """A 3DMatch fixture folder: camera-intrinsics.txt and the given redkitchen frames."""
    src = _need(REDKITCHEN)
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy(src / "camera-intrinsics.txt", dst)
    for n in numbers:
        for suffix in ("color.jpg", "depth.png", "pose.txt"):
            shutil.copy(src / f"frame-{n:06d}.{suffix}", dst)
    return dst


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _write_tum_list(path: Path, header: str, rows: list[tuple[float, str]]) -> None:
    lines = [f"# {header}", "# file: 'rgbd_dataset_fixture.bag'", "# timestamp filename"]
    lines += [f"{t:.6f} {name}" for t, name in rows]
    path.write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------------------------------------
# 3DMatch / 7-Scenes
# ---------------------------------------------------------------------------------------------


def test_threedmatch_real_redkitchen_matches_files():
    scan = _need(REDKITCHEN)
    src = ThreeDMatchSource(scan, start=0, stop=21, step=5)
    assert isinstance(src, FrameSource)
    with src:
        assert src.num_recorded == 500 and len(src) == 5
        frames = list(src)
    assert [f.index for f in frames] == [0, 5, 10, 15, 20]
    for f in frames:
        assert isinstance(f, Frame) and f.is_rgbd and not f.is_lidar
        raw = cv2.imread(str(scan / f"frame-{f.index:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
        assert f.depth.dtype == np.float32 and f.depth.shape == (480, 640)
        np.testing.assert_array_equal(f.depth, raw.astype(np.float32) / np.float32(1000.0))
        np.testing.assert_array_equal(f.color, cv2.imread(str(scan / f"frame-{f.index:06d}.color.jpg")))
        np.testing.assert_array_equal(f.pose, np.loadtxt(scan / f"frame-{f.index:06d}.pose.txt"))
        assert f.camera.fx == 585 and f.camera.fy == 585 and (f.camera.cx, f.camera.cy) == (320, 240)
        assert f.camera.image_size == (640, 480)
        assert f.timestamp == pytest.approx(f.index / 30.0)
    assert src.bad_frames == 0 and src.dropped_frames == 0


def test_threedmatch_invalid_65535_becomes_zero(tmp_path):
    folder = _copy_frames(tmp_path / "scan", [0, 1])
    raw = cv2.imread(str(folder / "frame-000001.depth.png"), cv2.IMREAD_UNCHANGED)
    raw[100:110, 200:220] = 65535
    raw[0, 0] = 1234
    assert cv2.imwrite(str(folder / "frame-000001.depth.png"), raw)
    frames = list(ThreeDMatchSource(folder))
    d = frames[1].depth
    assert np.all(d[100:110, 200:220] == 0)
    assert d[0, 0] == pytest.approx(1.234)
    valid = (raw != 65535) & (raw != 0)
    np.testing.assert_allclose(d[valid], raw[valid] / 1000.0, rtol=1e-6)
    # depth_scale is honoured
    frames5 = list(ThreeDMatchSource(folder, depth_scale=5000))
    np.testing.assert_allclose(frames5[1].depth, d / 5.0, rtol=1e-6)


def test_threedmatch_corrupt_frames_are_skipped_and_counted(tmp_path):
    folder = _copy_frames(tmp_path / "scan", [0, 1, 2, 3, 4, 5])
    _truncate(folder / "frame-000002.depth.png")  # libpng read error
    _truncate(folder / "frame-000003.color.jpg", 0.7)  # OpenCV would silently grey-fill this one
    (folder / "frame-000005.pose.txt").write_text("not a pose\n")
    src = ThreeDMatchSource(folder)
    frames = list(src)
    assert [f.index for f in frames] == [0, 1, 4]
    assert src.bad_frames == 3
    np.testing.assert_array_equal(frames[2].color, cv2.imread(str(folder / "frame-000004.color.jpg")))


def test_threedmatch_timestamps_file_lists_frames(tmp_path):
    folder = _copy_frames(tmp_path / "scan", [0, 1, 2, 3])
    # frame 3 is on disk but not committed; the torn last line (no newline) is ignored too.
    (folder / "timestamps.txt").write_text("# index timestamp\n0 10.5\n2 10.75\n1 11.0\n3 11.2")
    frames = list(ThreeDMatchSource(folder))
    assert [(f.index, f.timestamp) for f in frames] == [(0, 10.5), (2, 10.75), (1, 11.0)]


def test_threedmatch_missing_inputs_raise_input_error(tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(InputError, match=str(missing)):
        ThreeDMatchSource(missing).open()
    folder = _copy_frames(tmp_path / "scan", [0])
    (folder / "camera-intrinsics.txt").unlink()
    with pytest.raises(InputError, match="camera-intrinsics.txt"):
        list(ThreeDMatchSource(folder))
    # an explicit camera replaces the file
    f = next(iter(ThreeDMatchSource(folder, camera=np.array([[500.0, 0, 319.5], [0, 500, 239.5], [0, 0, 1]]))))
    assert f.camera.fx == 500 and f.camera.image_size == (640, 480)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ReplayError, match="no frame"):
        ThreeDMatchSource(empty).open()
    with pytest.raises(ReplayError, match="step"):
        ThreeDMatchSource(folder, step=0)


def test_realtime_pacing_sleeps_by_timestamp_differences(tmp_path):
    folder = _copy_frames(tmp_path / "scan", [0, 1, 2, 3])
    (folder / "timestamps.txt").write_text("0 1.0\n1 1.25\n2 2.0\n3 2.0\n")
    src = ThreeDMatchSource(folder, realtime=True, speed=2.0)
    now = [100.0]
    sleeps: list[float] = []

    def sleep(s: float) -> None:
        sleeps.append(s)
        now[0] += s

    src._sleep, src._clock = sleep, lambda: now[0]
    assert len(list(src)) == 4
    assert sleeps == [0.125, 0.375]  # (0.25, 0.75) s / speed 2; no sleep for equal stamps


# ---------------------------------------------------------------------------------------------
# KITTI object split (real) and odometry (fixture)
# ---------------------------------------------------------------------------------------------


def _kitti_matrices(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            out[k.strip()] = np.array([float(x) for x in v.split()])
    return out


def test_kitti_object_real_frames():
    root = _need(KITTI_OBJECT)
    src = KittiSource(root, split="object", camera=2)
    frames = list(src)
    assert src.bad_frames == 0 and len(frames) == 2
    assert [f.camera.image_size for f in frames] == [(1224, 370), (1242, 375)]  # sizes differ per frame
    for f, fid in zip(frames, ("000000", "000001")):
        scan = np.fromfile(root / "velodyne" / f"{fid}.bin", dtype=np.float32).reshape(-1, 4)
        assert f.is_lidar and f.points.dtype == np.float32 and f.points.shape == (scan.shape[0], 3)
        np.testing.assert_array_equal(f.points, scan[:, :3])
        np.testing.assert_array_equal(f.meta["reflectance"], scan[:, 3])
        assert f.color.shape == (f.camera.height, f.camera.width, 3) and f.pose is None
        # KITTI's own formula, parsed independently: uv ~ P2 @ R0_rect @ Tr_velo_to_cam @ x
        m = _kitti_matrices(root / "calib" / f"{fid}.txt")
        R0 = np.eye(4)
        R0[:3, :3] = m["R0_rect"].reshape(3, 3)
        Tr = np.vstack([m["Tr_velo_to_cam"].reshape(3, 4), [0, 0, 0, 1]])
        x = np.hstack([scan[:, :3].astype(np.float64), np.ones((scan.shape[0], 1))])
        ref = (m["P2"].reshape(3, 4) @ R0 @ Tr @ x.T).T
        front = ref[:, 2] > 1.0
        uv_ref = ref[front, :2] / ref[front, 2:]
        uv, z, inside = f.camera.project((x[front] @ f.T_cam_lidar.T)[:, :3])
        np.testing.assert_allclose(uv, uv_ref, atol=1e-6)
        np.testing.assert_allclose(z, ref[front, 2], atol=1e-6)
        assert inside.sum() > 10000  # a real scan fills the camera's field of view


def _write_odometry_fixture(root: Path, n: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """KITTI odometry layout under root; returns (P2, Tr 4x4, cam0 poses, scans)."""
    obj = _need(KITTI_OBJECT)
    m = _kitti_matrices(obj / "calib" / "000001.txt")
    seq = root / "sequences" / "04"
    (seq / "image_2").mkdir(parents=True)
    (seq / "velodyne").mkdir()
    (root / "poses").mkdir()
    Tr = np.vstack([m["Tr_velo_to_cam"].reshape(3, 4), [0, 0, 0, 1]])
    calib = [f"P{i}: " + " ".join(f"{v:.12e}" for v in m[f"P{i}"]) for i in range(4)]
    calib.append("Tr: " + " ".join(f"{v:.12e}" for v in Tr[:3].reshape(-1)))
    (seq / "calib.txt").write_text("\n".join(calib) + "\n")
    rng = np.random.default_rng(0)
    poses, scans = [], []
    for k in range(n):
        shutil.copy(obj / "image_2" / "000001.png", seq / "image_2" / f"{k:06d}.png")
        scan = rng.normal(0, 10, (50 + k, 4)).astype(np.float32)
        scan.tofile(seq / "velodyne" / f"{k:06d}.bin")
        scans.append(scan)
        P = np.eye(4)
        P[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
        P[:3, 3] = rng.normal(0, 5, 3)
        poses.append(P)
    (root / "poses" / "04.txt").write_text(
        "\n".join(" ".join(f"{v:.12e}" for v in P[:3].reshape(-1)) for P in poses) + "\n"
    )
    (seq / "times.txt").write_text("".join(f"{0.1037 * k + 0.002:.6e}\n" for k in range(n)))
    return m["P2"].reshape(3, 4), Tr, np.array(poses), scans


def test_kitti_odometry_fixture_poses_are_lidar_poses(tmp_path):
    P2, Tr, poses_cam0, scans = _write_odometry_fixture(tmp_path / "kitti")
    src = KittiSource(tmp_path / "kitti", split="odometry", sequence=4)
    frames = list(src)
    assert len(frames) == 3 and src.bad_frames == 0
    for k, f in enumerate(frames):
        assert f.timestamp == pytest.approx(0.1037 * k + 0.002)
        np.testing.assert_array_equal(f.points, scans[k][:, :3])
        np.testing.assert_allclose(f.pose, poses_cam0[k] @ Tr, atol=1e-9)  # LiDAR -> world
        # LiDAR origin in the world equals the cam0 pose applied to the LiDAR origin in cam0
        np.testing.assert_allclose(f.pose[:3, 3], (poses_cam0[k] @ Tr[:, 3])[:3], atol=1e-9)
        x = np.array([3.0, -1.0, 0.5, 1.0])
        ref = P2 @ Tr @ x
        uv, _, _ = f.camera.project((f.T_cam_lidar @ x)[None, :3])
        np.testing.assert_allclose(uv[0], ref[:2] / ref[2], atol=1e-6)
        assert f.camera.image_size == (1242, 375)
    # a sequence folder works directly; detection finds the layout
    seq = tmp_path / "kitti" / "sequences" / "04"
    assert len(list(KittiSource(seq, split="odometry"))) == 3
    assert detect_format(tmp_path / "kitti") == "kitti-odometry"
    assert len(list(open_source(tmp_path / "kitti", sequence="04", step=2))) == 2


def test_kitti_truncated_scan_is_skipped(tmp_path):
    _write_odometry_fixture(tmp_path / "kitti")
    bin1 = tmp_path / "kitti" / "sequences" / "04" / "velodyne" / "000001.bin"
    bin1.write_bytes(bin1.read_bytes()[:-5])  # not a whole number of 16-byte points
    src = KittiSource(tmp_path / "kitti", split="odometry", sequence="04")
    assert [f.index for f in src] == [0, 2] and src.bad_frames == 1
    with pytest.raises(InputError, match="sequences"):
        KittiSource(tmp_path / "kitti", split="odometry", sequence=7).open()
    with pytest.raises(InputError, match=str(tmp_path / "nokitti")):
        KittiSource(tmp_path / "nokitti").open()


# ---------------------------------------------------------------------------------------------
# TUM RGB-D (fixture)
# ---------------------------------------------------------------------------------------------


def _brute_force_associate(a: list[float], b: list[float], max_dt: float) -> list[tuple[int, int]]:
    """TUM associate.py, spelled out: all pairs, sorted by |dt|, greedy one-to-one."""
    cand = sorted((abs(x - y), i, j) for i, x in enumerate(a) for j, y in enumerate(b) if abs(x - y) <= max_dt)
    ua, ub, out = set(), set(), []
    for _, i, j in cand:
        if i not in ua and j not in ub:
            ua.add(i), ub.add(j), out.append((i, j))
    return sorted(out, key=lambda p: a[p[0]])


def test_associate_matches_brute_force_reference():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = np.sort(rng.uniform(0, 2, 40))
        b = np.sort(rng.uniform(0, 2, 35))
        assert associate(a, b, 0.03) == _brute_force_associate(list(a), list(b), 0.03)
    # greedy by smallest difference, not per rgb in order: rgb 0 loses depth 0 to rgb 1
    assert associate([1.000, 1.012], [1.010, 1.025], 0.02) == [(1, 0)]
    assert associate([1.000, 1.012], [1.010, 1.025], 0.02) == _brute_force_associate(
        [1.000, 1.012], [1.010, 1.025], 0.02
    )


def _gt_pose(t: float) -> np.ndarray:
    """Closed-form trajectory: constant-axis rotation and linear translation (slerp/lerp are exact)."""
    P = np.eye(4)
    P[:3, :3] = Rotation.from_rotvec(np.array([0.2, -0.5, 0.8]) * (t - 100.0)).as_matrix()
    P[:3, 3] = np.array([1.0, 2.0, -0.5]) + np.array([0.3, -0.1, 0.05]) * (t - 100.0)
    return P


def _write_tum_fixture(folder: Path, with_gt_gap: bool = True) -> dict:
    scan = _need(REDKITCHEN)
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    t0 = 100.0
    rgb_t = [t0 + k / 30.0 for k in range(5)]
    # depth lags by 4..12 ms; one extra depth image has no rgb partner within max_dt
    depth_t = [t + d for t, d in zip(rgb_t, (0.004, 0.012, -0.006, 0.009, 0.011))] + [t0 + 0.5]
    rgb_rows, depth_rows = [], []
    for k, t in enumerate(rgb_t):
        name = f"rgb/{t:.6f}.png"
        cv2.imwrite(str(folder / name), cv2.imread(str(scan / f"frame-{k:06d}.color.jpg")))
        rgb_rows.append((t, name))
    for k, t in enumerate(depth_t):
        raw = cv2.imread(str(scan / f"frame-{min(k, 4):06d}.depth.png"), cv2.IMREAD_UNCHANGED)
        name = f"depth/{t:.6f}.png"
        cv2.imwrite(str(folder / name), (raw.astype(np.uint32) * 5).astype(np.uint16))  # 5000 per metre
        depth_rows.append((t, name))
    # files are not necessarily sorted
    _write_tum_list(folder / "rgb.txt", "color images", rgb_rows[::-1])
    _write_tum_list(folder / "depth.txt", "depth maps", depth_rows)
    gt_t = [t0 - 0.0237 + k * 0.01 for k in range(25)]
    if with_gt_gap:
        # rgb frame 3 (t0 + 0.1): samples at -23.7 ms and +6.3 ms -> only one within max_dt -> nearest;
        # rgb frame 4 (t0 + 0.133): nothing within max_dt -> None
        gt_t = [t for t in gt_t if t <= t0 + 0.08 or t0 + 0.1 <= t <= t0 + 0.11]
    lines = ["# ground truth trajectory", "# file: 'rgbd_dataset_fixture.bag'", "# timestamp tx ty tz qx qy qz qw"]
    for t in gt_t:
        P = _gt_pose(t)
        q = Rotation.from_matrix(P[:3, :3]).as_quat()
        lines.append(f"{t:.4f} " + " ".join(f"{v:.10f}" for v in (*P[:3, 3], *q)))
    (folder / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return {"rgb_t": rgb_t, "depth_t": depth_t, "gt_t": [round(t, 4) for t in gt_t]}


def test_tum_fixture_association_poses_and_depth_scale(tmp_path):
    folder = tmp_path / "rgbd_dataset_fixture"
    info = _write_tum_fixture(folder)
    with pytest.raises(InputError, match="K="):  # a name that names no benchmark sensor: no guess
        TUMSource(folder).open()
    K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])
    src = TUMSource(folder, K=K)
    frames = list(src)
    assert src.bad_frames == 0 and len(frames) == 5 and src.unmatched == (0, 1)
    assert [f.timestamp for f in frames] == pytest.approx(info["rgb_t"])
    assert [f.meta["depth_timestamp"] for f in frames] == pytest.approx(info["depth_t"][:5], abs=1e-6)
    scan = REDKITCHEN
    for k, f in enumerate(frames):
        raw = cv2.imread(str(scan / f"frame-{k:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_allclose(f.depth, raw / 1000.0, atol=1e-6)  # (5 * mm) / 5000
        np.testing.assert_array_equal(f.color, cv2.imread(str(scan / f"frame-{k:06d}.color.jpg")))
        np.testing.assert_array_equal(f.camera.K, K)
    gt_t = np.array(info["gt_t"])
    for k in (0, 1, 2):  # bracketed: interpolated, equal to the closed form at the rgb time
        np.testing.assert_allclose(frames[k].pose, _gt_pose(frames[k].timestamp), atol=2e-8)
    # frame 3: only one sample within max_dt -> that sample (nearest), not an extrapolation
    t3 = frames[3].timestamp
    near = gt_t[np.argmin(np.abs(gt_t - t3))]
    assert abs(near - t3) <= 0.02
    np.testing.assert_allclose(frames[3].pose, _gt_pose(near), atol=2e-8)
    assert frames[4].pose is None  # no ground truth within max_dt
    # a camera-intrinsics.txt in the folder is accepted instead of K; detection works
    (folder / "camera-intrinsics.txt").write_text("\n".join(" ".join(str(v) for v in r) for r in K) + "\n")
    src2 = open_source(folder, max_dt=0.005)
    assert isinstance(src2, TUMSource)
    # with a 5 ms tolerance only the depth image 4 ms after rgb frame 0 qualifies
    assert [f.index for f in src2] == [0]


def test_tum_corrupt_depth_is_skipped(tmp_path):
    folder = tmp_path / "tum"
    info = _write_tum_fixture(folder, with_gt_gap=False)
    _truncate(folder / f"depth/{info['depth_t'][2]:.6f}.png")
    src = TUMSource(folder, K=np.array([[525.0, 0, 319.5], [0, 525, 239.5], [0, 0, 1]]))
    assert [f.index for f in src] == [0, 1, 3, 4] and src.bad_frames == 1
    with pytest.raises(InputError, match="rgb.txt"):
        (folder / "rgb.txt").unlink()
        TUMSource(folder, K=np.eye(3)).open()


# ---------------------------------------------------------------------------------------------
# Redwood / Open3D (fixture)
# ---------------------------------------------------------------------------------------------


def _write_redwood_fixture(folder: Path, n: int = 4) -> list[np.ndarray]:
    scan = _need(REDKITCHEN)
    (folder / "color").mkdir(parents=True)
    (folder / "depth").mkdir()
    poses = []
    lines = []
    for k in range(n):
        shutil.copy(scan / f"frame-{k:06d}.color.jpg", folder / "color" / f"{k:06d}.jpg")
        shutil.copy(scan / f"frame-{k:06d}.depth.png", folder / "depth" / f"{k:06d}.png")
        P = np.loadtxt(scan / f"frame-{k:06d}.pose.txt")
        poses.append(P)
        if k == 2:
            continue  # trajectory without frame 2
        lines.append(f"{k} {k} {k + 1}")
        lines += [" ".join(f"{v:.10f}" for v in row) for row in P]
    (folder / "trajectory.log").write_text("\n".join(lines) + "\n")
    return poses


def test_redwood_fixture_default_primesense_and_json_intrinsics(tmp_path):
    folder = tmp_path / "redwood"
    poses = _write_redwood_fixture(folder)
    assert detect_format(folder) == "redwood"
    src = open_source(folder)
    frames = list(src)
    assert isinstance(src, RedwoodSource) and len(frames) == 4 and src.bad_frames == 0
    cam = frames[0].camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.image_size) == (525, 525, 319.5, 239.5, (640, 480))
    for k, f in enumerate(frames):
        if k == 2:
            assert f.pose is None
        else:
            np.testing.assert_allclose(f.pose, poses[k], atol=1e-10)
        raw = cv2.imread(str(REDKITCHEN / f"frame-{k:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(f.depth, raw.astype(np.float32) / np.float32(1000.0))
    # Open3D JSON intrinsics are column-major: fx != fy and cx != cy expose a transposition
    (folder / "camera_intrinsic.json").write_text(
        json.dumps({"width": 640, "height": 480, "intrinsic_matrix": [500.0, 0, 0, 0, 510.0, 0, 321.0, 241.0, 1.0]})
    )
    cam2 = next(iter(RedwoodSource(folder))).camera
    np.testing.assert_array_equal(cam2.K, [[500, 0, 321], [0, 510, 241], [0, 0, 1]])
    # corrupt colour in the middle: skipped, counted
    _truncate(folder / "color" / "000001.jpg", 0.6)
    src3 = RedwoodSource(folder)
    assert [f.index for f in src3] == [0, 2, 3] and src3.bad_frames == 1


# ---------------------------------------------------------------------------------------------
# open_source / errors
# ---------------------------------------------------------------------------------------------


def test_open_source_detection_and_errors(tmp_path):
    folder = _copy_frames(tmp_path / "scan", [0, 1])
    assert isinstance(open_source(folder), ThreeDMatchSource)
    assert isinstance(open_source(f"3dmatch:{folder}"), ThreeDMatchSource)
    if KITTI_OBJECT.exists():
        src = open_source(KITTI_OBJECT)
        assert isinstance(src, KittiSource) and src.split == "object"
    unknown = tmp_path / "random"
    unknown.mkdir()
    (unknown / "notes.txt").write_text("hello")
    with pytest.raises(InputError, match="unknown layout"):
        open_source(unknown)
    missing = tmp_path / "missing"
    for make in (
        lambda: open_source(missing),
        lambda: TUMSource(missing, K=np.eye(3)).open(),
        lambda: RedwoodSource(missing).open(),
        lambda: open_source(f"tum://{missing}"),
    ):
        with pytest.raises(InputError, match=str(missing)):
            make()
