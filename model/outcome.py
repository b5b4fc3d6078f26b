"""A PyTorch model's forward output as the outcome the metrics read (benchmarks and training validation)."""

from __future__ import annotations

from typing import Any

import numpy as np

from dinoreg_edge.core import metrics as M


def model_outcome(out: Any, ref: Any, src: Any, T_gt: np.ndarray) -> dict[str, Any]:
    """A PyTorch model's forward output -> ``{T (4, 4), corr, PIR, status, reason}`` for the metrics.

    ``out``: a :class:`~dinoreg_edge.model.dinoreg.DINORegOutput`; ``ref`` / ``src``: the prepared
    :class:`~dinoreg_edge.model.inputs.ModelFrame` s (their geometry gives the PIR ground truth).
    """
    ok = out.registration is not None and bool(out.registration.success)
    T = out.transform if ok else np.eye(4)
    corr = None if out.correspondences is None else (out.correspondences.ref_points, out.correspondences.src_points)
    sp = np.stack([np.asarray(out.ref_node_corr), np.asarray(out.src_node_corr)], axis=1)
    pir = M.patch_inlier_ratio_from_geometry(ref.geometry, src.geometry, sp, T_gt) if len(sp) else None
    reason = "" if ok else (out.registration.message if out.registration is not None else "no registration")
    return {
        "T": np.asarray(T, np.float64),
        "corr": corr,
        "PIR": pir,
        "status": "ok" if ok else "failed",
        "reason": reason,
    }
