"""Error types shared by every sub-package (calib, runtime, devices, model, ...).

Every error a user can trigger with bad input derives from :class:`InputError` (a ``ValueError``),
so the command line can print one clear line and exit with code 2 instead of a traceback.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input: a file, field or value that is not what was expected."""


class GeometryError(InputError):
    """A point cloud or depth map that cannot be processed (empty, NaN, too small for the pyramid)."""


class ConfigError(InputError):
    """A configuration value that is not allowed (model preset, pyramid, quantization or CLI settings)."""
