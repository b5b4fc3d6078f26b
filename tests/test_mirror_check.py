"""The handedness check (runtime/mirror_check.py): closed-form correspondences whose motion is known to
be rigid or a reflection, and real frames: a kitchen pair and a frame against its mirror image."""

from __future__ import annotations

import numpy as np
import pytest
from realdata import REDKITCHEN, load_rgbd, require
from scipy.spatial.transform import Rotation

from dinoreg_edge.runtime.mirror_check import MAX_CORRESPONDENCES, MirrorSupport, mirror_support


def _correspondences(reflect: bool, inlier_share: float, n: int = 3000, seed: int = 1):
    """(ref, src, scores): src points moved rigidly (or mirrored in x first) onto ref, the rest random."""
    rng = np.random.default_rng(seed)
    src = rng.uniform(-1, 1, (n, 3)) * [2.0, 1.5, 1.0] + [0.0, 0.0, 3.0]
    R = Rotation.from_rotvec([0.2, 0.5, -0.1]).as_matrix()
    moved = src * ([-1.0, 1.0, 1.0] if reflect else 1.0)
    ref = moved @ R.T + [0.3, -0.2, 0.1]
    outlier = rng.random(n) >= inlier_share
    ref[outlier] = rng.uniform(-2, 2, (int(outlier.sum()), 3)) + [0.0, 0.0, 3.0]
    return ref, src, rng.random(n)


@pytest.mark.parametrize("share", [0.15, 0.5])
def test_a_rigid_motion_is_told_from_a_reflection(share: float) -> None:
    rigid = mirror_support(*_correspondences(False, share), 0.05)
    mirrored = mirror_support(*_correspondences(True, share), 0.05)
    expected = share * MAX_CORRESPONDENCES  # the inliers among the most confident 1000
    assert rigid.rigid > 0.8 * expected and rigid.mirror < 0.2 * expected and rigid.log_ratio < -1.0
    assert mirrored.mirror > 0.8 * expected and mirrored.rigid < 0.2 * expected and mirrored.log_ratio > 1.0


def test_it_is_deterministic_and_reads_the_most_confident() -> None:
    ref, src, scores = _correspondences(False, 0.3)
    assert mirror_support(ref, src, scores, 0.05) == mirror_support(ref, src, scores, 0.05)
    # the confident ones are all reflected, the rest rigid: only the confident ones are read
    mirrored_ref, _, _ = _correspondences(True, 1.0)
    confident = np.argsort(-scores)[:MAX_CORRESPONDENCES]
    ref = ref.copy()
    ref[confident] = mirrored_ref[confident]
    assert mirror_support(ref, src, scores, 0.05).log_ratio > 1.0


def test_too_few_correspondences_say_nothing() -> None:
    two = np.zeros((2, 3))
    assert mirror_support(two, two, np.ones(2), 0.05) == MirrorSupport(0, 0)
    assert MirrorSupport(0, 0).log_ratio == 0.0


def test_real_frames_a_pair_fits_a_motion_and_a_mirror_image_a_reflection() -> None:
    """The default bundle's correspondences on a real kitchen pair fit a rigid motion; those of a frame
    and its mirror image fit a reflection better."""
    from dinoreg_edge.data.locations import MODELS_DIR
    from dinoreg_edge.runtime.pipeline import Registrar

    scan = require(REDKITCHEN)
    c0, d0, K, _ = load_rgbd(scan, 0)
    c1, d1, _, _ = load_rgbd(scan, 20)
    registrar = Registrar(MODELS_DIR / "default-int8", threads=2, acceptance="off", fallback="off")
    ref = registrar.prepare_rgbd(c0, d0, K)
    radius = registrar.spec.acceptance_radius
    pair = registrar.register(ref, registrar.prepare_rgbd(c1, d1, K))
    assert pair.num_correspondences >= 100
    assert mirror_support(pair.ref_points, pair.src_points, pair.scores, radius).log_ratio < -0.3
    Km = K.copy()
    Km[0, 2] = c0.shape[1] - 1 - K[0, 2]
    image = registrar.prepare_rgbd(np.ascontiguousarray(c0[:, ::-1]), np.ascontiguousarray(d0[:, ::-1]), Km)
    mirror = registrar.register(ref, image)
    assert mirror.num_correspondences >= 100
    assert mirror_support(mirror.ref_points, mirror.src_points, mirror.scores, radius).log_ratio > 0.0
