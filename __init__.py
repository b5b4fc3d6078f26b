"""dinoreg-edge: embedded edge deployment package for DINOReg point-cloud registration.

The public API (imported lazily, so ``import dinoreg_edge`` stays light and loads no ONNX Runtime
until a name is used)::

    from dinoreg_edge import Registrar, load_calibration

    camera = load_calibration("camera-intrinsics.txt")
    result = Registrar("models/default-int8").register_rgbd(ref_color, ref_depth, src_color, src_depth, camera.K)
    result.T          # (4, 4) src -> ref; result.status is "ok" or "failed"

Sub-packages, lowest layer first (README "Architecture"): ``core``, ``calib``, ``data``, ``devices``,
``runtime``, ``model``, ``export``, ``quantize``, ``app``, ``bench``, ``cli``.
"""

from __future__ import annotations

import importlib
from typing import Any

from dinoreg_edge.telemetry import disable_onnxruntime_telemetry

# First, before any sub-package can load ONNX Runtime: it records usage events at load time.
disable_onnxruntime_telemetry()

from dinoreg_edge.errors import InputError  # noqa: E402
from dinoreg_edge.version import __version__  # noqa: E402

# public name -> module that defines it
_EXPORTS = {
    "Registrar": "dinoreg_edge.runtime.pipeline",
    "RegistrationSettings": "dinoreg_edge.runtime.settings",
    "RegistrationResult": "dinoreg_edge.runtime.result",
    "RgbdInput": "dinoreg_edge.runtime.frames",
    "CloudInput": "dinoreg_edge.runtime.frames",
    "LidarInput": "dinoreg_edge.runtime.frames",
    "StreamRegistrar": "dinoreg_edge.runtime.stream",
    "KeyframePolicy": "dinoreg_edge.runtime.stream",
    "Bundle": "dinoreg_edge.runtime.bundle",
    "Frame": "dinoreg_edge.devices.base",
    "FrameSource": "dinoreg_edge.devices.base",
    "load_calibration": "dinoreg_edge.calib.formats",
}

__all__ = ["InputError", "__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'dinoreg_edge' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # resolved once
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
