"""devices.synthetic against independent references: closed-form ray/plane and ray/sphere hits,
signed distances of the primitives, reprojection between two views, brute-force overlap and voxel
grids, and the statistics of the noise model."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from dinoreg_edge.core.depth import depth_to_points
from dinoreg_edge.core.transforms import transform_points
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.devices.base import Frame, FrameSource
from dinoreg_edge.devices.synthetic import (
    Box,
    Cylinder,
    RoomLayout,
    SensorNoise,
    Sphere,
    SyntheticError,
    SyntheticFrame,
    SyntheticScene,
    SyntheticSource,
    compute_overlap,
    default_intrinsics,
    look_at,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene_small() -> SyntheticScene:
    return SyntheticScene(seed=7, scale=0.5)  # 320 x 240


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """float64 camera-frame points of every pixel with finite depth > 0 (what compute_overlap uses)."""
    return depth_to_points(depth, K, min_depth=np.nextafter(0.0, 1.0), max_depth=np.inf, dtype=np.float64)


def _world_points(frame: SyntheticFrame) -> np.ndarray:
    return transform_points(frame.pose, backproject(frame.depth, frame.K))


# ---------------------------------------------------------------------------------------------
# (a) determinism
# ---------------------------------------------------------------------------------------------


def test_same_seed_gives_bitwise_identical_frames():
    a, b = SyntheticScene(3, scale=0.25), SyntheticScene(3, scale=0.25)
    pa, pb = a.random_pose(np.random.default_rng(0)), b.random_pose(np.random.default_rng(0))
    assert np.array_equal(pa, pb)
    fa, fb = a.render(pa), b.render(pb)
    assert fa.color.dtype == np.uint8 and fa.color.shape == (120, 160, 3)
    assert fa.depth.dtype == np.float32 and fa.depth.shape == (120, 160)
    assert np.array_equal(fa.color, fb.color) and np.array_equal(fa.depth, fb.depth)
    # noisy frames too, given equal generators
    na = a.render(pa, SensorNoise(), np.random.default_rng(5))
    nb = b.render(pb, SensorNoise(), np.random.default_rng(5))
    assert np.array_equal(na.color, nb.color) and np.array_equal(na.depth, nb.depth)


def test_different_seed_gives_different_scene():
    a, c = SyntheticScene(3, scale=0.25), SyntheticScene(4, scale=0.25)
    assert not np.allclose(a.layout.room_size, c.layout.room_size)
    pose = look_at([2.0, 1.5, 1.4], [3.0, 2.5, 0.8])
    fa, fc = a.render(pose), c.render(pose)
    assert np.mean(fa.color != fc.color) > 0.5
    assert not np.array_equal(fa.depth, fc.depth)


def test_source_iterates_deterministically_with_noise():
    scene = SyntheticScene(2, scale=0.125)
    src = SyntheticSource(num_frames=6, seed=11, fps=15.0, noise=SensorNoise(), scene=scene)
    first = list(src)
    second = list(src)
    assert len(first) == len(src) == 6
    for f1, f2 in zip(first, second):
        assert np.array_equal(f1.depth, f2.depth) and np.array_equal(f1.color, f2.color)
    assert [f.index for f in first] == list(range(6))
    assert [f.timestamp for f in first] == pytest.approx([i / 15.0 for i in range(6)])


# ---------------------------------------------------------------------------------------------
# (b) depth exactness
# ---------------------------------------------------------------------------------------------


def test_empty_room_points_lie_on_walls():
    L = np.array([5.0, 4.0, 2.8])
    scene = SyntheticScene(0, scale=0.25, layout=RoomLayout(L))
    rng = np.random.default_rng(0)
    for _ in range(3):
        pos = rng.uniform([0.8, 0.8, 1.0], L - [0.8, 0.8, 1.0])
        target = rng.uniform([0.0, 0.0, 0.0], L)
        frame = scene.render(look_at(pos, target))
        assert np.all(frame.depth > 0), "a closed room leaves no pixel without depth"
        p = _world_points(frame)
        plane_dist = np.min(np.abs(np.concatenate([p, L - p], axis=1)), axis=1)
        assert plane_dist.max() < 1e-4
        assert np.all(p > -1e-4) and np.all(p < L + 1e-4)


def _sdf_box(p: np.ndarray, b: Box) -> np.ndarray:
    q = (p - b.centre) @ b.rotation  # world -> box frame
    d = np.abs(q) - b.half
    outside = np.linalg.norm(np.maximum(d, 0), axis=1)
    inside = np.minimum(d.max(axis=1), 0)
    return outside + inside


def test_points_lie_on_primitive_surfaces_and_box_face_matches_ray_plane():
    box = Box([2.5, 2.0, 0.5], [0.6, 0.4, 0.5], yaw=0.5)
    sphere = Sphere([1.5, 2.6, 0.3], 0.3)
    cyl = Cylinder([3.4, 2.8], 0.0, 0.9, 0.2)
    L = np.array([5.0, 4.5, 2.7])
    scene = SyntheticScene(1, scale=0.5, layout=RoomLayout(L, [box], [sphere], [cyl]))
    pose = look_at([2.4, 0.4, 1.5], [2.5, 2.2, 0.4])
    frame = scene.render(pose)
    p = _world_points(frame)
    d_room = np.min(np.abs(np.concatenate([p, L - p], axis=1)), axis=1)
    d_box = np.abs(_sdf_box(p, box))
    d_sph = np.abs(np.linalg.norm(p - sphere.centre, axis=1) - sphere.radius)
    rxy = np.linalg.norm(p[:, :2] - cyl.centre_xy, axis=1)
    d_cyl = np.where((p[:, 2] >= cyl.z0) & (p[:, 2] <= cyl.z1), np.abs(rxy - cyl.radius), np.inf)
    d_cap = np.where(rxy <= cyl.radius, np.abs(p[:, 2] - cyl.z1), np.inf)
    d_all = np.min(np.stack([d_room, d_box, d_sph, d_cyl, d_cap]), axis=0)
    assert d_all.max() < 1e-4
    # every primitive is actually seen
    for d in (d_box, d_sph, d_cyl):
        assert np.sum(d < 1e-4) > 200

    # Closed form: the box face whose outward normal faces the camera, ray-plane intersection.
    K, R, o = frame.K, pose[:3, :3], pose[:3, 3]
    H, W = frame.depth.shape
    v, u = np.mgrid[0:H, 0:W]
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    d_world = d_cam.reshape(-1, 3) @ R.T
    n = box.rotation @ np.array([0.0, -1.0, 0.0])  # local -y face looks toward the camera (y = 0.4)
    assert n @ (o - box.centre) > box.half[1]
    face_point = box.centre + n * box.half[1]
    t = ((face_point - o) @ n) / (d_world @ n)  # camera z, since d_cam.z = 1
    hit = o + t[:, None] * d_world
    q = (hit - box.centre) @ box.rotation
    on_face = (t > 0) & (np.abs(q[:, 0]) < box.half[0] - 0.01) & (np.abs(q[:, 2]) < box.half[2] - 0.01)
    # nothing else lies in front of that face from this viewpoint except possibly the sphere
    depth = frame.depth.reshape(-1).astype(np.float64)
    on_face &= np.abs(depth - t) < 0.05  # unoccluded
    assert on_face.sum() > 2000
    assert np.abs(depth[on_face] - t[on_face]).max() < 1e-5 * t[on_face].max()


def test_sphere_depth_matches_closed_form_quadratic():
    sphere = Sphere([2.0, 2.0, 1.2], 0.5)
    scene = SyntheticScene(1, scale=0.25, layout=RoomLayout([4.0, 4.0, 2.6], [], [sphere]))
    pose = look_at([2.0, 0.5, 1.3], sphere.centre)
    frame = scene.render(pose)
    K, R, o = frame.K, pose[:3, :3], pose[:3, 3]
    H, W = frame.depth.shape
    v, u = np.mgrid[0:H, 0:W]
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    d = d.reshape(-1, 3) @ R.T
    oc = o - sphere.centre
    a, b, c = np.sum(d * d, 1), d @ oc, oc @ oc - sphere.radius**2
    disc = b * b - a * c
    inside = disc > 1e-3  # away from the silhouette
    t = (-b[inside] - np.sqrt(disc[inside])) / a[inside]
    assert inside.sum() > 500
    assert np.abs(frame.depth.reshape(-1)[inside] - t).max() < 1e-5


def test_max_depth_gives_zero():
    scene = SyntheticScene(0, scale=0.25, layout=RoomLayout([7.0, 5.0, 3.0]), max_depth=3.0)
    frame = scene.render(look_at([0.6, 2.5, 1.5], [7.0, 2.5, 1.2]))
    assert np.all(frame.depth <= 3.0)
    assert np.mean(frame.depth == 0) > 0.3  # the far wall is ~6 m away


# ---------------------------------------------------------------------------------------------
# (c) pose convention
# ---------------------------------------------------------------------------------------------


def test_camera_axes_are_x_right_y_down_z_forward():
    pose = look_at([1.0, 1.0, 1.5], [3.0, 1.0, 1.5])
    K = default_intrinsics(640, 480)
    world = np.array([[3.0, 1.0, 2.0], [3.0, 0.5, 1.5]])  # above / right of the target
    cam = (world - pose[:3, 3]) @ pose[:3, :3]
    uv = cam @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    assert uv[0, 1] < K[1, 2] - 50  # up in the world = up in the image (smaller v)
    assert uv[1, 0] > K[0, 2] + 50  # -y in the world is right when looking along +x
    assert np.allclose(pose[:3, 2], [1.0, 0.0, 0.0])


def _reprojection_residuals(ref: SyntheticFrame, src: SyntheticFrame, T: np.ndarray) -> np.ndarray:
    """|z of src points mapped by T into ref| - ref depth at the nearest pixel, for in-view points."""
    pts = transform_points(T, backproject(src.depth, src.K))
    pts = pts[pts[:, 2] > 0.1]
    uv = pts @ ref.K.T
    u = np.round(uv[:, 0] / uv[:, 2]).astype(int)
    v = np.round(uv[:, 1] / uv[:, 2]).astype(int)
    H, W = ref.depth.shape
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    zr = ref.depth[v[ok], u[ok]]
    good = zr > 0
    return pts[ok, 2][good] - zr[good]


def test_transformed_src_points_land_on_ref_surfaces(scene_small):
    rng = np.random.default_rng(3)
    ref_pose = scene_small.random_pose(rng)
    delta = np.eye(4)
    delta[:3, :3] = cv2.Rodrigues(np.array([0.05, -0.2, 0.03]))[0]  # ~12 deg, in the camera frame
    delta[:3, 3] = [0.15, -0.05, 0.1]
    src_pose = ref_pose @ delta
    ref, src = scene_small.render(ref_pose), scene_small.render(src_pose)
    T = np.linalg.inv(ref.pose) @ src.pose
    dz = _reprojection_residuals(ref, src, T)
    visible = dz < 0.02  # farther than the ref surface by more = occluded in the ref view
    assert visible.mean() > 0.6
    assert np.median(np.abs(dz[visible])) < 0.005
    assert np.mean(np.abs(dz) < 0.01) > 0.5
    # the inverse convention must fail the same check (the test can fail)
    wrong = _reprojection_residuals(ref, src, np.linalg.inv(T))
    assert np.mean(np.abs(wrong) < 0.01) < 0.2


# ---------------------------------------------------------------------------------------------
# (d) overlap
# ---------------------------------------------------------------------------------------------


def test_float64_voxel_subsample_matches_brute_force():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.3, 0.3, (2000, 3))
    ours = voxel_subsample(pts, 0.1, dtype=np.float64)
    assert ours.dtype == np.float64
    groups: dict[tuple, list] = {}
    for p in pts:
        groups.setdefault(tuple(np.floor(p / 0.1).astype(int)), []).append(p)
    ref = np.array(sorted(np.mean(g, axis=0).tolist() for g in groups.values()))
    assert ours.shape == ref.shape
    assert np.abs(np.array(sorted(ours.tolist())) - ref).max() < 1e-12


def test_compute_overlap_matches_brute_force(scene_small):
    rng = np.random.default_rng(4)
    K = default_intrinsics(64, 48)
    p1 = scene_small.random_pose(rng)
    p2 = p1.copy()
    p2[:3, 3] += [0.2, 0.0, 0.1]
    d1 = scene_small.render_depth(p1, K, 64, 48)
    d2 = scene_small.render_depth(p2, K, 64, 48)
    T = np.linalg.inv(p1) @ p2
    ours = compute_overlap(d1, d2, K, T, voxel=0.025, radius=0.0375)
    a = voxel_subsample(backproject(d1, K), 0.025, dtype=np.float64)
    b = transform_points(T, voxel_subsample(backproject(d2, K), 0.025, dtype=np.float64))
    dist = np.linalg.norm(b[:, None] - a[None], axis=2).min(axis=1)
    assert ours == pytest.approx(np.mean(dist <= 0.0375), abs=1e-12)
    assert 0.05 < ours < 0.99
    assert compute_overlap(d1, d1, K, np.eye(4)) == 1.0
    far = np.eye(4)
    far[:3, 3] = [20.0, 0.0, 0.0]
    assert compute_overlap(d1, d2, K, far) == 0.0
    assert compute_overlap(np.zeros_like(d1), d2, K, T) == 0.0


@pytest.mark.parametrize("target", [0.2, 0.6])
def test_sample_pair_hits_requested_overlap(scene_small, target):
    t0 = time.perf_counter()
    ref, src, T, measured = scene_small.sample_pair(target, np.random.default_rng(10))
    dt = time.perf_counter() - t0
    print(f"sample_pair({target}) at 320x240: measured {measured:.3f} in {dt:.2f} s")
    assert abs(measured - target) <= 0.08
    assert np.allclose(T, np.linalg.inv(ref.pose) @ src.pose)
    assert measured == pytest.approx(compute_overlap(ref.depth, src.depth, ref.K, T), abs=1e-12)
    assert (ref.index, src.index) == (0, 1)
    # the src camera is in free space and the frames are complete
    assert scene_small.is_free(src.pose[:3, 3], 0.2)
    assert np.mean(ref.depth > 0) > 0.99 and np.mean(src.depth > 0) > 0.99


def test_sample_pair_with_noise_returns_noisy_frames(scene_small):
    ref, src, T, measured = scene_small.sample_pair(0.5, np.random.default_rng(1), noise=SensorNoise())
    assert abs(measured - 0.5) <= 0.08
    assert np.mean(ref.depth == 0) > 0.02  # border + dropout
    # the reported overlap is the noise-free ground truth of the returned poses
    clean_ref, clean_src = scene_small.render_depth(ref.pose), scene_small.render_depth(src.pose)
    assert measured == pytest.approx(compute_overlap(clean_ref, clean_src, ref.K, T), abs=1e-12)
    assert not np.array_equal(ref.depth[ref.depth > 0], clean_ref[ref.depth > 0])


# ---------------------------------------------------------------------------------------------
# (e) noise model
# ---------------------------------------------------------------------------------------------


def test_gaussian_depth_noise_has_expected_sigma(scene_small):
    pose = scene_small.random_pose(np.random.default_rng(2))
    clean = scene_small.render(pose)
    k = 0.0015
    noisy = scene_small.render(pose, SensorNoise.gaussian_only(k, color_sigma=3.0), np.random.default_rng(0))
    z = clean.depth.astype(np.float64)
    r = (noisy.depth - z) / (k * z * z)
    assert abs(r.mean()) < 0.02
    assert abs(r.std() - 1.0) < 0.03
    dc = noisy.color.astype(float) - clean.color
    assert abs(dc.std() - 3.0) < 0.2
    assert np.array_equal(noisy.depth > 0, clean.depth > 0)


def test_kinect_noise_bounds_and_dropout(scene_small):
    pose = scene_small.random_pose(np.random.default_rng(2))
    clean = scene_small.render(pose)
    noise = SensorNoise()
    noisy = scene_small.render(pose, noise, np.random.default_rng(0))
    z = clean.depth.astype(np.float64)
    b = noise.border
    for edge in (noisy.depth[:b], noisy.depth[-b:], noisy.depth[:, :b], noisy.depth[:, -b:]):
        assert np.all(edge == 0)
    inner = np.zeros_like(z, bool)
    inner[b:-b, b:-b] = True
    kept = (noisy.depth > 0) & inner
    # disparity step at depth z: dz = z^2 * step / (fx * baseline); plus mm rounding
    quant = z**2 * noise.disparity_step / (noise.disparity_focal * noise.baseline) + noise.depth_step
    err = np.abs(noisy.depth - z)
    assert np.all(err[kept] <= 5 * noise.depth_sigma_coeff * z[kept] ** 2 + quant[kept] + 1e-6)
    assert np.abs(noisy.depth[kept] - z[kept]).mean() > 1e-4  # it did change something
    assert np.allclose(np.round(noisy.depth[kept] / 0.001) * 0.001, noisy.depth[kept], atol=1e-6)
    dropped = 1.0 - kept.sum() / inner.sum()
    assert noise.dropout * 0.7 < dropped < noise.dropout + 0.08  # random + edge dropout
    assert np.all(noisy.depth[kept] >= noise.min_depth) and np.all(noisy.depth[kept] <= noise.max_depth)


def test_noise_free_by_default(scene_small):
    pose = scene_small.random_pose(np.random.default_rng(2))
    f1, f2 = scene_small.render(pose), scene_small.render(pose)
    assert np.array_equal(f1.depth, f2.depth) and np.array_equal(f1.color, f2.color)
    assert np.array_equal(f1.depth, scene_small.render_depth(pose))


# ---------------------------------------------------------------------------------------------
# trajectory / source, errors, timing
# ---------------------------------------------------------------------------------------------


def test_smooth_trajectory_is_smooth_and_collision_free(scene_small):
    poses = scene_small.smooth_trajectory(
        120, fps=30.0, rng=np.random.default_rng(0), linear_speed=0.3, angular_speed=20.0
    )
    assert poses.shape == (120, 4, 4)
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert step.max() < 0.3 / 30 * 1.5
    rel = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert ang.max() < 3.0
    assert np.degrees(np.arccos(np.clip((np.trace(poses[0, :3, :3].T @ poses[-1, :3, :3]) - 1) / 2, -1, 1))) > 20
    assert all(scene_small.is_free(p[:3, 3], 0.25) for p in poses)
    for p in poses:
        assert np.allclose(p[:3, :3].T @ p[:3, :3], np.eye(3), atol=1e-9)


def test_source_context_manager_and_fields():
    with SyntheticSource(num_frames=3, seed=1, scale=0.125) as src:
        assert isinstance(src, FrameSource)
        assert src.dropped_frames == 0 and src.bad_frames == 0
        frames = list(src)
    assert all(isinstance(f, Frame) for f in frames)
    assert frames[0].depth.shape == (60, 80) and frames[0].camera.K.shape == (3, 3)
    assert frames[0].camera.image_size == (80, 60) and np.array_equal(frames[0].camera.K, src.K)
    assert np.array_equal(frames[1].pose, src.poses[1])
    assert isinstance(src.render(1), SyntheticFrame)
    assert np.array_equal(src.render(1).color, frames[1].color)


def test_bad_inputs_raise_clear_errors(scene_small):
    with pytest.raises(SyntheticError, match="4x4"):
        scene_small.render(np.eye(3))
    with pytest.raises(SyntheticError, match="rotation"):
        scene_small.render(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(SyntheticError, match="outside the room"):
        scene_small.render(look_at([-1.0, 1.0, 1.0], [2.0, 2.0, 1.0]))
    with pytest.raises(SyntheticError, match="overlap"):
        scene_small.sample_pair(1.5)
    with pytest.raises(SyntheticError, match="K"):
        compute_overlap(np.ones((4, 4)), np.ones((4, 4)), np.eye(2), np.eye(4))
    with pytest.raises(SyntheticError, match="dropout"):
        SensorNoise(dropout=2.0)
    with pytest.raises(SyntheticError, match="half"):
        Box([0, 0, 0], [1, -1, 1])
    assert issubclass(SyntheticError, ValueError)


def test_module_imports_without_torch():
    probe = (
        "import builtins, sys\n"
        "real = builtins.__import__\n"
        "def guard(name, *a, **k):\n"
        "    if name == 'torch' or name.startswith('torch.'): raise ImportError('torch blocked')\n"
        "    return real(name, *a, **k)\n"
        "builtins.__import__ = guard\n"
        "from dinoreg_edge.devices.synthetic import SyntheticScene\n"
        "scene = SyntheticScene(0, scale=0.05)\n"
        "scene.render(scene.random_pose())\n"
        "assert 'torch' not in sys.modules\n"
    )
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr


def test_render_time_full_resolution():
    t0 = time.perf_counter()
    scene = SyntheticScene(0)  # 640 x 480, Kinect intrinsics
    build = time.perf_counter() - t0
    pose = scene.random_pose(np.random.default_rng(0))
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        frame = scene.render(pose)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    scene.render_depth(pose)
    depth_only = time.perf_counter() - t0
    print(
        f"synthetic 640x480: scene build {build:.3f} s, render best {min(times):.3f} s "
        f"(median {sorted(times)[1]:.3f} s), depth-only {depth_only:.3f} s"
    )
    assert frame.color.shape == (480, 640, 3)
    assert np.allclose(frame.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    assert min(times) < 1.0
