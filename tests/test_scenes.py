"""Training data from the layouts users record in (M10 item 1): TUM folders, folders of sequences
with their own intrinsics, several scenes in one pairs file, the recorder's output; the trainer's
scene balance and the sensor-augmented views."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from realdata import DATA as SHARED_DATA
from realdata import require as need
from scipy.spatial import cKDTree

from dinoreg_edge.core.depth import depth_to_points
from dinoreg_edge.core.image_io import read_depth
from dinoreg_edge.core.transforms import transform_points
from dinoreg_edge.data import pair_builder as B
from dinoreg_edge.data import pairs as P
from dinoreg_edge.data.scenes import find_scenes
from dinoreg_edge.data.tum import PUBLISHED_CAMERAS, published_sensor
from dinoreg_edge.errors import InputError

TUM = SHARED_DATA / "tum-fr1-xyz"
APC = SHARED_DATA / "apc-shelf"
REDKITCHEN = SHARED_DATA / "redkitchen"
SMALL = dict(sample_every=6, group_size=6, max_samples_per_scene=None, min_overlap=0.1)


@pytest.mark.parametrize(
    "name, sensor",
    [
        ("rgbd_dataset_freiburg1_xyz", "freiburg1"),
        ("tum-fr1-xyz", "freiburg1"),
        ("rgbd_dataset_freiburg2_desk", "freiburg2"),
        ("FR3_office", "freiburg3"),
        ("fr12-lab", None),
        ("kitchen", None),
        ("frame-000001", None),
    ],
)
def test_sensor_from_folder_name(tmp_path, name, sensor):
    assert published_sensor(tmp_path / name) == sensor


def test_tum_pairs_have_published_k_5000_units_and_poses_that_align_the_depth():
    """Ground truth nobody here wrote: TUM's motion capture. A pair built from the TUM folder,
    mapped with its T, must put the source depth onto the reference depth."""
    need(TUM)
    doc = B.build_pairs(TUM, frame_range=(0, 40), **SMALL)
    (fx, fy, cx, cy), dist = PUBLISHED_CAMERAS["freiburg1"]
    np.testing.assert_allclose(doc["K"], [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    assert doc["depth_scale"] == 5000.0
    info = doc["params"]["scene_info"]["tum-fr1-xyz"]
    assert info["layout"] == "tum" and "published" in info["intrinsics"]
    assert info["distortion_not_applied"] == pytest.approx(dist)
    assert doc["counts"]["total"] >= 5
    best = max(doc["pairs"], key=lambda p: p["overlap"])
    K = np.asarray(doc["K"])
    ref = depth_to_points(read_depth(best["ref"]["depth"], 5000.0), K, 0.1, 4.0)[::7].astype(np.float64)
    src = depth_to_points(read_depth(best["src"]["depth"], 5000.0), K, 0.1, 4.0)[::7].astype(np.float64)
    assert 0.4 < float(np.median(ref[:, 2])) < 3.0  # metres: 5000 units per metre, not 1000
    tree = cKDTree(ref)
    aligned = float(np.median(tree.query(transform_points(np.asarray(best["T"]), src))[0]))
    inverse = float(np.median(tree.query(transform_points(np.linalg.inv(best["T"]), src))[0]))
    assert aligned < 0.02, aligned
    assert aligned < inverse  # the direction is src -> ref, not its inverse


def test_one_pairs_file_over_scenes_of_two_sensors(tmp_path):
    need(TUM)
    need(REDKITCHEN)
    doc = B.build_pairs([REDKITCHEN, TUM], frame_range=(0, 40), **SMALL)
    assert doc["params"]["scenes"] == ["redkitchen", "tum-fr1-xyz"]
    assert doc["depth_scale"] == 1000.0 and doc["K"][0][0] == 585.0
    tum = [p for p in doc["pairs"] if p["scene"] == "tum-fr1-xyz"]
    kitchen = [p for p in doc["pairs"] if p["scene"] == "redkitchen"]
    assert tum and kitchen
    assert all(p["depth_scale"] == 5000.0 and p["K"][0][0] == 517.3 for p in tum)
    assert all("depth_scale" not in p and "K" not in p for p in kitchen)
    path = P.write_pairs(doc, tmp_path / "mixed.json")
    loaded = P.load_pairs(path)
    spec = next(s for s in loaded.pairs if s.scene == "tum-fr1-xyz")
    assert spec.depth_scale == 5000.0 and spec.K[0, 0] == 517.3
    pair = P.read_pair(spec)
    raw = read_depth(spec.ref_depth, 1.0)
    np.testing.assert_allclose(pair.ref_depth, raw / 5000.0, rtol=1e-6)


def test_folder_of_sequences_keeps_each_k_and_selects_scenes(tmp_path):
    need(APC)
    scenes = find_scenes(APC)
    assert len(scenes) == 13
    # two sequences of one folder with different cameras: the second's pairs carry their own K
    for name, fx in (("seq-A", None), ("seq-B", 600.0)):
        folder = tmp_path / "two" / name
        folder.mkdir(parents=True)
        for f in (APC / name).iterdir():
            (folder / f.name).symlink_to(f)
        if fx is not None:
            (folder / "camera-intrinsics.txt").unlink()
            (folder / "camera-intrinsics.txt").write_text(f"{fx} 0 320\n0 {fx} 240\n0 0 1\n")
    two = B.build_pairs(tmp_path / "two", sample_every=3, group_size=5, min_overlap=0.1)
    assert {p["scene"] for p in two["pairs"]} == {"seq-A", "seq-B"}
    assert all(("K" in p) == (p["scene"] == "seq-B") for p in two["pairs"])
    assert all(p["K"][0][0] == 600.0 for p in two["pairs"] if p["scene"] == "seq-B")
    doc = B.build_pairs(APC, scenes=["seq-A", "seq-B"], sample_every=3, group_size=5, min_overlap=0.1)
    assert doc["params"]["scenes"] == ["seq-A", "seq-B"]
    ks = {p["scene"]: p.get("K", doc["K"]) for p in doc["pairs"]}
    by_name = {s.name: s for s in scenes}
    for name, K in ks.items():
        np.testing.assert_array_equal(K, by_name[name].K)
    rest = B.build_pairs(
        APC, exclude_scenes=[s.name for s in scenes if s.name != "seq-C"], sample_every=3, group_size=5, min_overlap=0.1
    )
    assert rest["params"]["scenes"] == ["seq-C"]
    with pytest.raises(InputError, match="--scenes: no scene named seq-Z"):
        B.build_pairs(APC, scenes=["seq-Z"])
    with pytest.raises(InputError, match="left no scene"):
        B.build_pairs(APC, exclude_scenes=[s.name for s in scenes])


def test_tum_folder_without_a_known_sensor_asks_for_the_calibration(tmp_path):
    need(TUM)
    folder = tmp_path / "my-desk"
    folder.mkdir()
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        text = (TUM / name).read_text().replace(" rgb/", f" {TUM}/rgb/").replace(" depth/", f" {TUM}/depth/")
        (folder / name).write_text(text)
    with pytest.raises(InputError, match="no intrinsics.*freiburg1 / fr1"):
        B.build_pairs(folder, **SMALL)
    (folder / "camera-intrinsics.txt").write_text("500 0 320\n0 500 240\n0 0 1\n")
    doc = B.build_pairs(folder, frame_range=(0, 20), **SMALL)
    assert doc["K"][0][0] == 500.0 and doc["depth_scale"] == 5000.0


def test_recorder_output_is_a_training_source(tmp_path):
    """Record a synthetic sequence (it has ground-truth poses), plus a frame without a pose and the
    leftovers of an interrupted frame: the pairs builder uses the committed posed frames only."""
    from dinoreg_edge.devices.recorder import Recorder
    from dinoreg_edge.devices.synthetic import SyntheticSource
    from dinoreg_edge.model.config import build_preset
    from dinoreg_edge.model.train_data import scan_training_pairs

    out = tmp_path / "rec"
    frames = list(SyntheticSource(num_frames=5, seed=3))
    with Recorder(out) as rec:
        for f in frames[:4]:
            rec.write(f)
        rec.write(dataclasses.replace(frames[4], pose=None))  # a live camera has no pose
    for suffix in (".color.png", ".depth.png", ".pose.txt"):  # an interrupted frame 5, never committed
        (out / f"frame-000005{suffix}").write_bytes((out / f"frame-000000{suffix}").read_bytes())
    doc = B.build_pairs(out, sample_every=1, group_size=10, min_overlap=0.0)
    used = {p["ref_index"] for p in doc["pairs"]} | {p["src_index"] for p in doc["pairs"]}
    assert used == {0, 1, 2, 3}
    assert doc["params"]["skipped_frames_invalid_pose"] == {"rec": [4]}
    T = np.linalg.solve(frames[0].pose, frames[2].pose)
    got = next(p for p in doc["pairs"] if (p["ref_index"], p["src_index"]) == (0, 2))
    np.testing.assert_allclose(got["T"], T, atol=1e-9)
    path = P.write_pairs(doc, tmp_path / "rec.json")
    data = scan_training_pairs(path, build_preset("tiny"), min_overlap=0.0, max_overlap=1.0, limit=2)
    assert len(data.pairs) == 2 and data.skipped == []


def test_sensor_views_keep_the_camera_frame():
    """A crop moves K's principal point with it: the cropped depth back-projects onto the same 3D
    points (closed form), and noise / holes only perturb or remove points."""
    from dinoreg_edge.model.sensor_augment import SensorAugmentation, augment_rgbd

    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    depth = rng.uniform(0.8, 3.0, size=(480, 640)).astype(np.float32)
    color = rng.integers(0, 255, size=(480, 640, 3), dtype=np.uint8)
    clean = SensorAugmentation(views=2, noise_scale=(0.0, 0.0), dropout=0.0, holes=0, gamma=(1.0, 1.0), gain=0.0)
    c2, d2, K2 = augment_rgbd(color, depth, K, np.random.default_rng(1), clean)
    h, w = d2.shape
    assert h < 480 and abs(w / h - 640 / 480) < 0.01 and c2.shape[:2] == (h, w)
    x0, y0 = int(round(K[0, 2] - K2[0, 2])), int(round(K[1, 2] - K2[1, 2]))
    np.testing.assert_array_equal(c2, color[y0 : y0 + h, x0 : x0 + w])
    np.testing.assert_allclose(
        depth_to_points(d2, K2, 0.1, 6.0),
        depth_to_points(
            depth[y0 : y0 + h, x0 : x0 + w].copy(), K[:, :].copy() - [[0, 0, x0], [0, 0, y0], [0, 0, 0]], 0.1, 6.0
        ),
        atol=1e-6,
    )
    pts_crop = depth_to_points(d2, K2, 0.1, 6.0).astype(np.float64)
    full = cKDTree(depth_to_points(depth, K, 0.1, 6.0).astype(np.float64))
    assert float(full.query(pts_crop)[0].max()) < 1e-5  # the crop sees the same points in the same frame
    noisy = SensorAugmentation(views=2)
    _, d3, _ = augment_rgbd(color, depth, K, np.random.default_rng(2), noisy)
    assert 0.0 < float((d3 == 0).mean()) < 0.6
    changed = d3[d3 > 0]
    assert changed.size and float(np.abs(np.median(changed) - np.median(depth))) < 0.1


def test_trainer_balances_scenes_and_draws_views():
    """balance_files: each pairs file drawn about equally often whatever its pair count (a file of
    eleven sequences is one group); views: every prepared view is used."""
    from dinoreg_edge.model.train_data import TrainingPair
    from dinoreg_edge.model.trainer import TrainConfig, Trainer

    class _Frame:
        def __init__(self, tag):
            self.tag = tag

    def pairs(scene, n, views=1):
        out = []
        for i in range(n):
            rv = [_Frame(f"{scene}{i}r{v}") for v in range(views)]
            sv = [_Frame(f"{scene}{i}s{v}") for v in range(views)]
            out.append(
                TrainingPair(
                    rv[0],
                    sv[0],
                    np.eye(4),
                    f"{scene}:{i}",
                    "scan",
                    0.5,
                    f"{scene}-seq{i % 11}",
                    scene,
                    rv if views > 1 else [],
                    sv if views > 1 else [],
                )
            )
        return out

    import torch

    model = torch.nn.Linear(1, 1)
    data = pairs("big", 90, views=3) + pairs("small", 3)
    for balance, expected_small in ((True, 0.5), (False, 3 / 93)):
        trainer = Trainer(model, data, TrainConfig(balance_files=balance, synthetic_fraction=0.0), "/tmp/_unused_run")
        draws = [trainer._draw(np.random.default_rng([0, s])) for s in range(2000)]
        small = np.mean([p.group == "small" for p, _, _ in draws])
        assert abs(small - expected_small) < 0.05, (balance, small)
    views = {ref.tag[-1] for p, ref, _ in draws if p.group == "big"}
    assert views == {"0", "1", "2"}


def test_train_config_of_an_older_run_reads_without_the_new_fields():
    from dinoreg_edge.model.trainer import TrainConfig

    old = json.loads(json.dumps(TrainConfig().to_dict()))
    del old["balance_files"], old["sensor"]
    cfg = TrainConfig.from_dict(old)
    assert cfg.balance_files is False and cfg.sensor.views == 1
    assert TrainConfig.from_dict(TrainConfig(balance_files=True).to_dict()).balance_files is True


def test_pairs_cli_takes_several_scene_folders(tmp_path):
    need(TUM)
    need(REDKITCHEN)
    from typer.testing import CliRunner

    from dinoreg_edge.cli import app

    out = tmp_path / "p.json"
    res = CliRunner().invoke(
        app,
        [
            "pairs",
            str(REDKITCHEN),
            str(TUM),
            "--out",
            str(out),
            "--frames",
            "0:30",
            "--every",
            "6",
            "--group-size",
            "5",
            "--min-overlap",
            "0.1",
        ],
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert {p["scene"] for p in doc["pairs"]} == {"redkitchen", "tum-fr1-xyz"}
    res = CliRunner().invoke(app, ["pairs", str(APC), "--out", str(tmp_path / "q.json"), "--scenes", "seq-Q"])
    assert res.exit_code == 2 and "no scene named seq-Q" in res.output


def test_train_pairs_option_builds_a_scene_folder_into_the_run(tmp_path):
    """`train --pairs FOLDER`: the folder is built with the training construction into the run
    folder (once: a resumed run reuses the file), a pairs file is used as given."""
    from dinoreg_edge.cli.train import _pairs_files
    from dinoreg_edge.data.pair_builder import TRAIN_CONSTRUCTION
    from dinoreg_edge.devices.recorder import Recorder
    from dinoreg_edge.devices.synthetic import SyntheticSource

    scene = tmp_path / "my-room"
    with Recorder(scene) as rec:
        for f in SyntheticSource(num_frames=5, seed=2):
            rec.write(f)
    run = tmp_path / "run"
    run.mkdir()
    given = tmp_path / "given.json"
    P.write_pairs(B.build_pairs(scene, sample_every=1, group_size=3, min_overlap=0.0), given)
    files = _pairs_files([scene, given], run)
    assert files == [run / "pairs-my-room.json", given]
    doc = json.loads(files[0].read_text())
    assert doc["params"]["sample_every"] == TRAIN_CONSTRUCTION["sample_every"] and doc["counts"]["total"] > 0
    stamp = files[0].stat().st_mtime_ns
    assert _pairs_files([scene], run) == [files[0]] and files[0].stat().st_mtime_ns == stamp
