"""The architecture latency study's variant overrides (bench/architecture_latency.py); no export here."""
from __future__ import annotations

import pytest

pytest.importorskip("torch", reason="the study builds PyTorch models (setup.sh --model / --dev)")

from dinoreg_edge.bench.architecture_latency import variant_config  # noqa: E402
from dinoreg_edge.errors import InputError  # noqa: E402


def test_overrides_change_exactly_what_they_name():
    base = variant_config("tiny", "base")
    cheap = variant_config("tiny", "voxel=0.06,angle_k=1,sinkhorn=20,kernel=8")
    assert cheap.transformer.angle_k == 1 and base.transformer.angle_k == 3
    assert cheap.matching.sinkhorn_iterations == 20 and cheap.backbone.kernel_size == 8
    # the radii and the kernel's influence distance scale with the voxel (2x here)
    assert cheap.pyramid.voxel_size == pytest.approx(0.06)
    assert cheap.pyramid.init_radius == pytest.approx(2 * base.pyramid.init_radius)
    assert cheap.backbone.init_radius == pytest.approx(2 * base.backbone.init_radius)
    assert cheap.backbone.init_sigma == pytest.approx(2 * base.backbone.init_sigma)
    assert cheap.fusion == base.fusion and cheap.vit == base.vit


@pytest.mark.parametrize("spec, message", [("depth=2", "unknown override 'depth'"), ("angle_k=one", "needs a number")])
def test_bad_overrides_are_named(spec, message):
    with pytest.raises(InputError, match=message):
        variant_config("tiny", spec)
