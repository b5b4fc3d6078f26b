"""The dense view check (runtime/view_check.py): closed-form walls and a rendered room with its true pose."""

from __future__ import annotations

import cv2
import numpy as np

from dinoreg_edge.runtime.view_check import DepthView, view_agreement

W, H = 320, 240
K = np.array([[300.0, 0.0, (W - 1) / 2], [0.0, 300.0, (H - 1) / 2], [0.0, 0.0, 1.0]])


def _texture(seed: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 blotchy random texture with no mirror symmetry."""
    rng = np.random.default_rng(seed)
    grey = cv2.GaussianBlur(rng.uniform(0, 255, (H, W)).astype(np.float32), (0, 0), 6)
    grey = cv2.normalize(grey, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return np.repeat(grey[:, :, None], 3, axis=2)


def _wall(z: float = 2.0) -> np.ndarray:
    return np.full((H, W), z, np.float32)


def test_a_wall_against_itself_moved_and_mirrored() -> None:
    """Same wall, same pose: all consistent, no free space, correlation 1. The src wall put 0.5 m in
    front of the ref wall: all in free space. The mirror image of a fronto-parallel wall is the same
    geometry (a rigid motion fits it exactly), but its texture is mirrored: no correlation."""
    color = _texture()
    ref = DepthView.from_rgbd(color, _wall(), K)
    same = view_agreement(ref, ref, np.eye(4))
    assert (
        same.free_space == 0.0 and same.consistent > 0.97 and same.correlation > 0.99 and same.detail_correlation > 0.99
    )

    T = np.eye(4)
    T[2, 3] = -0.5  # src points land 0.5 m in front of the surface the ref camera saw
    assert view_agreement(ref, ref, T).free_space == 1.0

    mirror = DepthView.from_rgbd(np.ascontiguousarray(color[:, ::-1]), _wall(), K)
    m = view_agreement(ref, mirror, np.eye(4))
    assert m.free_space == 0.0 and m.consistent > 0.97
    assert abs(m.correlation) < 0.3 and abs(m.detail_correlation) < 0.3


def test_geometry_only_views_and_empty_depth() -> None:
    ref = DepthView.from_rgbd(None, _wall(), K)
    agreement = view_agreement(ref, ref, np.eye(4))
    assert agreement.correlation == 0.0 and agreement.consistent > 0.97  # no colour: not measured
    assert DepthView.from_rgbd(None, np.zeros((H, W), np.float32), K) is None
    assert set(agreement.to_json()) == {"free_space", "consistent", "correlation", "detail_correlation"}


def test_rendered_room_true_pose_versus_wrong_poses() -> None:
    """A textured room rendered from two poses 50 % apart (independent ray caster): under the true pose
    the views agree (little free space, correlated colour); under a pose 0.4 m off along the view or
    turned 30 degrees they do not."""
    from dinoreg_edge.devices.synthetic.scene import SyntheticScene

    scene = SyntheticScene(seed=7, scale=0.5)
    a, b, T, _ = scene.sample_pair(0.5, rng=np.random.default_rng(1))
    ref = DepthView.from_rgbd(a.color, a.depth, a.K)
    src = DepthView.from_rgbd(b.color, b.depth, b.K)
    good = view_agreement(ref, src, T)
    assert good.free_space < 0.05 and good.consistent > 0.2 and good.correlation > 0.8
    shifted = T.copy()
    shifted[2, 3] -= 0.4
    turned = T.copy()
    turned[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(30.0), 0.0]))[0] @ T[:3, :3]
    for wrong in (shifted, turned):
        bad = view_agreement(ref, src, wrong)
        assert bad.free_space > 0.5 and bad.consistent < 0.05, bad


def test_a_view_without_detail_keeps_the_smooth_channel_and_zeros_the_band_pass():
    rng = np.random.default_rng(3)
    color = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    depth = np.full((120, 160), 2.0, np.float32)
    K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
    full, lean = DepthView.from_rgbd(color, depth, K), DepthView.from_rgbd(color, depth, K, detail=False)
    np.testing.assert_array_equal(lean.grey[..., 0], full.grey[..., 0])
    assert not lean.grey[..., 1].any() and full.grey[..., 1].any()
