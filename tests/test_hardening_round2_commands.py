"""M14 hardening, second round: the commands' own options and outputs (items 6, 7, 11, 12, 15, 16, 18).

Contract (README "Exit codes"): bad input -> one ``error: ...`` line on stderr, exit 2, nothing
written; Ctrl-C -> one line, exit 130; never a traceback.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from realdata import REDKITCHEN, require
from typer.testing import CliRunner

from dinoreg_edge.cli import app
from dinoreg_edge.data.locations import MODELS_DIR
from dinoreg_edge.errors import InputError


def _invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _register_args(redkitchen: Path, intrinsics: Path | None = None) -> list[str]:
    frames = [redkitchen / f"frame-{i:06d}" for i in (0, 20)]
    return [
        "register",
        "--bundle",
        str(MODELS_DIR / "default-int8"),
        "--ref-color",
        f"{frames[0]}.color.jpg",
        "--ref-depth",
        f"{frames[0]}.depth.png",
        "--src-color",
        f"{frames[1]}.color.jpg",
        "--src-depth",
        f"{frames[1]}.depth.png",
        "--intrinsics",
        str(intrinsics or redkitchen / "camera-intrinsics.txt"),
    ]


def _one_error_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert "Traceback" not in stderr
    return lines[0]


# ---------------------------------------------------------------- items 6, 7: read-only outputs
# Root writes anywhere, so as root the command runs without the two capabilities that let it ignore
# file modes (dropped from its bounding set before exec): it then meets 0o555 / 0o444 like any user.
CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH, PR_CAPBSET_DROP = 1, 2, 24


def _obey_file_modes() -> None:
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH):
        if libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")


def _run_obeying_file_modes(code: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``python -c code`` in a process that file modes bind (as root: without CAP_DAC_OVERRIDE)."""
    pre = _obey_file_modes if os.geteuid() == 0 else None
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, preexec_fn=pre)


@pytest.fixture
def readonly(tmp_path: Path) -> Iterator[tuple[Path, Path]]:
    """(a read-only folder, a read-only file in a writable folder)."""
    folder, file = tmp_path / "ro", tmp_path / "readonly.json"
    folder.mkdir()
    file.write_text("{}")
    folder.chmod(0o555)
    file.chmod(0o444)
    yield folder, file
    folder.chmod(0o755)


def _cli_with(patch: str, args: list[str]) -> str:
    """Python code that applies ``patch`` (statements) and then runs the console command with ``args``."""
    return f"import sys\n{patch}\nsys.argv = ['dinoreg-edge', *{args!r}]\nfrom dinoreg_edge.cli import main\nmain()\n"


@pytest.mark.parametrize("which", ["folder", "file"])
def test_item6_pairs_out_not_writable_is_refused_before_any_pair(readonly, which: str) -> None:
    scan = require(REDKITCHEN)
    out = readonly[0] / "pairs.json" if which == "folder" else readonly[1]
    # build_pairs exiting proves the refusal comes before any pair is computed
    patch = (
        "import dinoreg_edge.data.pair_builder as pb\n"
        "def _boom(*a, **k): raise SystemExit('pairs were computed before --out was checked')\n"
        "pb.build_pairs = _boom"
    )
    args = ["pairs", str(scan), "--out", str(out), "--frames", "0:40", "--every", "20"]
    proc = _run_obeying_file_modes(_cli_with(patch, args))
    assert proc.returncode == 2, proc.stderr
    line = _one_error_line(proc.stderr)
    assert "--out" in line and str(out) in line and "not writable" in line
    assert out.read_text() == "{}" if which == "file" else not out.exists()


def test_item7_demo_figure_in_a_readonly_folder_is_refused_before_any_pair(readonly) -> None:
    figure = readonly[0] / "demo.png"
    patch = (
        "import dinoreg_edge.app.demo as demo\n"
        "def _boom(*a, **k): raise SystemExit('pairs were rendered before --figure was checked')\n"
        "demo.synthetic_pairs = _boom"
    )
    proc = _run_obeying_file_modes(_cli_with(patch, ["demo", "--count", "1", "--figure", str(figure)]))
    assert proc.returncode == 2, proc.stderr
    line = _one_error_line(proc.stderr)
    assert "--figure" in line and str(figure) in line and "not writable" in line
    assert not figure.exists()


