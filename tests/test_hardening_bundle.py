"""M8 hardening of bundle loading (runtime/bundle.py, runtime/model_spec.py, runtime/subgraphs.py).

Each test copies the committed FP32 bundle (manifest + .onnx, ~20 MB; not the checkpoint) to a temporary
folder, tampers with it, and expects one :class:`BundleError` line naming the file, field or tensor.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest

from dinoreg_edge.runtime.bundle import Bundle, BundleError, external_tensors, read_manifest, verify_bundle

ROOT = Path(__file__).resolve().parents[1]
FP32 = ROOT / "models" / "default-fp32"
SUBGRAPH_FILES = ("visual.onnx", "geometric.onnx", "fusion.onnx", "fine.onnx")


@pytest.fixture
def bundle(tmp_path) -> Path:
    """A copy of models/default-fp32 without its checkpoint."""
    if not (FP32 / "manifest.json").is_file():
        pytest.skip(f"{FP32}/manifest.json is absent")
    out = tmp_path / "bundle"
    out.mkdir()
    for name in ("manifest.json", *SUBGRAPH_FILES):
        shutil.copyfile(FP32 / name, out / name)
    return out


def _edit(bundle: Path, edit) -> Path:
    """Apply ``edit(doc)`` to the bundle's manifest.json."""
    doc = json.loads((bundle / "manifest.json").read_text())
    edit(doc)
    (bundle / "manifest.json").write_text(json.dumps(doc))
    return bundle


def _entry(doc: dict, name: str) -> dict:
    return next(s for s in doc["subgraphs"] if s["name"] == name)


def _rehash(bundle: Path, name: str) -> None:
    """Make the manifest's sha256 of subgraph ``name`` match its file again (a consistent tamper)."""

    def edit(doc):
        entry = _entry(doc, name)
        entry["sha256"] = hashlib.sha256((bundle / entry["file"]).read_bytes()).hexdigest()

    _edit(bundle, edit)


def _refused(bundle: Path, match: str, load=Bundle) -> str:
    """``load(bundle)`` raises one BundleError line matching ``match``; returns the message."""
    with pytest.raises(BundleError, match=match) as info:
        load(bundle)
    message = str(info.value)
    assert "\n" not in message and "Traceback" not in message
    return message


def test_item2_manifest_paths_stay_inside_the_bundle(bundle, tmp_path):
    fusion = _entry(json.loads((bundle / "manifest.json").read_text()), "fusion")
    outside = tmp_path / "outside.onnx"  # the genuine fusion graph, so only the path can be wrong
    shutil.copyfile(bundle / "fusion.onnx", outside)
    original = (bundle / "manifest.json").read_text()

    for file in ("../outside.onnx", str(outside), "/etc/passwd", "sub/fusion.onnx", "..", "fusion.bin"):
        (bundle / "manifest.json").write_text(original)
        _edit(bundle, lambda doc, file=file: _entry(doc, "fusion").update(file=file))
        message = _refused(bundle, r"field 'subgraphs\.2\.file': .* is not a file name inside the bundle folder")
        assert fusion["sha256"][:12] not in message and "sha256" not in message  # nothing read from outside
        _refused(bundle, "not a file name inside the bundle", load=read_manifest)
    (bundle / "manifest.json").write_text(original)

    # a link to the genuine bytes (the hash would match) is refused, not followed
    (bundle / "fusion.onnx").unlink()
    (bundle / "fusion.onnx").symlink_to(outside)
    _refused(bundle, "subgraph file fusion.onnx is a symbolic link")
    _refused(bundle, "fusion.onnx is a symbolic link", load=verify_bundle)
    (bundle / "fusion.onnx").unlink()
    (bundle / "fusion.onnx").mkdir()
    _refused(bundle, "subgraph file fusion.onnx is not a regular file")
    (bundle / "fusion.onnx").rmdir()
    if hasattr(os, "mkfifo"):  # refused from its type, without opening (which would block)
        os.mkfifo(bundle / "fusion.onnx")
        _refused(bundle, "subgraph file fusion.onnx is not a regular file")
        (bundle / "fusion.onnx").unlink()
    # a bundle folder reached through a link is fine: only the subgraph files must be real files
    shutil.copyfile(outside, bundle / "fusion.onnx")
    (tmp_path / "linked").symlink_to(bundle)
    assert Bundle(tmp_path / "linked").has("fusion")


