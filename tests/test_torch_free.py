"""core/, calib/, data/, devices/ and runtime/ must import without torch (an edge box installs no PyTorch)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROBE = r"""
import builtins, importlib, pkgutil, sys
real_import = builtins.__import__
def guarded(name, *args, **kwargs):
    if name == "torch" or name.startswith("torch."):
        raise ImportError("torch is blocked in this test")
    return real_import(name, *args, **kwargs)
builtins.__import__ = guarded
import dinoreg_edge
names = []
for pkg in ("core", "calib", "data", "devices", "runtime"):
    mod = importlib.import_module(f"dinoreg_edge.{pkg}")
    names.append(mod.__name__)
    for info in pkgutil.walk_packages(mod.__path__, prefix=mod.__name__ + "."):
        importlib.import_module(info.name)
        names.append(info.name)
assert "torch" not in sys.modules, "torch got imported"
print(len(names))
"""


def test_edge_packages_import_without_torch():
    proc = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    # every .py file is one module (an __init__.py is its package)
    expected = sum(len(list((ROOT / pkg).rglob("*.py"))) for pkg in ("core", "calib", "data", "devices", "runtime"))
    assert int(proc.stdout.strip()) == expected


def test_command_line_loads_without_onnx_or_torch():
    # the edge install has neither: `dinoreg-edge --help` / `demo` must not need them at import time
    probe = PROBE.replace(
        'name == "torch" or name.startswith("torch.")', 'name.split(".")[0] in ("torch", "onnx")'
    ).split("import dinoreg_edge")[0]
    probe += (
        "import sys\nimport dinoreg_edge.cli\n"
        "assert not {'torch', 'onnx'} & set(sys.modules), sorted({'torch', 'onnx'} & set(sys.modules))\n"
    )
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
