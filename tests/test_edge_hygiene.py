"""Edge hygiene (M8b): nothing collected by the runtimes the project loads, nothing written outside the
output folder but the declared cache, and deploy.yaml's calibration reaching every replay source."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from realdata import DATA, require

ROOT = Path(__file__).resolve().parents[1]
TUM = DATA / "tum-fr1-xyz"


def _files_under(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def _clean_env(home: Path) -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("ORT_", "DINOREG_", "XDG_")) and k not in ("MPLCONFIGDIR",)
    }
    env["HOME"] = str(home)
    return env


def test_a_registration_writes_nothing_under_home_but_the_declared_cache(tmp_path, tiny_bundle):
    """A registration (the public API, then a figure) with HOME pointed at an empty folder: ONNX
    Runtime's usage-event store (~/.cache/Microsoft/DeveloperTools/.onnxruntime) must not appear;
    the only thing written is matplotlib's font cache, in the project's cache folder."""
    bundle, _ = tiny_bundle
    home = tmp_path / "home"
    home.mkdir()
    script = f"""
import numpy as np
from dinoreg_edge import Registrar
from dinoreg_edge.devices.synthetic import SyntheticScene
from dinoreg_edge.core.plotting import headless_pyplot
ref, src, T, _ = SyntheticScene(seed=4).sample_pair(overlap=0.6, rng=np.random.default_rng(0))
result = Registrar({str(bundle)!r}, threads=1).register_rgbd(ref.color, ref.depth, src.color, src.depth, ref.K)
plt = headless_pyplot()
plt.figure(); plt.plot([0, 1]); plt.savefig({str(tmp_path / "figure.png")!r})
print("status", result.status)
"""
    run = subprocess.run(
        [sys.executable, "-c", script], env=_clean_env(home), capture_output=True, text=True, timeout=300, cwd=tmp_path
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "status" in run.stdout
    written = _files_under(home)
    assert not [f for f in written if "onnxruntime" in f.lower() or "Microsoft" in f], written
    assert all(f.startswith(".cache/dinoreg-edge/") for f in written), written


def test_importing_onnxruntime_without_the_project_does_record_events(tmp_path):
    """The control: the files the test above checks for are what ONNX Runtime writes on its own."""
    home = tmp_path / "home"
    home.mkdir()
    run = subprocess.run(
        [sys.executable, "-c", "import onnxruntime"], env=_clean_env(home), capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0, run.stderr
    written = _files_under(home)
    if not written:
        pytest.skip("this ONNX Runtime build records no usage events (nothing to turn off)")
    assert any("onnxruntime" in f for f in written), written


def test_telemetry_opt_in_leaves_onnxruntime_alone(monkeypatch):
    from dinoreg_edge import telemetry

    monkeypatch.setenv(telemetry.OPT_IN_VARIABLE, "1")
    for name in telemetry.ORT_OPT_OUT_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    assert telemetry.telemetry_allowed()
    telemetry.disable_onnxruntime_telemetry()
    assert not any(name in os.environ for name in telemetry.ORT_OPT_OUT_VARIABLES)
    monkeypatch.delenv(telemetry.OPT_IN_VARIABLE)
    telemetry.disable_onnxruntime_telemetry()
    assert all(os.environ.get(name) == "1" for name in telemetry.ORT_OPT_OUT_VARIABLES)


def _tum_copy(tmp_path: Path, name: str) -> Path:
    """A TUM folder named ``name`` whose lists point at the shared images (nothing is copied)."""
    folder = tmp_path / name
    folder.mkdir()
    for list_name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        text = (TUM / list_name).read_text()
        text = text.replace(" rgb/", f" {TUM}/rgb/").replace(" depth/", f" {TUM}/depth/")
        (folder / list_name).write_text(text)
    return folder


def test_deploy_calibration_overrides_a_tum_replay(tmp_path, tiny_bundle):
    """source: {type: tum} + calibration: K.txt on a folder without intrinsics: run uses the given K
    (it used to stop with 'no intrinsics ... pass K=' before the override applied)."""
    require(TUM)
    from dinoreg_edge.app.deploy_config import load_deploy_config
    from dinoreg_edge.app.run import make_source, run_stream

    bundle, _ = tiny_bundle
    folder = _tum_copy(tmp_path, "desk-recording")
    (tmp_path / "K.txt").write_text("520 0 320\n0 520 240\n0 0 1\n")
    cfg = {
        "bundle": str(bundle),
        "source": {"type": "tum", "path": str(folder), "options": {"stop": 3}},
        "calibration": "K.txt",
        "outputs": {"dir": str(tmp_path / "out")},
    }
    (tmp_path / "deploy.yaml").write_text(yaml.safe_dump(cfg))
    config = load_deploy_config(tmp_path / "deploy.yaml")
    source = make_source(config)
    source.open()
    np.testing.assert_array_equal(source.camera.K, [[520, 0, 320], [0, 520, 240], [0, 0, 1]])
    summary = run_stream(config, say=lambda m: None)
    assert summary["frames_in"] == 3 and summary["bad_frames"] == 0, summary
    # both ways of giving the camera at once is ambiguous
    cfg["source"]["options"]["K"] = "K.txt"
    (tmp_path / "deploy.yaml").write_text(yaml.safe_dump(cfg))
    from dinoreg_edge.errors import InputError

    with pytest.raises(InputError, match="calibration and source.options.K"):
        make_source(load_deploy_config(tmp_path / "deploy.yaml"))


def test_tum_replay_knows_the_benchmark_sensors_by_folder_name(tmp_path, caplog):
    require(TUM)
    import logging

    from dinoreg_edge.devices.replay import TUMSource
    from dinoreg_edge.errors import InputError

    with caplog.at_level(logging.INFO):
        src = TUMSource(TUM)
        src.open()
    np.testing.assert_allclose(src.camera.K, [[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])
    np.testing.assert_allclose(src.camera.distortion, [0.2624, -0.9531, -0.0054, 0.0026, 1.1633])
    assert "published freiburg1" in caplog.text and "published" in src.camera_source
    fr3 = TUMSource(_tum_copy(tmp_path, "rgbd_dataset_freiburg3_long_office_household"))
    fr3.open()
    assert fr3.camera.K[0, 0] == 535.4 and not np.any(fr3.camera.distortion)
    with pytest.raises(InputError, match="no intrinsics"):
        TUMSource(_tum_copy(tmp_path, "my-desk")).open()


def test_setup_builds_the_package_without_setuptools_warnings(tmp_path):
    """`pip install` of the project prints no setuptools warnings about package data (they hid the
    lines that matter on a fresh machine)."""
    import shutil

    # a copy (without the virtualenv, the history and the large model files), so that the build
    # leaves nothing (build/, *.egg-info) in the checkout under test
    tree = tmp_path / "src"
    shutil.copytree(
        ROOT,
        tree,
        ignore=shutil.ignore_patterns(
            ".venv", ".git", "build", "*.egg-info", "__pycache__", "*.onnx", "*.pt", "*.png", "tests"
        ),
    )
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp_path / "wheel"),
            str(tree),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    noise = [
        line
        for line in (run.stdout + run.stderr).splitlines()
        if "SetuptoolsDeprecationWarning" in line
        or "Package would be ignored" in line
        or "Installing" in line
        and "as data is deprecated" in line
    ]
    assert not noise, "\n".join(noise[:10])