def test_item2_external_data_initialisers_are_refused(bundle):
    onnx = pytest.importorskip("onnx")
    from onnx import helper

    for name in SUBGRAPH_FILES:  # the committed graphs are self-contained
        assert external_tensors((bundle / name).read_bytes()) == []
    # the fine graph with its initialiser moved to fine.onnx.data (inside the bundle, but not hashed)
    model = onnx.load(bundle / "fine.onnx")
    assert len(model.graph.initializer) >= 1
    onnx.save_model(
        model,
        bundle / "fine.onnx",
        save_as_external_data=True,
        all_tensors_to_one_file=True,
        location="fine.onnx.data",
        size_threshold=0,
    )
    assert (bundle / "fine.onnx.data").is_file()
    _rehash(bundle, "fine")
    message = _refused(bundle, r"fine\.onnx keeps tensor '.+' in external data \('fine\.onnx\.data'\)")
    assert "sha256 does not cover" in message
    _refused(bundle, "external data", load=verify_bundle)

    # the scan also finds tensors in node attributes (a Constant) and in nested graphs (an If branch)
    ones = bytes(4 * 64)  # raw data: convert_model_to_external_data moves only raw tensors
    const = helper.make_node(
        "Constant", [], ["c"], value=helper.make_tensor("k", onnx.TensorProto.FLOAT, [64], ones, raw=True)
    )
    branch = helper.make_graph([const], "then", [], [helper.make_tensor_value_info("c", onnx.TensorProto.FLOAT, [64])])
    node = helper.make_node("If", ["cond"], ["c"], then_branch=branch, else_branch=branch)
    graph = helper.make_graph(
        [node],
        "g",
        [helper.make_tensor_value_info("cond", onnx.TensorProto.BOOL, [])],
        [helper.make_tensor_value_info("c", onnx.TensorProto.FLOAT, [64])],
    )
    nested = helper.make_model(graph)
    assert external_tensors(nested.SerializeToString()) == []
    onnx.external_data_helper.convert_model_to_external_data(
        nested, location="k.bin", size_threshold=0, convert_attribute=True
    )
    assert external_tensors(nested.SerializeToString()) == [("k", "k.bin"), ("k", "k.bin")]
    with pytest.raises(ValueError):
        external_tensors(b"\x0a\xff\xff")  # a length that runs past the data


def test_item3_subgraph_signatures_are_checked_at_load(bundle):
    original = (bundle / "manifest.json").read_text()
    # the fine graph under the fusion entry, its hash updated: named at load, before any pair
    shutil.copyfile(bundle / "fine.onnx", bundle / "fusion.onnx")
    _rehash(bundle, "fusion")
    _refused(bundle, r"fusion\.onnx: the graph's inputs \['ref_knn_feats'.*missing \['ref_coarse'")
    shutil.copyfile(FP32 / "fusion.onnx", bundle / "fusion.onnx")
    (bundle / "manifest.json").write_text(original)
    assert Bundle(bundle).has("fusion")

    def masks_as_float(doc):
        _entry(doc, "fine")["inputs"][2]["dtype"] = "float32"

    def masks_of_rank_3(doc):
        _entry(doc, "fine")["inputs"][3]["shape"] = ["p", 64, 1]

    def other_image_size(doc):
        _entry(doc, "visual")["inputs"][0]["shape"] = [1, 3, 170, 224]

    def output_dtype(doc):
        _entry(doc, "geometric")["outputs"][1]["dtype"] = "float16"

    for edit, message in (
        (
            masks_as_float,
            (
                r"fine\.onnx: input 'ref_knn_masks' is bool \['p', 64\] in the graph, the manifest "
                r"says float32 \['p', 64\]"
            ),
        ),
        (
            masks_of_rank_3,
            (
                r"fine\.onnx: input 'src_knn_masks' is bool \['p', 64\] in the graph, the manifest "
                r"says bool \['p', 64, 1\]"
            ),
        ),
        (
            other_image_size,
            (
                r"visual\.onnx: input 'image' is float32 \[1, 3, 168, 224\] in the graph, the "
                r"manifest says float32 \[1, 3, 170, 224\]"
            ),
        ),
        (output_dtype, r"geometric\.onnx: output 'fine_feats' is float32 .* the manifest says float16"),
    ):
        (bundle / "manifest.json").write_text(original)
        _refused(_edit(bundle, edit), message)


