"""M14 hardening, second round, of ``dinoreg-edge run``: hostile deploy.yaml values and folders.

Item numbers are the issue's. Bad input is one ``error:`` line and exit 2 with nothing written; a
refused result is exit 1; never a traceback; nothing is written outside the output folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from realdata import DATA, KITTI, REDKITCHEN, require
from test_hardening_run import _deploy, _ListSource, _one_error_line, _records, _run

import dinoreg_edge.app.run as run_mod
from dinoreg_edge.app.deploy_config import load_deploy_config
from dinoreg_edge.cli.errors import EXIT_BAD_INPUT, EXIT_OK
from dinoreg_edge.devices.base import Frame
from dinoreg_edge.errors import InputError

TUM = DATA / "tum-fr1-xyz"


# -- item 2: source.options are checked by type ------------------------------------------------


@pytest.mark.parametrize(
    "options, says",
    [
        ({"num_frames": 3, "scene": 5}, "source.options.scene: not an option of source type 'synthetic'"),
        ({"num_frames": 3, "noise": "loud"}, "source.options.noise: expected a dictionary"),
        ({"num_frames": "three"}, "source.options.num_frames: expected a valid integer"),
        ({"num_frames": 3, "realtime": "yes"}, "source.options.realtime: expected a valid boolean"),
        ({"num_frames": 3, "noise": {"dropout": 3}}, "source.options.noise: SensorNoise.dropout must be in [0, 1]"),
        ({"num_frames": 3, "noise": {"dropx": 1}}, "source.options.noise.dropx"),
    ],
)
def test_item2_source_options_are_checked_by_type(tmp_path, options, says):
    deploy = _deploy(tmp_path, "nowhere", source={"type": "synthetic", "options": options})
    result = _run(deploy)
    assert result.exit_code == EXIT_BAD_INPUT, (result.output, result.exception)
    _one_error_line(result, says)
    assert not (tmp_path / "out").exists()


def test_item2_typed_options_reach_the_source():
    from dinoreg_edge.app.run import make_source
    from dinoreg_edge.devices.synthetic.noise import SensorNoise

    config = _config_from({"bundle": "b", "source": {"type": "synthetic", "options": {"noise": {}}}})
    source = make_source(config)
    assert isinstance(source.noise, SensorNoise) and source.noise.dropout == SensorNoise().dropout


def _config_from(cfg: dict):
    from dinoreg_edge.app.deploy_config import DeployConfig

    return DeployConfig.model_validate(cfg)


def test_item2_every_source_type_declares_its_options_as_constructor_keywords():
    """Each options model names only keywords its factory takes, with the factory's defaults."""
    import inspect

    from dinoreg_edge.devices.registry import SOURCES

    for source_type in SOURCES.values():
        model = source_type.options_model()
        accepted = source_type.option_names()
        assert model.model_fields and set(model.model_fields) <= set(accepted or ()), source_type.name
        factory = source_type.load()
        defaults = {}
        for cls in reversed(inspect.getmro(factory)):
            if "__init__" in vars(cls):
                defaults.update(
                    {p.name: p.default for p in inspect.signature(vars(cls)["__init__"]).parameters.values()}
                )
        for name, info in model.model_fields.items():
            assert info.default == defaults[name], (source_type.name, name)


# -- item 3: the calibration's image size -------------------------------------------------------


def _ros_calibration(path: Path, width: int, height: int) -> Path:
    from dinoreg_edge.calib.camera import Camera
    from dinoreg_edge.calib.formats import save_calibration
    from dinoreg_edge.devices.synthetic import SyntheticSource

    save_calibration(
        path, Camera(K=SyntheticSource(1, 3, width=width, height=height).K, image_size=(width, height)), "ros"
    )
    return path


def _spy_on_K(monkeypatch) -> list[np.ndarray]:
    from dinoreg_edge.runtime.stream import StreamRegistrar

    seen, original = [], StreamRegistrar.register_frame

    def register_frame(self, inputs, *a, **k):
        seen.append(np.array(inputs.K))
        return original(self, inputs, *a, **k)

    monkeypatch.setattr(StreamRegistrar, "register_frame", register_frame)
    return seen


def test_item3_a_calibration_for_a_uniform_resize_is_scaled(tmp_path, tiny_bundle, monkeypatch):
    from dinoreg_edge.devices.synthetic import SyntheticSource

    bundle, _ = tiny_bundle
    seen = _spy_on_K(monkeypatch)
    calib = _ros_calibration(tmp_path / "ros.yaml", 320, 240)  # frames are 160x120: half of it
    result = _run(_deploy(tmp_path, bundle, calibration=str(calib)))
    assert result.exit_code == EXIT_OK, result.output
    expected = SyntheticSource(1, 3, width=160, height=120).K
    assert seen and all(np.allclose(K, expected) for K in seen), (seen[0], expected)


