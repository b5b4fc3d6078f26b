"""`dinoreg-edge adapt` (adapt/pipeline.py): the whole chain on a small synthetic recording without
poses, and its parts - the time split, the site threshold, the verdict, the replay sample, the
recording opened without poses."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from dinoreg_edge.adapt.recalibrate import recalibrated, wrong_misregistrations
from dinoreg_edge.adapt.self_check import is_better
from dinoreg_edge.adapt.site_pairs import SitePairSettings, recording_scene, split_in_time
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.verifier import FEATURES, PoseVerifier


def _record(folder, frames: int = 40, poses: bool = False):
    """A recorder folder of a synthetic camera path fast enough to give 10-70 % overlaps."""
    from dinoreg_edge.devices.recorder import Recorder
    from dinoreg_edge.devices.synthetic.source import SyntheticSource

    with (
        SyntheticSource(num_frames=frames, seed=3, width=320, height=240, linear_speed=1.0, angular_speed=60.0) as src,
        Recorder(folder, fsync=False) as rec,
    ):
        truth = []
        for f in src:
            truth.append(f.pose)
            rec.write(f if poses else dataclasses.replace(f, pose=None))
    return truth


def test_the_tail_is_held_back_in_time_order() -> None:
    train, tail = split_in_time(np.arange(10, 60), 0.2)
    assert train.tolist() == list(range(10, 50)) and tail.tolist() == list(range(50, 60))
    with pytest.raises(InputError, match="too few"):
        split_in_time(np.arange(4), 0.2)
    with pytest.raises(InputError, match="--holdout"):
        SitePairSettings(holdout=0.9)


def _verifier(threshold: float) -> PoseVerifier:
    ones = dict.fromkeys(FEATURES, 1.0)
    return PoseVerifier(ones, dict.fromkeys(FEATURES, 0.0), ones, 0.0, threshold)


def test_the_site_threshold_passes_at_most_two_percent_of_wrong_answers_and_never_drops_below_the_base() -> None:
    wrong = list(np.linspace(0.0, 0.95, 100))  # 2 % pass at p > 0.93
    chosen, report = recalibrated(_verifier(0.5), {"right": [0.99], "wrong": wrong, "planted": [0.1] * 50})
    assert 0.93 < chosen.threshold < 0.94 and sum(p >= chosen.threshold for p in wrong) == 2
    assert report["wrong_accepted"] == {"base": "47/100", "site": "2/100"}
    chosen, report = recalibrated(_verifier(0.9), {"right": [0.95], "wrong": [0.2], "planted": [0.3]})
    assert chosen.threshold == 0.9 and report["site_threshold"] < 0.9


def test_the_site_threshold_is_chosen_on_misregistered_poses_that_do_not_register_the_pair() -> None:
    """A 0.12 m shift of a room or a 5 deg turn of a shelf bin is right by RR's 0.2 m RMSE: such a
    planted pose is not one the site threshold must refuse (closed form: RMSE of a pure shift is its length)."""
    from dinoreg_edge.core import metrics as M
    from dinoreg_edge.core.misregistration import misregistered

    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, 3] = [0.2, 0.0, 0.1]
    for size, depth in ((0.3, 0.6), (4.0, 3.0)):  # a shelf bin at 0.6 m, a room at 3 m
        cloud = rng.uniform(-size / 2, size / 2, (2000, 3)) + [0.0, 0.0, depth]
        planted = list(misregistered(T, cloud, np.random.default_rng(5)).values())
        kept = wrong_misregistrations(T, cloud, cloud, np.random.default_rng(5))
        rmse = [M.registration_rmse(cloud, P, T) for P in planted]
        assert 0 < len(kept) < len(planted)  # some planted poses register (the 0.12 m shift at least)
        assert all(M.registration_rmse(cloud, P, T) >= 0.2 for P in kept)
        assert len(kept) == sum(r >= 0.2 for r in rmse)
        shift = next(P for P in planted if np.allclose(P[:3, :3], T[:3, :3]) and not np.allclose(P, T))
        assert M.registration_rmse(cloud, shift, T) == pytest.approx(np.linalg.norm(shift[:3, 3] - T[:3, 3]))


def test_better_means_more_right_or_finer_or_better_matched_and_never_more_wrong_ok() -> None:
    base = {"RR": 80.0, "fine_RR": 50.0, "IR": 12.0, "RRE_median_deg": 2.0, "ok_wrong": 0}
    assert is_better(dict(base, RR=85.0), base)
    assert is_better(dict(base, fine_RR=60.0), base)
    assert is_better(dict(base, IR=13.5), base)  # a tail both register in full: the features decide
    assert not is_better(dict(base, IR=11.0), base)
    assert not is_better(dict(base, RRE_median_deg=1.5), base)  # after ICP the median error says little
    assert not is_better(dict(base), base)  # equal is not better
    assert not is_better(dict(base, RR=70.0, fine_RR=90.0), base)
    assert not is_better(dict(base, RR=90.0, ok_wrong=1), base)


def test_a_recording_without_poses_is_opened_with_every_frame_and_given_poses(tmp_path) -> None:
    from dinoreg_edge.data.scenes import find_scenes

    _record(tmp_path / "rec", frames=6)
    assert find_scenes(tmp_path / "rec")[0].frames == []  # no pose: no frame for a ground-truth build
    scene = recording_scene(tmp_path / "rec")
    assert [f.index for f in scene.frames] == list(range(6)) and np.isnan(scene.frames[0].pose).all()
    posed = scene.with_poses({1: np.eye(4), 3: np.eye(4)})
    assert [f.index for f in posed.frames] == [1, 3] and posed.skipped == [0, 2, 4, 5]


def test_the_replay_sample_draws_binned_pairs_from_every_file(tmp_path) -> None:
    from dinoreg_edge.adapt.fine_tune import replay_sample
    from dinoreg_edge.data.pair_builder import build_pairs
    from dinoreg_edge.data.pairs import load_pairs, write_pairs

    _record(tmp_path / "rec", frames=24, poses=True)
    write_pairs(build_pairs(tmp_path / "rec", sample_every=3, group_size=8, min_overlap=0.1), tmp_path / "a.json")
    out = replay_sample([tmp_path / "a.json"], 5, 0, tmp_path / "replay.json")
    pairs = load_pairs(out).pairs
    assert len(pairs) == 5 and all(p.bin is not None for p in pairs)
    assert replay_sample([], 5, 0, tmp_path / "none.json") is None


@pytest.fixture(scope="module")
def base_bundle(tmp_path_factory):
    """An FP32 bundle of a random-init tiny model exported from a checkpoint, with the default's acceptance."""
    from realdata import TINY_SEED

    from dinoreg_edge.data.locations import MODELS_DIR
    from dinoreg_edge.export.command import run_export
    from dinoreg_edge.model.checkpoint import save_model
    from dinoreg_edge.model.config import build_preset
    from dinoreg_edge.model.dinoreg import build_model
    from dinoreg_edge.runtime.bundle import update_manifest

    default = MODELS_DIR / "default-int8" / "manifest.json"
    if not default.is_file():
        pytest.skip("models/default-int8 is not in this checkout (its acceptance rule is the base's)")
    folder = tmp_path_factory.mktemp("base")
    save_model(folder / "tiny.pt", build_model(build_preset("tiny"), seed=TINY_SEED))
    run_export(folder / "tiny.pt", folder / "bundle", None, None, False, 0, None, 1)
    update_manifest(folder / "bundle", "acceptance", lambda _: json.loads(default.read_text())["acceptance"])
    return folder / "bundle"