# ---------------------------------------------------------------- item 11: threads bounded by the CPUs
def _cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def test_item11_settings_bound_threads_by_the_cpu_count() -> None:
    from dinoreg_edge.runtime.settings import RegistrationSettings

    with pytest.warns(UserWarning, match=rf"threads 100000 is more than the {_cpus()} CPU"):
        settings = RegistrationSettings(threads=100000)
    assert settings.threads == _cpus()
    assert RegistrationSettings(threads=1).threads == 1


def test_item11_every_command_gets_the_bound() -> None:
    """--threads is the shared option (cli/options.py): every command's value is bounded the same way."""
    import typer

    from dinoreg_edge.cli.options import Threads, ThreadsFromDeploy

    for option in (Threads, ThreadsFromDeploy):
        info = next(m for m in option.__metadata__ if isinstance(m, typer.models.OptionInfo))
        with pytest.warns(UserWarning, match="--threads 100000 is more than"):
            assert info.callback(100000) == _cpus()
        assert info.callback(1) == 1


def test_item11_register_with_huge_threads_warns_once_and_runs(redkitchen: Path) -> None:
    """It used to start 100000 threads (past 120 s, 2 GB); now one warning line and the CPU count."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "dinoreg_edge.cli", *_register_args(redkitchen), "--threads", "100000"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode in (0, 1), proc.stderr
    warnings = [line for line in proc.stderr.splitlines() if line.startswith("warning: ")]
    assert len(warnings) == 1 and "--threads 100000" in warnings[0] and f"using {_cpus()}" in warnings[0]
    assert "Traceback" not in proc.stderr
    assert time.perf_counter() - t0 < 60


# ---------------------------------------------------------------- item 12: focal length bounds
def test_item12_tiny_focal_length_is_a_refused_calibration(redkitchen: Path, tmp_path: Path) -> None:
    K = tmp_path / "camera-intrinsics.txt"
    K.write_text("1e-9 0 320\n0 1e-9 240\n0 0 1\n")
    result = _invoke(*_register_args(redkitchen, K))
    assert result.exit_code == 2, result.output
    line = _one_error_line(result.stderr)
    assert "fx=1e-09" in line and "expected" in line


@pytest.mark.parametrize("fx", [1e-9, 0.9, 1e300])
def test_item12_check_intrinsics_names_an_implausible_focal_length(fx: float) -> None:
    from dinoreg_edge.core.depth import MAX_FOCAL_PX, MIN_FOCAL_PX, check_intrinsics

    K = np.array([[fx, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    with pytest.raises(InputError) as info:
        check_intrinsics(K, "K")
    assert f"K: focal lengths fx={fx!r}, fy=585.0" in str(info.value)
    assert f"[{MIN_FOCAL_PX:g}, {MAX_FOCAL_PX:g}] pixels" in str(info.value)
    check_intrinsics(np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]]))


def test_item12_camera_refuses_a_focal_length_too_small_for_its_image() -> None:
    """A K normalised by the image size (fx ~ 1) is not a pixel K: Camera names the image-relative bound."""
    from dinoreg_edge.calib.camera import CalibrationError, Camera

    with pytest.raises(CalibrationError, match=r"K: focal lengths fx=1.2, fy=1.2 .*640x480.*at least"):
        Camera(np.array([[1.2, 0, 320], [0, 1.2, 240], [0, 0, 1]]), (640, 480))
    with pytest.raises(CalibrationError, match=r"K: focal lengths fx=1e-09"):
        Camera(np.array([[1e-9, 0, 320], [0, 1e-9, 240], [0, 0, 1]]), (640, 480))
    assert Camera(np.array([[40.0, 0, 320], [0, 40.0, 240], [0, 0, 1]]), (640, 480)).fx == 40.0  # ~165 deg


# ---------------------------------------------------------------- item 15: bounded export overrides
@pytest.mark.parametrize(
    "override, words",
    [
        ("sinkhorn=1e9", ["sinkhorn", "1e9", "1..1000"]),
        ("angle_k=100000", ["angle_k", "1..32"]),
        ("voxel=1e-9", ["voxel", "0.005..5"]),
        ("voxel=1e9", ["voxel", "0.005..5"]),
        ("kernel=100000", ["kernel", "1..64"]),
    ],
)
def test_item15_export_override_out_of_range_is_refused_up_front(tmp_path: Path, override: str, words) -> None:
    out = tmp_path / "bundle"
    t0 = time.perf_counter()
    result = _invoke("export", "--random-init", "--preset", "tiny", "--out", out, "--override", override)
    assert result.exit_code == 2, result.output
    line = _one_error_line(result.stderr)
    for word in words:
        assert word in line, (word, line)
    assert not out.exists() and time.perf_counter() - t0 < 30


def test_item15_parse_overrides_checks_the_ranges() -> None:
    from dinoreg_edge.model.overrides import OVERRIDE_RANGES, parse_overrides

    assert sorted(OVERRIDE_RANGES) == sorted(["angle_k", "sinkhorn", "voxel", "kernel"])
    assert parse_overrides("sinkhorn=1000,angle_k=32,voxel=0.005,kernel=64")
    with pytest.raises(InputError, match=r"override sinkhorn='1001': expected a positive integer in 1..1000"):
        parse_overrides("sinkhorn=1001")


# ---------------------------------------------------------------- item 16: train counts
@pytest.mark.parametrize(
    "option, value",
    [
        ("--steps", "-1"),
        ("--steps", "0"),
        ("--checkpoint-every", "0"),
        ("--decay-steps", "0"),
        ("--val-count", "0"),
        ("--views", "0"),
    ],
)
def test_item16_train_refuses_a_non_positive_count_before_writing(tmp_path: Path, option: str, value: str) -> None:
    out = tmp_path / "run"
    result = _invoke("train", "--synthetic", "1", "--out", out, option, value)
    assert result.exit_code == 2, result.output
    line = _one_error_line(result.stderr)
    assert (option in line or option.lstrip("-").replace("-", "_") in line) and value in line and ">= 1" in line
    assert "checkpoints" not in result.output
    assert not out.exists()


def test_item16_train_config_checks_its_counts() -> None:
    from dinoreg_edge.model.trainer import TrainConfig

    with pytest.raises(InputError, match=r"steps: expected an integer >= 1, got -1"):
        TrainConfig(steps=-1)
    with pytest.raises(InputError, match=r"validate_every: expected an integer >= 0"):
        TrainConfig(validate_every=-5)
    assert TrainConfig(steps=1, validate_every=0).steps == 1


# ---------------------------------------------------------------- item 18: Ctrl-C while the command loads
def test_item18_ctrl_c_while_the_command_modules_import_is_one_line_and_130() -> None:
    """A KeyboardInterrupt raised by the import of a command module (no timing involved)."""
    patch = (
        "import importlib.abc\n"
        "class _Interrupt(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'dinoreg_edge.cli.register': raise KeyboardInterrupt\n"
        "sys.meta_path.insert(0, _Interrupt())"
    )
    for entry in (
        "from dinoreg_edge.cli import main\nmain()\n",
        "import runpy\nrunpy.run_module('dinoreg_edge.cli', run_name='__main__')\n",
    ):
        code = _cli_with(patch, ["register", "--help"]).replace("from dinoreg_edge.cli import main\nmain()\n", entry)
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 130, (entry, proc.returncode, proc.stderr)
        assert _one_error_line(proc.stderr).startswith("error: interrupted")


def test_item18_ctrl_c_inside_a_command_is_one_line_and_130(monkeypatch, redkitchen: Path) -> None:
    import dinoreg_edge.data.pairs as pairs

    def interrupted(*_a, **_k):
        raise KeyboardInterrupt

    monkeypatch.setattr(pairs, "read_rgbd", interrupted)
    result = _invoke(*_register_args(redkitchen))
    assert result.exit_code == 130
    assert _one_error_line(result.stderr).startswith("error: interrupted")


@pytest.mark.parametrize("command", ["register", "run"])
def test_item18_sigint_early_in_register_or_run_is_one_line_and_130(
    command: str, redkitchen: Path, tmp_path: Path
) -> None:
    """A real SIGINT while the console command is still importing (typer, the command modules)."""
    args = _register_args(redkitchen) if command == "register" else ["run", str(tmp_path / "deploy.yaml")]
    signal_when_typer_loads = (
        "import importlib.abc\n"
        "class _Announce(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'typer': print('importing typer', flush=True)\n"
        "sys.meta_path.insert(0, _Announce())"
    )
    code = _cli_with(signal_when_typer_loads, args).replace(
        "from dinoreg_edge.cli import main\nmain()\n",
        "import runpy\nrunpy.run_module('dinoreg_edge.cli', run_name='__main__', alter_sys=True)\n",
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        # a suite started in the background of a non-interactive shell ignores SIGINT, and the child would
        # inherit that: give it the default disposition a terminal's command has
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    assert proc.stdout.readline().strip() == "importing typer"
    proc.send_signal(signal.SIGINT)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (proc.returncode, err)
    assert _one_error_line(err).startswith("error: interrupted")