def test_item8c_missing_or_mistyped_manifest_keys_are_one_line(bundle):
    original = (bundle / "manifest.json").read_text()

    def without(*path):
        def edit(doc):
            node = doc
            for key in path[:-1]:
                node = node[key]
            del node[path[-1]]

        return edit

    def setting(value, *path):
        def edit(doc):
            node = doc
            for key in path[:-1]:
                node = node[key]
            node[path[-1]] = value

        return edit

    cases = (
        (without("model", "config"), r"field 'model\.config': Field required"),
        (setting("tiny", "model", "config"), r"field 'model\.config': Input should be a valid dictionary"),
        (without("model", "config", "matching"), r"field 'model\.config\.matching' is missing"),
        (without("model", "config", "pyramid", "voxel_size"), r"field 'model\.config\.pyramid\.voxel_size' is missing"),
        (
            setting("3", "model", "config", "matching", "topk"),
            r"field 'model\.config\.matching\.topk' must be an integer, got '3'",
        ),
        (
            setting("yes", "model", "config", "matching", "mutual"),
            r"field 'model\.config\.matching\.mutual' must be true or false, got 'yes'",
        ),
        (
            setting([168], "model", "config", "vit", "input_size"),
            r"field 'model\.config\.vit\.input_size' must hold 2 integers",
        ),
        (setting([34, 34], "model", "config", "pyramid", "neighbor_limits"), r"neighbor_limits must hold 4"),
        (
            setting("4", "model", "config", "pyramid", "num_stages"),
            r"field 'model\.config\.pyramid\.num_stages' must be an integer >= 2, got '4'",
        ),
        (setting("far", "model", "max_superpoint_distance_m"), r"field 'model\.max_superpoint_distance_m'.*'far'"),
        (setting(-1.0, "model", "max_superpoint_distance_m"), r"field 'model\.max_superpoint_distance_m'"),
        (setting([], "model"), r"field 'model': Input should be a valid dictionary"),
        (without("subgraphs"), r"field 'subgraphs': Field required"),
        (setting("fine.onnx", "subgraphs"), r"field 'subgraphs': Input should be a valid list"),
        (without("subgraphs", 1, "sha256"), r"field 'subgraphs\.1\.sha256': Field required"),
    )
    for edit, message in cases:
        (bundle / "manifest.json").write_text(original)
        text = _refused(_edit(bundle, edit), message, load=read_manifest)
        assert "KeyError" not in text and "TypeError" not in text and text.startswith(str(bundle / "manifest.json"))

    # what the command line does with it: one 'error:' line, exit code 2 (cli/errors.py), no traceback
    from realdata import REDKITCHEN
    from typer.testing import CliRunner

    from dinoreg_edge.cli import app

    if not REDKITCHEN.is_dir():
        return  # the command reads its frames before the bundle; the checks above stand without them
    (bundle / "manifest.json").write_text(original)
    _edit(bundle, without("model", "config"))

    def frame(kind: str) -> str:
        return str(REDKITCHEN / f"frame-000000.{kind}")

    result = CliRunner().invoke(
        app,
        [
            "register",
            "--bundle",
            str(bundle),
            "--ref-color",
            frame("color.jpg"),
            "--ref-depth",
            frame("depth.png"),
            "--src-color",
            frame("color.jpg"),
            "--src-depth",
            frame("depth.png"),
            "--intrinsics",
            str(REDKITCHEN / "camera-intrinsics.txt"),
        ],
    )
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 2, result.output
    assert any("field 'model.config': Field required" in line for line in lines), result.output
    assert "Traceback" not in result.output


