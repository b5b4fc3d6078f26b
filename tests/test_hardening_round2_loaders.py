"""M14 hardening, second round: the YAML / JSON loaders (items 1, 4, 9, 14, 21c and 21d of the issue).

Calibration YAML (``calib/formats``), ``deploy.yaml`` (``app/deploy_config.py``), a bundle's
``manifest.json`` (``runtime/bundle.py``) and the pairs file (``data/pairs.py``) are read by one
bounded loader (``core/documents.py``): a hostile file is one line naming the file and what was
expected, exit 2, quickly and in little memory, never a traceback.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from realdata import REDKITCHEN, require
from test_hardening_inputs import _frame_args, _register, _ros_yaml
from typer.testing import CliRunner

from dinoreg_edge.app.deploy_config import load_deploy_config
from dinoreg_edge.calib.camera import CalibrationError, intrinsic_matrix
from dinoreg_edge.calib.formats import load_calibration
from dinoreg_edge.cli import app
from dinoreg_edge.data.pairs import load_pairs
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.bundle import BundleError, read_manifest
from dinoreg_edge.runtime.settings import RegistrationSettings

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BUNDLE = ROOT / "models" / "default-int8"
K = intrinsic_matrix(585.0, 585.0, 320.0, 240.0)
SYNTHETIC = "source: {type: synthetic, options: {num_frames: 2, width: 160, height: 120}}\n"
MAX_MESSAGE = 1000  # a one-line error quotes a little of the input, never the whole of it
QUICK_S = 5.0  # refusing a hostile file takes well under this (the alias bomb took 8-19 s)


def _alias_bomb(levels: int = 8, width: int = 9) -> str:
    """A ROS camera_info whose camera_matrix is ``levels`` nested aliases of ``width``x each: under 1 KB
    of text that expands to width**levels values."""
    lines = ["image_width: 640", "image_height: 480", "l0: &l0 [" + ", ".join(["1.0"] * width) + "]"]
    for i in range(1, levels):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * width) + "]")
    lines.append(f"camera_matrix: *l{levels - 1}")
    text = "\n".join(lines) + "\n"
    assert len(text) < 1024
    return text


def _one_error_line(result, *says: str) -> str:
    """Exit 2, no traceback, one short ``error:`` line on stderr saying each of ``says``."""
    assert result.exit_code == 2, result.output[:MAX_MESSAGE]
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)[:MAX_MESSAGE]
    assert len(result.output) < MAX_MESSAGE, f"{len(result.output)} characters of output"
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for text in says:
        assert text in lines[0], lines[0]
    return lines[0]


def _timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def _invoke(*args) -> object:
    return CliRunner().invoke(app, [str(a) for a in args])


def _raises(error: type[Exception], fn, *args) -> str:
    """The message of the ``error`` that ``fn(*args)`` raises, which is short and comes quickly."""
    t0 = time.perf_counter()
    with pytest.raises(error) as info:
        fn(*args)
    assert time.perf_counter() - t0 < QUICK_S
    message = str(info.value)
    assert len(message) < MAX_MESSAGE and "\n" not in message, message[:MAX_MESSAGE]
    return message


# ---------------------------------------------------------------------------------------------- item 1
def test_item1_an_alias_bomb_calibration_is_refused_at_load(tmp_path: Path) -> None:
    bomb = tmp_path / "camera.yaml"
    bomb.write_text(_alias_bomb())
    message = _raises(CalibrationError, load_calibration, bomb)
    assert "camera.yaml" in message and "aliases" in message
    # A recursive alias is refused too, and a file that uses an anchor within bounds still loads.
    looped = tmp_path / "looped.yaml"
    looped.write_text("image_width: 640\nimage_height: 480\ncamera_matrix: &m {rows: 3, cols: 3, data: *m}\n")
    assert "looped.yaml" in _raises(CalibrationError, load_calibration, looped)
    ok = tmp_path / "ok.yaml"
    ok.write_text(
        "image_width: 640\nimage_height: 480\n"
        "camera_matrix: &k {rows: 3, cols: 3, data: [585.0, 0.0, 320.0, 0.0, 585.0, 240.0, 0.0, 0.0, 1.0]}\n"
        "projection_matrix: {rows: 3, cols: 4, data: [585.0, 0, 320, 0, 0, 585, 240, 0, 0, 0, 1, 0]}\n"
        "rectification_matrix: {rows: 3, cols: 3, data: [1, 0, 0, 0, 1, 0, 0, 0, 1]}\n"
        "other: *k\n"
    )
    np.testing.assert_array_equal(load_calibration(ok).K, K)


def test_item1_an_alias_bomb_through_register_and_run(tmp_path: Path, monkeypatch) -> None:
    bomb = tmp_path / "camera.yaml"
    bomb.write_text(_alias_bomb())
    require(REDKITCHEN)
    result, seconds = _timed(_register, monkeypatch, *_frame_args(0, 20), "--intrinsics", str(bomb))
    _one_error_line(result, "camera.yaml", "aliases")
    assert seconds < QUICK_S
    if not (DEFAULT_BUNDLE / "manifest.json").is_file():
        pytest.skip(f"{DEFAULT_BUNDLE} has no manifest.json")
    deploy = tmp_path / "deploy.yaml"
    deploy.write_text(f"bundle: {DEFAULT_BUNDLE}\n{SYNTHETIC}calibration: camera.yaml\n")
    _one_error_line(_invoke("run", deploy, "--out", tmp_path / "out"), "camera.yaml", "aliases")
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------------------------- item 4
def test_item4_a_deploy_yaml_that_is_not_utf8_is_one_line(tmp_path: Path) -> None:
    deploy = tmp_path / "deploy.yaml"
    deploy.write_bytes(b"bundle: \xff\xfe\n")
    message = _raises(InputError, load_deploy_config, deploy)
    assert "deploy.yaml" in message and "not UTF-8 text (byte 0xff at offset 8)" in message
    _one_error_line(_invoke("run", deploy, "--out", tmp_path / "out"), "deploy.yaml", "not UTF-8")


# ---------------------------------------------------------------------------------------------- item 9
def _deep_files(tmp_path: Path) -> dict[str, Path]:
    files = {
        "list.yaml": "[" * 50_000,
        "map.yaml": "{a: " * 20_000,
        "deploy.yaml": f"bundle: {DEFAULT_BUNDLE}\n{SYNTHETIC}runtime: " + "[" * 30_000 + "\n",
        "pairs.json": "[" * 100_000,
        "bundle/manifest.json": "[" * 200_000,
    }
    (tmp_path / "bundle").mkdir()
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    return {name: tmp_path / name for name in files}


def test_item9_deeply_nested_documents_are_refused_by_every_reader(tmp_path: Path) -> None:
    deep = _deep_files(tmp_path)
    for name in ("list.yaml", "map.yaml"):
        assert name in _raises(CalibrationError, load_calibration, deep[name])
    for error, reader, name in (
        (InputError, load_deploy_config, "deploy.yaml"),
        (InputError, load_pairs, "pairs.json"),
        (BundleError, read_manifest, "bundle/manifest.json"),
    ):
        message = _raises(error, reader, deep[name].parent if name.startswith("bundle/") else deep[name])
        assert name in message and "nested deeper than" in message, message
    # Nesting within the bound is still read: a calibration YAML 30 levels deep is a format problem, not depth.
    nested = tmp_path / "nested.yaml"
    nested.write_text("image_width: 640\nimage_height: 480\ncamera_matrix: " + "[" * 30 + "]" * 30 + "\n")
    assert "nested deeper" not in _raises(CalibrationError, load_calibration, nested)


def test_item9_deeply_nested_documents_through_the_commands(tmp_path: Path, monkeypatch) -> None:
    deep = _deep_files(tmp_path)
    _one_error_line(_invoke("run", deep["deploy.yaml"], "--out", tmp_path / "out"), "deploy.yaml", "nested deeper")
    for form in (("bench", "registration"), ("bench",)):
        result = _invoke(*form, deep["pairs.json"], "--bundle", DEFAULT_BUNDLE, "--json-out", tmp_path / "bench.json")
        _one_error_line(result, "pairs.json", "nested deeper")
    require(REDKITCHEN)
    intrinsics = REDKITCHEN / "camera-intrinsics.txt"
    result = _invoke("register", "--bundle", tmp_path / "bundle", *_frame_args(0, 20), "--intrinsics", intrinsics)
    _one_error_line(result, "manifest.json", "nested deeper")
    for name in ("list.yaml", "map.yaml"):
        result = _register(monkeypatch, *_frame_args(0, 20), "--intrinsics", str(deep[name]))
        _one_error_line(result, name, "nested deeper")
    assert not (tmp_path / "out").exists() and not (tmp_path / "bench.json").exists()


# ---------------------------------------------------------------------------------------------- item 14
def test_item14_yaml_syntax_and_tag_errors_are_one_line(tmp_path: Path) -> None:
    marker = tmp_path / "executed"
    cases = {
        "tag.yaml": (f"bundle: !!python/object/apply:os.mkdir [{str(marker)!r}]\n{SYNTHETIC}", "line 1, column 9"),
        "syntax.yaml": (f"bundle: x\n{SYNTHETIC}runtime: {{threads: 2\n", "line 4"),
        "indent.yaml": ("bundle: x\n  source: y\n", "line 2"),
    }
    for name, (text, where) in cases.items():
        path = tmp_path / name
        path.write_text(text)
        message = _raises(InputError, load_deploy_config, path)
        assert name in message and "not valid YAML" in message and where in message, message
        _one_error_line(_invoke("run", path, "--out", tmp_path / "out"), name, where)
    assert "python/object/apply" in _raises(InputError, load_deploy_config, tmp_path / "tag.yaml")
    assert not marker.exists()  # the tag is refused, never run


# ---------------------------------------------------------------------------------------------- item 21c
def test_item21c_a_boolean_is_not_a_thread_count(tmp_path: Path) -> None:
    for field in ("threads", "max_points"):
        with pytest.raises(ValueError, match=field):
            RegistrationSettings(**{field: True})
    assert RegistrationSettings(threads=1, max_points=None).threads == 1  # within any CPU count (threads are bounded)
    deploy = tmp_path / "deploy.yaml"
    deploy.write_text(f"bundle: x\n{SYNTHETIC}runtime: {{threads: true}}\n")
    assert "field 'runtime.threads'" in _raises(InputError, load_deploy_config, deploy)
    _one_error_line(_invoke("run", deploy, "--out", tmp_path / "out"), "runtime.threads", "integer")
    deploy.write_text(f"bundle: x\n{SYNTHETIC}runtime: {{threads: 1, max_points: 5000}}\n")
    config = load_deploy_config(deploy)
    assert (config.runtime.threads, config.runtime.max_points) == (1, 5000)


# ---------------------------------------------------------------------------------------------- item 21d
def test_item21d_a_duplicate_yaml_key_is_refused_naming_key_file_and_line(tmp_path: Path, monkeypatch) -> None:
    deploy = tmp_path / "deploy.yaml"
    deploy.write_text(f"bundle: a\n{SYNTHETIC}bundle: b\n")
    message = _raises(InputError, load_deploy_config, deploy)
    assert "deploy.yaml" in message and "duplicate key 'bundle'" in message and "line 3" in message, message
    _one_error_line(_invoke("run", deploy, "--out", tmp_path / "out"), "deploy.yaml", "duplicate key 'bundle'")
    deploy.write_text(f"bundle: a\n{SYNTHETIC}runtime:\n  threads: 2\n  threads: 1\n")
    assert "duplicate key 'threads'" in _raises(InputError, load_deploy_config, deploy)
    # A merge key's values are overridden by the mapping's own keys: that is no duplicate.
    merged = tmp_path / "merged.yaml"
    merged.write_text(f"bundle: a\n{SYNTHETIC}runtime:\n  <<: {{threads: 2, max_points: 5000}}\n  threads: 1\n")
    assert load_deploy_config(merged).runtime.threads == 1

    camera = _ros_yaml(tmp_path / "camera.yaml", K, (640, 480))
    camera.write_text(camera.read_text() + "image_width: 1280\n")
    message = _raises(CalibrationError, load_calibration, camera)
    assert "camera.yaml" in message and "duplicate key 'image_width'" in message and "line 6" in message, message
    require(REDKITCHEN)
    result = _register(monkeypatch, *_frame_args(0, 20), "--intrinsics", str(camera))
    _one_error_line(result, "camera.yaml", "duplicate key 'image_width'")
