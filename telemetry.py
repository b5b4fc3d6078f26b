"""No usage telemetry from the third-party runtimes the project loads (README "Privacy").

ONNX Runtime 1.32 ships an on-by-default usage-event provider: as soon as the library is loaded
(``import onnxruntime``, before any session) it writes a persistent ``deviceid`` and an SQLite
event store (``onnxruntime.db``: device id, OS, CPU model, container detection, the Python
executable's path) under ``~/.cache/Microsoft/DeveloperTools/.onnxruntime/`` for upload. Its
Python switch, ``onnxruntime.disable_telemetry_events()``, only acts after the library has loaded
(the files are written by then), so the opt-out that works is the environment variable
``ORT_DISABLE_TELEMETRY`` (``ORT_TELEMETRY_DISABLED`` in newer releases), read when the library
loads. :func:`disable_onnxruntime_telemetry` sets both before anything of the project can import
ONNX Runtime (``dinoreg_edge/__init__.py`` calls it first) and, where ONNX Runtime was already
loaded by the embedding program, also calls the runtime switch.

Opt-in: ``DINOREG_ALLOW_ORT_TELEMETRY=1`` leaves ONNX Runtime's own default alone.
"""

from __future__ import annotations

import os
import sys

OPT_IN_VARIABLE = "DINOREG_ALLOW_ORT_TELEMETRY"
ORT_OPT_OUT_VARIABLES = ("ORT_DISABLE_TELEMETRY", "ORT_TELEMETRY_DISABLED")


def telemetry_allowed() -> bool:
    """Whether the user opted in to ONNX Runtime's telemetry (``DINOREG_ALLOW_ORT_TELEMETRY=1``)."""
    return os.environ.get(OPT_IN_VARIABLE, "").strip() == "1"


def disable_onnxruntime_telemetry() -> bool:
    """Turn ONNX Runtime's usage events off for this process unless the user opted in.

    Returns:
        True when ONNX Runtime was already loaded before this call (its load-time files may then
        exist already: the embedding program imported it first); False otherwise.
    """
    if telemetry_allowed():
        return False
    for name in ORT_OPT_OUT_VARIABLES:
        os.environ.setdefault(name, "1")
    ort = sys.modules.get("onnxruntime")
    if ort is not None and hasattr(ort, "disable_telemetry_events"):
        ort.disable_telemetry_events()
        return True
    return False
