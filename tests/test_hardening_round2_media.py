"""M14 "Hardening, second round", media inputs: items 10 (corrupt JPEGs), 19 (the cache folder without a
usable HOME), 20 (a serial LiDAR at the wrong baud rate) and 21e (a huge image against a small calibration)."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from realdata import REDKITCHEN, require
from test_hardening_inputs import _frame_args, _png_header, _register, _ros_yaml
from test_serial_lidar import FakePort, LD06Stream, port_sequence

from dinoreg_edge.core.image_io import ImageReadError, read_color, read_depth

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------- item 10
def _corrupt_copies(folder: Path) -> dict[str, Path]:
    """A real frame with 300 random bytes in the middle (three seeds), and cut at 97 / 99 % with an end marker."""
    data = (require(REDKITCHEN) / "frame-000000.color.jpg").read_bytes()
    out = {}
    for seed in range(3):
        noise = np.random.default_rng(seed).integers(0, 256, 300, dtype=np.uint8).tobytes()
        middle = len(data) // 2
        out[f"noise{seed}"] = data[:middle] + noise + data[middle + 300 :]
    for percent in (97, 99):
        out[f"cut{percent}"] = data[: len(data) * percent // 100] + b"\xff\xd9"
    paths = {}
    for name, body in out.items():
        paths[name] = folder / f"{name}.jpg"
        paths[name].write_bytes(body)
    return paths


def test_item10_a_jpeg_the_decoder_warns_about_is_refused_quietly(tmp_path, capfd):
    for name, path in _corrupt_copies(tmp_path).items():
        # the cut files, and noise2, decoded without a word before; noise0 / noise1 end in libjpeg's grey
        said = r"truncated JPEG \(its last 16x16 block" if name in ("noise0", "noise1") else r"corrupt JPEG"
        with pytest.raises(ImageReadError, match=rf"{name}.jpg: {said}"):
            read_color(path)
    # libjpeg's own warning text does not reach stderr raw (the message above carries it).
    err = capfd.readouterr().err
    assert "Corrupt JPEG" not in err and "Premature end" not in err, err


def test_item10_register_refuses_a_corrupt_jpeg_with_one_line(tmp_path, monkeypatch, capfd):
    noisy = _corrupt_copies(tmp_path)["noise2"]
    args = _frame_args(0, 20)
    args[args.index("--src-color") + 1] = str(noisy)
    result = _register(monkeypatch, *args, "--intrinsics", str(REDKITCHEN / "camera-intrinsics.txt"))
    assert result.exit_code == 2, result.output
    assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1, result.stderr
    assert "noise2.jpg: corrupt JPEG (the decoder says: Corrupt JPEG data" in result.stderr
    assert "Corrupt JPEG" not in capfd.readouterr().err


def test_item10_correct_images_decode_exactly_as_cv2_imread(capfd):
    scan = require(REDKITCHEN)
    for k in range(0, 500, 50):
        color = scan / f"frame-{k:06d}.color.jpg"
        np.testing.assert_array_equal(read_color(color), cv2.imread(str(color), cv2.IMREAD_COLOR))
        depth = scan / f"frame-{k:06d}.depth.png"
        raw = cv2.imread(str(depth), cv2.IMREAD_UNCHANGED)
        expected = np.where(np.isin(raw, (0, 65535)), 0.0, raw.astype(np.float32) / np.float32(1000.0))
        np.testing.assert_array_equal(read_depth(depth), expected)
    assert capfd.readouterr().err == ""


def test_item10_other_stderr_text_written_during_a_decode_is_kept(tmp_path, capfd, monkeypatch):
    """The decoder's warnings are listened for on stderr; text that is not the decoder's goes through."""
    import dinoreg_edge.core.image_io as image_io

    real = cv2.imdecode

    def chatty(buf, flags):
        os.write(2, b"another thread says hello\n")
        return real(buf, flags)

    monkeypatch.setattr(image_io.cv2, "imdecode", chatty)
    assert read_color(require(REDKITCHEN) / "frame-000000.color.jpg").shape == (480, 640, 3)
    assert "another thread says hello" in capfd.readouterr().err


# ---------------------------------------------------------------------------------------------- item 19
def _no_cache_env(monkeypatch) -> None:
    for name in ("DINOREG_CACHE_DIR", "XDG_CACHE_HOME", "MPLCONFIGDIR"):
        monkeypatch.delenv(name, raising=False)


@pytest.mark.parametrize("home", ["", None, "file"])
def test_item19_cache_folder_without_a_usable_home_is_a_private_temporary_one(tmp_path, monkeypatch, home):
    from dinoreg_edge.core.paths import project_cache_dir

    _no_cache_env(monkeypatch)
    if home is None:
        monkeypatch.delenv("HOME", raising=False)
    elif home == "file":  # HOME is not a folder: ~/.cache cannot be made (as on a read-only filesystem)
        (tmp_path / "home").write_text("")
        monkeypatch.setenv("HOME", str(tmp_path / "home"))
    else:
        monkeypatch.setenv("HOME", home)
    cache = project_cache_dir()
    assert cache.parent == Path(tempfile.gettempdir()) and "dinoreg-edge" in cache.name, cache
    assert cache.is_dir() and cache.stat().st_uid == os.getuid() and cache.stat().st_mode & 0o077 == 0
    assert not Path("/.cache/dinoreg-edge").exists()


def test_item19_cache_folder_order_is_kept(tmp_path, monkeypatch):
    from dinoreg_edge.core.paths import project_cache_dir

    _no_cache_env(monkeypatch)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert project_cache_dir() == tmp_path / ".cache" / "dinoreg-edge"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert project_cache_dir() == tmp_path / "xdg" / "dinoreg-edge"
    monkeypatch.setenv("DINOREG_CACHE_DIR", str(tmp_path / "mine"))
    assert project_cache_dir() == tmp_path / "mine"


def test_item19_a_figure_with_an_unwritable_home_says_nothing(tmp_path):
    home = tmp_path / "home"
    home.write_text("")  # not a folder: nothing can be made under it
    env = {k: v for k, v in os.environ.items() if k not in ("DINOREG_CACHE_DIR", "XDG_CACHE_HOME", "MPLCONFIGDIR")}
    env.update(HOME=str(home), PYTHONPATH=os.environ.get("PYTHONPATH", ""))
    script = (
        "import os\nfrom dinoreg_edge.core.plotting import headless_pyplot\nplt = headless_pyplot()\n"
        f"plt.figure(); plt.plot([0, 1]); plt.savefig({str(tmp_path / 'f.png')!r})\nprint(os.environ['MPLCONFIGDIR'])"
    )
    run = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    # matplotlib's own "building the font cache" note (after 5 s on a first run) is the one line allowed
    said = [line for line in run.stderr.splitlines() if "building the font cache" not in line]
    assert run.returncode == 0 and said == [], run.stderr
    assert Path(run.stdout.strip()).parent.parent == Path(tempfile.gettempdir()), run.stdout


# ---------------------------------------------------------------------------------------------- item 20
def _lidar(chunks: list[bytes], ticks, baudrate: int | None = None):
    from dinoreg_edge.devices.lidar import SerialLidarSource

    clock = iter(ticks)
    return SerialLidarSource(
        port_factory=port_sequence([FakePort(chunks)]),
        baudrate=baudrate,
        initial_backoff_s=0.0,
        max_reconnect_attempts=1,
        idle_timeout_s=1e9,
        clock=lambda: float(next(clock)),
        sleep=lambda s: None,
    )


def _run_out(src) -> None:
    from dinoreg_edge.devices.lidar import LidarError

    with pytest.raises(LidarError, match="did not come back"):
        for _ in src:
            pass


def test_item20_bytes_without_a_packet_warn_with_the_baud_rates_to_try(caplog):
    rng = np.random.default_rng(20)
    noise = [rng.integers(0, 256, 512, dtype=np.uint8).tobytes() for _ in range(1500)]  # 0.1 s per read: 150 s
    src = _lidar(noise, np.arange(0, 1000, 0.1), baudrate=115200)
    with caplog.at_level(logging.WARNING, logger="dinoreg_edge.devices"):
        _run_out(src)
    warned = [r for r in caplog.records if "no packet" in r.getMessage()]
    assert warned, caplog.text
    first = warned[0].getMessage()
    assert all(w in first for w in ("115200", "ld06", "230400", "unitree_l2", "4000000")), first
    assert "wrong baud rate" in first
    # once after a few seconds, then at most once a minute: 150 s of noise -> 3 warnings, not 1500
    assert len(warned) == 3, [r.getMessage() for r in warned]
    assert src.stats()["decoder_packets"] == 0


def test_item20_a_good_stream_does_not_warn(caplog):
    gen = LD06Stream(21)
    data = [gen.next()[0] for _ in range(600)]
    src = _lidar(data, np.arange(0, 1000, 0.1))
    with caplog.at_level(logging.WARNING, logger="dinoreg_edge.devices"):
        _run_out(src)
    assert not [r for r in caplog.records if "no packet" in r.getMessage()], caplog.text


# ---------------------------------------------------------------------------------------------- item 21e
def test_item21e_a_calibration_that_does_not_fit_is_refused_before_decoding(tmp_path, monkeypatch):
    import dinoreg_edge.core.image_io as image_io

    def no_decoding(*_a, **_k):
        raise AssertionError("an image was decoded before the calibration was checked")

    monkeypatch.setattr(image_io, "_decode", no_decoding)
    big = tmp_path / "big.png"
    big.write_bytes(_png_header(3000, 2000))  # 3:2, not a resize of 640x480
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    calibration = _ros_yaml(tmp_path / "cam.yaml", K, (640, 480))
    args = ["--ref-color", big, "--ref-depth", big, "--src-color", big, "--src-depth", big]
    result = _register(monkeypatch, *map(str, args), "--intrinsics", str(calibration))
    assert result.exit_code == 2, result.output
    assert result.stderr.startswith("error: ") and "big.png" in result.stderr, result.stderr
    assert "calibration is for 640x480 images but the images are 3000x2000" in result.stderr


def test_item21e_decoded_images_are_bounded_to_50_megapixels(tmp_path):
    from dinoreg_edge.core.image_io import MAX_IMAGE_PIXELS

    assert MAX_IMAGE_PIXELS == 50_000_000
    bomb = tmp_path / "huge.png"
    bomb.write_bytes(_png_header(9000, 9000))
    with pytest.raises(ImageReadError, match=r"huge.png: a 9000x9000 image \(81 megapixels\) is larger than the 50"):
        read_depth(bomb)