def test_adapt_on_a_synthetic_recording_writes_a_bundle_with_its_provenance_and_check(tmp_path, base_bundle) -> None:
    from dinoreg_edge.adapt.fine_tune import FineTuneSettings
    from dinoreg_edge.adapt.pipeline import AdaptSettings, SiteAdapter
    from dinoreg_edge.data.pairs import load_pairs
    from dinoreg_edge.runtime.bundle import sha256_file, update_manifest, verify_bundle
    from dinoreg_edge.runtime.pipeline import Registrar

    _record(tmp_path / "rec", frames=40)
    settings = AdaptSettings(
        pairs=SitePairSettings(holdout=0.3),
        training=FineTuneSettings(steps=2, minutes=None, synthetic=0, views=1, replay_pairs=0),
    )
    state = SiteAdapter(tmp_path / "rec", base_bundle, tmp_path / "out", settings, say=lambda _m: None).run()
    out = tmp_path / "out"
    assert state["training"]["steps"] == 2 and state["pairs"]["tail_frames"] == [28, 39]
    assert len((out / "trajectory.txt").read_text().splitlines()) == len(
        json.loads((out / "poses.json").read_text())["frames"]
    )
    manifest = verify_bundle(out / "bundle")
    record = manifest.model_extra["adaptation"]
    assert record["base_manifest_sha256"] == sha256_file(base_bundle / "manifest.json")
    assert record["steps"] == 2 and record["pose_source"].startswith("tracking")
    assert len(record["recording_sha256"]) == 64 and record["verdict"] in ("better", "not better")
    assert record["verdict"] == ("better" if record["self_check"]["better"] else "not better")
    for name in ("base", "adapted"):  # the inlier ratio that breaks a tie is a percentage, measured
        ratio = record["self_check"][name]["all"]["IR"]
        assert ratio is not None and 0.0 <= ratio <= 100.0
    verifier = manifest.acceptance["verifier"]
    assert (
        verifier["threshold"]
        >= json.loads((base_bundle / "manifest.json").read_text())["acceptance"]["verifier"]["threshold"]
    )
    assert "site" in verifier["calibration"]
    Registrar(out / "bundle")  # it loads as a deployable bundle

    with pytest.raises(InputError, match="--resume"):
        SiteAdapter(tmp_path / "rec", base_bundle, out, settings, say=lambda _m: None)
    again = SiteAdapter(
        tmp_path / "rec", base_bundle, out, dataclasses.replace(settings, resume=True), say=lambda _m: None
    ).run()
    assert state["peak_rss_mb"] > 0
    after = state["peak_rss_mb_after"]  # the peak so far after each step: it only grows, up to the run's
    assert list(after) == ["estimate_poses", "build_pairs", "fine_tune", "make_bundle", "check", "record"]
    assert list(after.values()) == sorted(after.values()) and after["record"] == state["peak_rss_mb"]
    assert again["seconds"] == dict(
        state["seconds"], check=again["seconds"]["check"], record=again["seconds"]["record"]
    )
    # the base given a stricter verifier since (a fold bundle given one, say): resume makes the bundle again
    changed = tmp_path / "changed-base"
    shutil.copytree(base_bundle, changed)
    update_manifest(changed, "acceptance", lambda a: dict(a, verifier=dict(a["verifier"], threshold=0.995)))
    third = SiteAdapter(
        tmp_path / "rec", changed, out, dataclasses.replace(settings, resume=True), say=lambda _m: None
    ).run()
    # made again (its time, rounded to 0.1 s, could match the first one's by chance: the hash cannot)
    assert third["bundle"]["base_manifest_sha256"] == sha256_file(changed / "manifest.json")
    assert state["bundle"]["base_manifest_sha256"] != third["bundle"]["base_manifest_sha256"]
    assert third["seconds"]["fine_tune"] == state["seconds"]["fine_tune"]  # the fine-tuning is kept
    assert verify_bundle(out / "bundle").acceptance["verifier"]["threshold"] >= 0.995
    # more self-check pairs asked for: only the check's pairs and the check again, the bundle kept
    more = dataclasses.replace(settings, resume=True, pairs=SitePairSettings(holdout=0.3, check_per_bin=40))
    fourth = SiteAdapter(tmp_path / "rec", changed, out, more, say=lambda _m: None).run()
    assert fourth["pairs"]["settings"]["check_per_bin"] == 40 and fourth["pairs"]["train"] == state["pairs"]["train"]
    assert fourth["seconds"]["make_bundle"] == third["seconds"]["make_bundle"]
    assert fourth["pairs"]["check"]["kept_for_check"] >= state["pairs"]["check"]["kept_for_check"]
    assert len(load_pairs(out / "pairs" / "check.json").pairs) == fourth["pairs"]["check"]["kept_for_check"]
    with pytest.raises(InputError, match=r"--holdout 0.2: this adaptation held back 0.3 of the frames"):
        SiteAdapter(
            tmp_path / "rec",
            changed,
            out,
            dataclasses.replace(settings, resume=True, pairs=SitePairSettings()),
            say=lambda _m: None,
        ).run()
    # an adaptation that predates the stored settings resumes with its own share and draws the check again
    state_file = out / "adapt.json"
    legacy = json.loads(state_file.read_text())
    del legacy["pairs"]["settings"]
    state_file.write_text(json.dumps(legacy))
    resumed = SiteAdapter(tmp_path / "rec", changed, out, more, say=lambda _m: None).run()
    assert resumed["pairs"]["settings"]["holdout"] == 0.3 and resumed["pairs"]["train"] == state["pairs"]["train"]


