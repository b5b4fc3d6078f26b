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


@pytest.mark.parametrize("spec, message", [("depth=2", "override 'depth=2'"), ("angle_k=one", "needs a number")])
def test_bad_overrides_are_named(spec, message):
    with pytest.raises(InputError, match=message):
        variant_config("tiny", spec)


def test_export_refuses_a_weight_shape_override_on_a_checkpoint_before_any_work(tmp_path):
    from dinoreg_edge.export.command import run_export
    from dinoreg_edge.model.overrides import changes_weight_shapes, parse_overrides

    assert parse_overrides(["sinkhorn=20", "voxel=0.05,angle_k=1"]) == [
        ("sinkhorn", "20"),
        ("voxel", "0.05"),
        ("angle_k", "1"),
    ]
    assert changes_weight_shapes("sinkhorn=20,kernel=8") == ["kernel"]
    with pytest.raises(InputError, match="kernel changes weight shapes"):
        run_export(tmp_path / "missing.pt", tmp_path / "out", None, None, False, 0, None, 1, overrides=["kernel=8"])
    with pytest.raises(InputError, match="expected a positive integer"):
        run_export(None, tmp_path / "out", "tiny", None, True, 0, None, 1, overrides=["sinkhorn=0"])
    assert not (tmp_path / "out").exists()


def test_train_override_is_for_new_runs_only(tmp_path):
    from typer.testing import CliRunner

    from dinoreg_edge.cli import app

    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "last.pt").write_bytes(b"")
    result = CliRunner().invoke(
        app, ["train", "--out", str(tmp_path / "run"), "--synthetic", "2", "--resume", "--override", "voxel=0.05"]
    )
    assert result.exit_code == 2 and "a resumed run keeps the config" in result.output
