"""The subgraph registry (runtime/subgraphs.py) against the torch wrappers, the committed bundles and
the runtime's feeds: one list of subgraph, input and output names that all of them agree on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.bundle import BundleError, read_manifest
from dinoreg_edge.runtime.subgraphs import (
    SUBGRAPH_NAMES,
    SUBGRAPHS,
    Layout,
    geometric_inputs,
    get_subgraph,
    subgraphs_for,
)

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = [ROOT / "models" / "default-fp32", ROOT / "models" / "default-int8"]


def _manifest(bundle: Path) -> dict:
    path = bundle / "manifest.json"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    return json.loads(path.read_text())


def test_registry_layout_rules():
    assert SUBGRAPH_NAMES == ("visual", "geometric", "fusion", "fine")
    assert [s.name for s in subgraphs_for(Layout(4, True))] == list(SUBGRAPH_NAMES)
    assert [s.name for s in subgraphs_for(Layout(4, False))] == ["geometric", "fusion", "fine"]
    assert geometric_inputs(3) == (
        "points_0",
        "points_1",
        "points_2",
        "neighbors_0",
        "neighbors_1",
        "neighbors_2",
        "subsampling_0",
        "subsampling_1",
        "upsampling_1",
    )
    assert len(geometric_inputs(5)) == 4 * 5 - 3
    fusion = SUBGRAPHS["fusion"]
    assert fusion.input_names(Layout(4, False)) == ("ref_coarse", "src_coarse", "ref_points", "src_points")
    assert fusion.input_names(Layout(4, True))[4:] == ("ref_windows", "src_windows", "ref_uv", "src_uv")
    assert SUBGRAPHS["fine"].input_names() == SUBGRAPHS["fine"].input_names(Layout(2, False))
    with pytest.raises(InputError, match="layout"):
        SUBGRAPHS["geometric"].input_names()
    with pytest.raises(InputError, match="unknown subgraph 'vision'"):
        get_subgraph("vision")


@pytest.mark.parametrize("bundle", COMMITTED, ids=lambda p: p.name)
def test_registry_wrappers_and_committed_manifests_agree(bundle):
    from dinoreg_edge.export.subgraphs import WRAPPERS, model_layout
    from dinoreg_edge.model.config import DINORegConfig
    from dinoreg_edge.model.dinoreg import build_model

    manifest = _manifest(bundle)
    assert set(WRAPPERS) == set(SUBGRAPH_NAMES)
    layout = Layout.from_config(manifest["model"]["config"])
    model = build_model(DINORegConfig.from_dict(manifest["model"]["config"]), seed=0)
    assert model_layout(model) == layout
    expected = subgraphs_for(layout)
    assert [s["name"] for s in manifest["subgraphs"]] == [s.name for s in expected]
    for entry, sub in zip(expected, manifest["subgraphs"]):
        assert sub["file"] == entry.file
        ins, outs = WRAPPERS[entry.name].specs(model)
        # names: registry == wrapper specs == manifest; dtypes and shapes: wrapper specs == manifest
        assert [s.name for s in ins] == list(entry.input_names(layout)) == [t["name"] for t in sub["inputs"]]
        assert [s.name for s in outs] == list(entry.outputs) == [t["name"] for t in sub["outputs"]]
        assert [s.to_dict() for s in ins] == sub["inputs"] and [s.to_dict() for s in outs] == sub["outputs"]
    assert read_manifest(bundle).subgraphs[0].name == expected[0].name


def test_geometry_only_wrappers_follow_the_registry():
    from dinoreg_edge.export.subgraphs import WRAPPERS, model_layout
    from dinoreg_edge.model.config import build_preset
    from dinoreg_edge.model.dinoreg import build_model

    model = build_model(build_preset("geometric"), seed=0)
    layout = model_layout(model)
    assert not layout.has_visual
    for entry in subgraphs_for(layout):
        ins, outs = WRAPPERS[entry.name].specs(model)
        assert tuple(s.name for s in ins) == entry.input_names(layout)
        assert tuple(s.name for s in outs) == entry.outputs


def _edited_manifest(out: Path, edit) -> Path:
    """A bundle folder holding the default FP32 manifest changed by ``edit`` (read_manifest needs no .onnx)."""
    doc = _manifest(COMMITTED[0])
    edit(doc)
    out.mkdir()
    (out / "manifest.json").write_text(json.dumps(doc))
    return out


def test_manifests_that_disagree_with_the_registry_are_refused(tmp_path):
    def rename_input(doc):
        doc["subgraphs"][1]["inputs"][0]["name"] = "pts_0"

    def unknown_subgraph(doc):
        doc["subgraphs"][0]["name"] = "vision"

    def drop_visual(doc):
        del doc["subgraphs"][0]

    def fewer_stages(doc):
        doc["model"]["config"]["pyramid"]["num_stages"] = 3

    for edit, message in (
        (rename_input, r"subgraph 'geometric' inputs \['pts_0'"),
        (unknown_subgraph, "unknown subgraph 'vision'"),
        (drop_visual, r"subgraphs \['visual'\] are not listed"),
        (fewer_stages, "3-stage"),
    ):
        with pytest.raises(BundleError, match=message):
            read_manifest(_edited_manifest(tmp_path / edit.__name__, edit))


def test_runtime_feeds_carry_the_registry_names():
    """The pipeline's feeds (runtime/feeds.py) on the committed bundle: RecordingBundle checks every
    feed's names against the registry, so one registered pair covers every subgraph."""
    from realdata import REDKITCHEN, load_rgbd, require

    from dinoreg_edge.quantize.calibration import RecordingBundle
    from dinoreg_edge.runtime.pipeline import Registrar

    require(REDKITCHEN)
    _manifest(COMMITTED[0])
    bundle = RecordingBundle(COMMITTED[0])
    registrar = Registrar(bundle, refine="off")
    c0, d0, K, _ = load_rgbd(REDKITCHEN, 0)
    c1, d1, _, _ = load_rgbd(REDKITCHEN, 20)
    assert registrar.register_rgbd(c0, d0, c1, d1, K).ok
    assert list(bundle.recorded) == list(SUBGRAPH_NAMES)
    assert {k: len(v) for k, v in bundle.recorded.items()} == {"visual": 2, "geometric": 2, "fusion": 1, "fine": 1}
    for name, samples in bundle.recorded.items():
        assert tuple(samples[0]) == SUBGRAPHS[name].input_names(bundle.layout)
