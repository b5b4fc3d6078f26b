"""The package's public API: the names README and docs/design.md promise, importable from ``dinoreg_edge``."""

from __future__ import annotations

import subprocess
import sys

import pytest

import dinoreg_edge


def test_public_names_resolve_to_their_implementations() -> None:
    from dinoreg_edge.calib.formats import load_calibration
    from dinoreg_edge.devices.base import Frame, FrameSource
    from dinoreg_edge.runtime.bundle import Bundle
    from dinoreg_edge.runtime.frames import CloudInput, LidarInput, RgbdInput
    from dinoreg_edge.runtime.pipeline import Registrar
    from dinoreg_edge.runtime.result import RegistrationResult
    from dinoreg_edge.runtime.settings import RegistrationSettings
    from dinoreg_edge.runtime.stream import KeyframePolicy, StreamRegistrar

    assert dinoreg_edge.Registrar is Registrar and dinoreg_edge.RegistrationSettings is RegistrationSettings
    assert dinoreg_edge.StreamRegistrar is StreamRegistrar and dinoreg_edge.KeyframePolicy is KeyframePolicy
    assert (dinoreg_edge.RgbdInput, dinoreg_edge.CloudInput, dinoreg_edge.LidarInput) == (
        RgbdInput,
        CloudInput,
        LidarInput,
    )
    assert dinoreg_edge.RegistrationResult is RegistrationResult
    assert dinoreg_edge.Bundle is Bundle
    assert dinoreg_edge.Frame is Frame and dinoreg_edge.FrameSource is FrameSource
    assert dinoreg_edge.load_calibration is load_calibration
    assert set(dinoreg_edge.__all__) <= set(dir(dinoreg_edge))


def test_unknown_name_is_an_attribute_error() -> None:
    with pytest.raises(AttributeError, match="no attribute 'Registrator'"):
        dinoreg_edge.Registrator  # noqa: B018


def test_import_is_light() -> None:
    """``import dinoreg_edge`` loads neither ONNX Runtime nor the runtime until a public name is used."""
    probe = (
        "import sys, dinoreg_edge\n"
        "assert 'onnxruntime' not in sys.modules and 'dinoreg_edge.runtime.pipeline' not in sys.modules\n"
        "dinoreg_edge.Registrar\n"
        "assert 'dinoreg_edge.runtime.pipeline' in sys.modules\n"
    )
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