def test_item3_a_calibration_of_another_camera_is_refused_at_start(tmp_path, tiny_bundle):
    require(REDKITCHEN)
    bundle, _ = tiny_bundle
    kitti_calib = require(KITTI) / "calib" / "000000.txt"  # 1242x375, principal point (609, 172)
    source = {"type": "3dmatch", "path": str(REDKITCHEN), "options": {"stop": 2}}  # 640x480
    result = _run(_deploy(tmp_path, bundle, source=source, calibration=str(kitti_calib)))
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    line = _one_error_line(result, "calibration")
    assert "000000.txt" in line and "640x480" in line
    assert not (tmp_path / "out").exists()

    calib = _ros_calibration(tmp_path / "ros.yaml", 640, 400)  # not a resize of the 160x120 frames
    result = _run(_deploy(tmp_path, bundle, calibration=str(calib)))
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    line = _one_error_line(result, "640x400")
    assert "160x120" in line and not (tmp_path / "out").exists()


def test_item3_a_frame_the_calibration_does_not_fit_is_a_bad_frame(tmp_path, tiny_bundle, monkeypatch):
    import cv2

    from dinoreg_edge.devices.synthetic import SyntheticSource

    bundle, _ = tiny_bundle
    frames = list(SyntheticSource(num_frames=3, seed=3, width=160, height=120))
    odd = frames[1]
    frames[1] = Frame(
        index=1,
        timestamp=odd.timestamp,
        color=cv2.resize(odd.color, (160, 100)),
        depth=cv2.resize(odd.depth, (160, 100)),
    )
    monkeypatch.setattr(run_mod, "make_source", lambda config: _ListSource(frames))
    seen = _spy_on_K(monkeypatch)
    calib = _ros_calibration(tmp_path / "ros.yaml", 320, 240)
    result = _run(_deploy(tmp_path, bundle, calibration=str(calib)))
    assert result.exit_code == EXIT_OK, result.output
    records = _records(tmp_path / "out")
    assert records[1]["dropped"] == "bad_frame" and "160x100" in records[1]["reason"], records[1]
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["dropped"]["bad_frame"] == 1
    assert len(seen) == 2 and np.allclose(seen[0], frames[0].camera.K)


# -- item 5: outputs stay inside outputs.dir ----------------------------------------------------


@pytest.mark.parametrize(
    "outputs, field",
    [
        ({"trajectory": "../x.txt"}, "outputs.trajectory"),
        ({"frames": "/tmp/elsewhere/frames.jsonl"}, "outputs.frames"),
        ({"summary": "sub/../../summary.json"}, "outputs.summary"),
    ],
)
def test_item5_outputs_cannot_leave_the_output_folder(tmp_path, outputs, field):
    with pytest.raises(InputError, match=rf"field '{field}'.*inside outputs.dir"):
        load_deploy_config(_deploy(tmp_path, "b", outputs={"dir": "out", **outputs}))
    result = _run(_deploy(tmp_path, "b", outputs={"dir": str(tmp_path / "out"), **outputs}))
    assert result.exit_code == EXIT_BAD_INPUT
    _one_error_line(result, field)
    assert not (tmp_path / "x.txt").exists() and not (tmp_path / "out").exists()
    # a subfolder of outputs.dir is inside it
    load_deploy_config(_deploy(tmp_path, "b", outputs={"dir": "out", "trajectory": "poses/./trajectory.txt"}))


def test_item5_a_linked_subfolder_cannot_take_an_output_out(tmp_path, tiny_bundle):
    bundle, _ = tiny_bundle
    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (out / "logs").symlink_to(elsewhere)
    deploy = _deploy(tmp_path, bundle, outputs={"dir": str(out), "frames": "logs/frames.jsonl"})
    result = _run(deploy, "--overwrite")
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    _one_error_line(result, "outputs.frames")
    assert not any(elsewhere.iterdir())


# -- item 8: one run per output folder ----------------------------------------------------------


@pytest.mark.parametrize("when", ["before the outputs", "while streaming"])
def test_item8_two_runs_into_one_folder_one_is_refused(tmp_path, tiny_bundle, monkeypatch, when):
    """The second run, started while the first is in its start-up or its stream, is refused: the
    outputs are one run's, whole."""
    bundle, _ = tiny_bundle
    deploy, out = _deploy(tmp_path, bundle), tmp_path / "new"
    config = load_deploy_config(deploy)
    seconds = []

    def second_run():
        if not seconds:
            seconds.append(None)  # once: the second run's own start must not start a third
            seconds[0] = _run(deploy, "--out", out, "--overwrite")

    if when == "before the outputs":  # both passed the empty-folder check; the second runs first
        make_source = run_mod.make_source

        def opening_source(config):
            source = make_source(config)
            opened = source.open

            def open_then_race():
                opened()
                second_run()

            source.open = open_then_race
            return source

        monkeypatch.setattr(run_mod, "make_source", opening_source)
        with pytest.raises(InputError, match="new"):
            run_mod.run_stream(config, out_dir=out, say=lambda m: None, overwrite=False)
        assert seconds[0].exit_code == EXIT_OK, seconds[0].output
    else:
        summary = run_mod.run_stream(
            config, out_dir=out, say=lambda m: None, overwrite=False, on_frame=lambda n: second_run()
        )
        assert summary["ok"] and summary["processed"] == 3
        assert seconds[0].exit_code == EXIT_BAD_INPUT, seconds[0].output
        _one_error_line(seconds[0], "another run")
    records = [r for r in _records(out) if "dropped" not in r]
    assert [r["index"] for r in records] == [0, 1, 2]
    assert len((out / "trajectory.txt").read_text().splitlines()) == 3
    assert json.loads((out / "summary.json").read_text())["processed"] == 3
    assert sorted(p.name for p in out.iterdir()) == ["frames.jsonl", "summary.json", "trajectory.txt"]