def test_the_cli_draws_as_many_check_pairs_as_the_settings_do() -> None:
    import inspect

    from dinoreg_edge.cli.adapt import command

    assert inspect.signature(command).parameters["check_pairs"].default == SitePairSettings().check_per_bin


def test_every_fine_tuning_option_of_the_cli_reaches_the_settings(tmp_path, monkeypatch) -> None:
    """--synthetic, --views ... are what the fine-tuning gets (those two were once accepted and dropped),
    and the CLI's defaults are the settings' own."""
    import inspect

    from typer.testing import CliRunner

    from dinoreg_edge.adapt import pipeline
    from dinoreg_edge.adapt.fine_tune import FineTuneSettings
    from dinoreg_edge.cli import app
    from dinoreg_edge.cli.adapt import command

    seen = {}

    class Captured(Exception):
        pass

    class FakeAdapter:
        def __init__(self, recording, base, out, settings, say=print, progress=None) -> None:
            seen["training"] = settings.training
            raise Captured

    monkeypatch.setattr(pipeline, "SiteAdapter", FakeAdapter)
    args = ["adapt", str(tmp_path), "--out", str(tmp_path / "out"), "--device", "cpu"]
    given = {
        "--steps": "7",
        "--minutes": "3",
        "--lr": "0.0002",
        "--replay-pairs": "5",
        "--synthetic": "9",
        "--views": "2",
    }
    result = CliRunner().invoke(app, args + [x for kv in given.items() for x in kv])
    assert isinstance(result.exception, Captured), result.output
    t = seen["training"]
    assert (t.steps, t.minutes, t.lr, t.replay_pairs, t.synthetic, t.views) == (7, 3.0, 2e-4, 5, 9, 2)
    defaults = FineTuneSettings()
    params = inspect.signature(command).parameters
    for name in ("steps", "minutes", "lr", "replay_pairs", "synthetic", "views"):
        assert params[name].default == getattr(defaults, name), name


@pytest.mark.parametrize(
    ("field", "value", "option"),
    [
        ("steps", 0, "--steps"),
        ("minutes", -1.0, "--minutes"),
        ("lr", 0.0, "--lr"),
        ("replay_pairs", -1, "--replay"),
        ("views", 0, "--views"),
    ],
)
def test_fine_tune_settings_name_the_option_a_bad_value_came_from(field, value, option) -> None:
    from dinoreg_edge.adapt.fine_tune import FineTuneSettings

    with pytest.raises(InputError, match=option):
        FineTuneSettings(**{field: value})
