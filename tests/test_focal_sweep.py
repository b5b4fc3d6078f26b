"""`bench focal-sweep`: the focal scale at which a scan's depth and poses agree.

Closed form on the rendered living room (exact intrinsics and poses): the ground truth's free space
is lowest at the published focal length, and grows when it is scaled either way. Bad scales, limits
and empty bins are one clear error.
"""

from __future__ import annotations

import pytest
from realdata import DATA, require, scan_pairs_file

from dinoreg_edge.errors import InputError

ICL = DATA / "icl-livingroom-kt2"


def _icl_pairs(tmp_path, frames=((240, 284), (252, 288), (256, 284))):
    return scan_pairs_file(require(ICL), frames, tmp_path / "icl.json", "icl")


def test_the_rendered_room_agrees_with_its_published_focal_length(tmp_path) -> None:
    from dinoreg_edge.bench.focal_sweep import focal_sweep

    result = focal_sweep(_icl_pairs(tmp_path), scales=(0.94, 1.0, 1.06))
    assert result["best_scale"] == {"3DMatch": 1.0}
    median = {r["scale"]: r["free_space_median"] for r in result["summary"]}
    assert median[1.0] < 0.01 and median[0.94] > 3 * median[1.0] and median[1.06] > 3 * median[1.0]


def test_bad_scales_limits_and_bins_are_named(tmp_path) -> None:
    from dinoreg_edge.bench.focal_sweep import focal_sweep

    path = _icl_pairs(tmp_path, frames=((240, 284),))
    with pytest.raises(InputError, match="--scale: expected focal scales in \\[0.5, 2\\], got \\[0.0\\]"):
        focal_sweep(path, scales=(0.0,))
    with pytest.raises(InputError, match="--limit: expected at least 1 pair per bin, got 0"):
        focal_sweep(path, limit=0)
    with pytest.raises(InputError, match="no pair in the bins 3DLoMatch"):
        focal_sweep(path, bins=("3DLoMatch",))