# -- item 13: every output path is checked before the stream -----------------------------------


def test_item13_an_output_in_a_subfolder_is_written_and_a_blocked_one_refused_up_front(tmp_path, tiny_bundle):
    bundle, _ = tiny_bundle
    out = tmp_path / "out"
    result = _run(_deploy(tmp_path, bundle, outputs={"dir": str(out), "summary": "sub/dir/summary.json"}))
    assert result.exit_code == EXIT_OK, result.output
    assert json.loads((out / "sub" / "dir" / "summary.json").read_text())["processed"] == 3

    blocked = tmp_path / "blocked"
    blocked.mkdir()
    (blocked / "sub").write_text("a file where the summary's folder would be\n")
    result = _run(
        _deploy(tmp_path, bundle, outputs={"dir": str(blocked), "summary": "sub/summary.json"}), "--overwrite"
    )
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    _one_error_line(result, "outputs.summary")
    assert sorted(p.name for p in blocked.iterdir()) == ["sub"]  # the stream never started


# -- item 17: one cache folder ------------------------------------------------------------------


@pytest.mark.parametrize("env", ["DINOREG_CACHE_DIR", "XDG_CACHE_HOME", "HOME"])
def test_item17_untrained_bundles_go_to_the_documented_cache(tmp_path, monkeypatch, env):
    import dinoreg_edge.export.command as export_command

    exported = []

    def fake_export(_ckpt, path, *a, **k):
        exported.append(Path(path))
        Path(path).mkdir(parents=True)
        (Path(path) / "manifest.json").write_text("{}")

    monkeypatch.setattr(export_command, "run_export", fake_export)
    for name in ("DINOREG_CACHE_DIR", "XDG_CACHE_HOME", "DINOREG_EDGE_CACHE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv(env, str(tmp_path / env))
    expected = {
        "DINOREG_CACHE_DIR": tmp_path / env,
        "XDG_CACHE_HOME": tmp_path / env / "dinoreg-edge",
        "HOME": tmp_path / env / ".cache" / "dinoreg-edge",
    }[env]
    config = load_deploy_config(_deploy(tmp_path, "untrained:geometric"))
    path = run_mod.resolve_bundle(config, say=lambda m: None)
    assert path == expected / "untrained-geometric-seed0" and exported == [path]


# -- item 21a: frames.jsonl keys every frame by index -------------------------------------------


def test_item21a_a_frame_the_source_dropped_is_keyed_by_index(tmp_path, tiny_bundle):
    from dinoreg_edge.devices.recorder import Recorder
    from dinoreg_edge.devices.synthetic import SyntheticSource

    bundle, _ = tiny_bundle
    scan = tmp_path / "scan"
    source = SyntheticSource(num_frames=4, seed=3, width=160, height=120)
    with Recorder(scan, camera=source.camera) as recorder:
        for frame in source:
            recorder.write(frame)
    (scan / "frame-000002.color.png").write_bytes(b"not a png")
    result = _run(_deploy(tmp_path, bundle, source={"type": "3dmatch", "path": str(scan)}))
    assert result.exit_code == EXIT_OK, result.output
    records = _records(tmp_path / "out")
    assert all("frame" not in r for r in records), records
    assert [r["index"] for r in records] == [0, 1, 2, 3]
    dropped = records[2]
    assert dropped["dropped"] == "source_skipped" and "frame-000002.color.png" in dropped["reason"]


# -- item 21b: the Redwood reader refuses a TUM folder ------------------------------------------


def test_item21b_redwood_refuses_a_tum_sequence(tmp_path, tiny_bundle):
    from dinoreg_edge.devices.replay.redwood import RedwoodSource

    folder = require(TUM)
    with pytest.raises(InputError, match=r"TUM.*source type 'tum'"):
        RedwoodSource(folder).open()
    result = _run(_deploy(tmp_path, tiny_bundle[0], source={"type": "redwood", "path": str(folder)}))
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    _one_error_line(result, "'tum'")
