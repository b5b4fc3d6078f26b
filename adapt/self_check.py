"""The self-check (step 4): the base and the adapted bundle on the recording's held-back tail.

Both register the tail's pairs (frames the fine-tuning never saw) with the runtime's defaults but
the classical second opinion off, so the comparison is between the two models; right and fine are
judged against the estimated poses. The adapted bundle is *better* when it registers more pairs, or
as many and more of them finely, or, both counts equal, with a higher mean inlier ratio of its
correspondences (IR: the share within 10 cm under the pose) - and returns no more wrong poses
``ok``. The inlier ratio decides a tail that both register in full (a slow, high-overlap tail): it
measures the features themselves, where a median pose error after ICP barely moves. Right is the
registration recall's RMSE < 0.2 m (:data:`core.metrics.RR_DEFINITION`); fine: RRE < 2 deg and RTE < 0.05 m.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.core import metrics as M
from dinoreg_edge.errors import GeometryError


def registered_rates(
    bundle: Path, pairs: list[Any], threads: int, progress: Callable[[int, int], None] | None = None
) -> dict[str, Any]:
    """RR, fine RR (%), wrong answers returned ``ok`` and the median RRE / RTE of ``bundle`` on
    ``pairs`` (:class:`data.pairs.PairSpec`, their ``T`` the estimated poses), per bin and in all."""
    from dinoreg_edge.data.pairs import read_pair
    from dinoreg_edge.runtime.pipeline import Registrar

    registrar = Registrar(bundle, threads=threads, fallback="off")
    rows = []
    for n, spec in enumerate(pairs, 1):
        pair = read_pair(spec)
        cloud = M.rmse_source_cloud(pair.src_depth, pair.K)
        try:
            ref, src = registrar.prepare_rgbd_pair(
                pair.ref_color, pair.ref_depth, pair.src_color, pair.src_depth, pair.K
            )
            result = registrar.register(ref, src)
            T, status, corr = result.T, result.status, (result.ref_points, result.src_points)
        except GeometryError as exc:
            T, status, corr = np.eye(4), f"failed: {exc}", None
        rows.append(
            M.pair_metrics(
                T, spec.T, cloud, corr, name=spec.name, bin=spec.bin, status="ok" if status == "ok" else "failed"
            )
        )
        if progress is not None:
            progress(n, len(pairs))
    return {"all": _rates(rows), **{b: _rates([r for r in rows if r.bin == b]) for b in sorted({r.bin for r in rows})}}


def _rates(rows: list[Any]) -> dict[str, Any]:
    answered = [r for r in rows if r.status == "ok"]
    ratios = [r.IR for r in rows if r.IR is not None]  # a pair that failed before matching has none
    return {
        "pairs": len(rows),
        "RR": round(100.0 * sum(r.RR for r in rows) / max(1, len(rows)), 1),
        "fine_RR": round(100.0 * sum(r.passed for r in rows) / max(1, len(rows)), 1),
        "ok_wrong": sum(not r.RR for r in answered),
        "IR": None if not ratios else round(100.0 * float(np.mean(ratios)), 2),
        "RRE_median_deg": None if not rows else round(float(np.median([r.RRE for r in rows])), 2),
        "RTE_median_m": None if not rows else round(float(np.median([r.RTE for r in rows])), 3),
    }


def is_better(adapted: dict[str, Any], base: dict[str, Any]) -> bool:
    """Whether ``adapted`` beats ``base`` (:func:`registered_rates`' ``all``; the module docstring)."""
    a = (adapted["RR"], adapted["fine_RR"], adapted.get("IR") or 0.0)
    b = (base["RR"], base["fine_RR"], base.get("IR") or 0.0)
    return adapted["ok_wrong"] <= base["ok_wrong"] and a > b


def self_check(
    base: Path,
    adapted: Path,
    pairs: list[Any],
    threads: int,
    progress: Callable[[str, int, int], None] | None = None,
    pose_source: str = "the estimated poses (pose graph)",
) -> dict[str, Any]:
    """Both bundles on the held-back pairs; ``better`` says whether the adapted one wins.

    ``pose_source``: what the pairs' poses are (the report's ``judged_against``)."""
    report = {}
    for name, bundle in (("base", base), ("adapted", adapted)):
        report[name] = registered_rates(
            bundle, pairs, threads, None if progress is None else (lambda d, n, name=name: progress(name, d, n))
        )
    report["better"] = is_better(report["adapted"]["all"], report["base"]["all"])
    report["judged_against"] = f"{pose_source} of the held-back tail, classical fallback off"
    return report