def test_item18b_format_version_and_duplicate_subgraphs_are_refused(bundle):
    original = (bundle / "manifest.json").read_text()
    for version, message in (
        (-1, "field 'format_version': must be a version from 1 to 1, got -1"),
        (0, "field 'format_version': must be a version from 1 to 1, got 0"),
        (1.5, "field 'format_version': Input should be a valid integer"),
        ("1", "field 'format_version': Input should be a valid integer"),
        (True, "field 'format_version': Input should be a valid integer"),
        (2, "bundle format version 2 is newer than this runtime supports"),
    ):
        (bundle / "manifest.json").write_text(original)
        _edit(bundle, lambda doc, version=version: doc.update(format_version=version))
        _refused(bundle, message, load=read_manifest)

    def fine_twice(doc):
        doc["subgraphs"].append(dict(_entry(doc, "fine")))

    def one_file_for_two(doc):
        _entry(doc, "fusion")["file"] = "fine.onnx"

    def visual_in_a_geometry_only_model(doc):
        doc["model"]["config"]["vit"] = None

    for edit, message in (
        (fine_twice, r"subgraph 'fine' is listed 2 times"),
        (one_file_for_two, r"subgraphs \['fusion', 'fine'\] all name file 'fine\.onnx'"),
        (
            visual_in_a_geometry_only_model,
            r"subgraphs \['visual'\] are listed, but a 4-stage geometry-only model has none",
        ),
    ):
        (bundle / "manifest.json").write_text(original)
        _refused(_edit(bundle, edit), message, load=read_manifest)
    (bundle / "manifest.json").write_text(original)
    assert read_manifest(bundle).format_version == 1


def test_item4_a_manifests_acceptance_rule_is_checked_at_load(bundle):
    """The calibrated acceptance rule a manifest carries is read at load; a broken one is one line naming it."""
    view = {
        "min_inlier_ratio": 0.15,
        "max_free_space": 0.07,
        "min_consistent": 0.16,
        "min_correlation": 0.6,
        "min_detail_correlation": -1.0,
    }
    rule = {
        "min_inliers": 3,
        "min_inlier_ratio": 0.37,
        "min_verified_ratio": 0.15,
        "max_free_space": 0.05,
        "view": view,
        "calibration": {"command": "python -m dinoreg_edge.bench.acceptance"},
    }
    original = (bundle / "manifest.json").read_text()
    loaded = Bundle(_edit(bundle, lambda doc: doc.update(acceptance=rule)))
    assert loaded.acceptance is not None and loaded.acceptance.view.min_correlation == 0.6
    cases = (
        (dict(rule, min_inliers=1), r"field 'acceptance': acceptance min_inliers must be an integer >= 3"),
        (dict(rule, max_free_space=2.0), r"field 'acceptance': acceptance max_free_space must be a number in \[0, 1\]"),
        (dict(rule, strict=True), r"field 'acceptance': unknown field\(s\) strict"),
        (
            dict(rule, view=dict(view, min_correlation="high")),
            r"min_correlation must be a number in \[-1, 1\], got 'high'",
        ),
        (dict(rule, view={"min_inlier_ratio": 0.1}), r"field 'view': expected exactly the fields"),
        ({"min_inlier_ratio": 0.3}, r"field 'acceptance': .*missing 1 required positional argument: 'min_inliers'"),
        ([0.3], r"field 'acceptance': Input should be a valid dictionary"),
    )
    for value, match in cases:
        (bundle / "manifest.json").write_text(original)
        _refused(_edit(bundle, lambda doc: doc.update(acceptance=value)), match)  # noqa: B023 (called within this iteration)
