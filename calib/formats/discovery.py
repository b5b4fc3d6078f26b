"""Which calibration file a recording folder carries (replay sources and the pairs builder)."""

from __future__ import annotations

from pathlib import Path

# Calibration files a recording folder may carry, most informative first: a YAML keeps image size
# and distortion (what the recorder writes next to camera-intrinsics.txt), the 3DMatch text only K.
CALIBRATION_NAMES = ("calibration.yaml", "calibration.yml", "camera.yaml", "camera_info.yaml", "camera-intrinsics.txt")


def find_calibration(folder: Path) -> Path | None:
    """The first of :data:`CALIBRATION_NAMES` present in ``folder``, or None."""
    for name in CALIBRATION_NAMES:
        if (Path(folder) / name).is_file():
            return Path(folder) / name
    return None
