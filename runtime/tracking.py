"""Tracking by motion: verify and refine a predicted pose with ICP before running the model.

A camera streaming at 10-30 frames a second moves a few centimetres and degrees between frames, so
the pose of a new frame against its keyframe is predicted well by the stream's recent motion
(:class:`runtime.stream.StreamRegistrar`). This module checks such a prediction: dense
point-to-plane ICP (:func:`runtime.icp.point_to_plane_icp`, the refinement's own ICP and clouds)
from the predicted pose, coarse to fine, then three tests that a wrong start would fail:

* *overlap*: at least ``min_fitness`` of the new frame's points have a keyframe point within
  ``fitness_radius_m`` under the ICP pose (a frame of another place, or one that moved out of view,
  has few);
* *small correction*: ICP moved the prediction by at most ``max_correction_deg`` / ``max_correction_m``
  (a bigger jump means the prediction was not in ICP's basin and it slid somewhere);
* *the views agree*: the dense view check (:mod:`runtime.view_check`) passes the bundle's calibrated
  view thresholds (free space, shared surface, intensity correlation), when both frames have a view
  and the bundle has a view rule.

A prediction that passes costs one ICP (tens of milliseconds) instead of the model's per-frame and
per-pair stages; one that fails falls back to the full learned registration, so a lost track or a
jump to another place is handled as before.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from dinoreg_edge.core.transforms import relative_rotation_error_deg
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.acceptance import ViewRule
from dinoreg_edge.runtime.icp import IcpSettings, IcpTarget, cap_points, coarse_to_fine_icp, nearest_partners
from dinoreg_edge.runtime.view_check import DepthView, ViewAgreement, view_agreement


@dataclass(frozen=True)
class TrackingSettings:
    """How a predicted pose is refined and verified.

    Attributes:
        distances_m: ICP pairing distance of each round, metres, coarse to fine.
        iterations: max ICP iterations per round.
        fitness_radius_m: a src point overlaps the keyframe when one of its points is this close, m.
        min_fitness: least overlap (share of the src points, in [0, 1]) to trust the pose.
        max_correction_deg, max_correction_m: most ICP may move the prediction.
        max_source_points: cap on the src cloud (a seeded random subset).
        min_step: an ICP round stops once a step is below this (radians and metres: 0.006 deg, 0.1 mm).
        view: the dense view check's thresholds (``ViewRule.view_rejection``: no inlier ratio), or None.
    """

    distances_m: tuple[float, ...]
    iterations: int = 20
    fitness_radius_m: float = 0.05
    min_fitness: float = 0.6
    max_correction_deg: float = 10.0
    max_correction_m: float = 0.15
    max_source_points: int = 3000
    view: ViewRule | None = None
    min_step: float = 1e-4

    def __post_init__(self) -> None:
        if not self.distances_m or not all(np.isfinite(d) and d > 0 for d in self.distances_m):
            raise InputError(f"tracking distances: expected positive distances in metres, got {self.distances_m!r}")
        if not 0.0 < self.min_fitness <= 1.0:
            raise InputError(f"tracking min_fitness: expected a share in (0, 1], got {self.min_fitness!r}")

    @classmethod
    def for_model(cls, icp: IcpSettings, view: ViewRule | None) -> TrackingSettings:
        """The refinement's ICP rounds without its widest one (a prediction is closer than LGR's
        estimate), overlap measured at the positive radius (the second round's distance)."""
        rounds = icp.distances_m[1:] if len(icp.distances_m) > 1 else icp.distances_m
        return cls(
            distances_m=tuple(rounds),
            fitness_radius_m=float(rounds[0]),
            max_source_points=icp.max_source_points,
            view=view,
        )


@dataclass(frozen=True)
class TrackOutcome:
    """What the tracker did with one prediction.

    Attributes:
        T: (4, 4) the ICP pose (src -> keyframe), trusted or not.
        accepted: whether it passed every test.
        reason: why not ('' when accepted).
        fitness: overlap share at ``fitness_radius_m`` under ``T``; paired: that many src points.
        rmse: RMSE of those pairs, metres.
        correction_deg, correction_m: how far ICP moved the prediction.
        agreement: the dense view check under ``T`` (None when it did not run).
        ms: wall time, milliseconds.
    """

    T: np.ndarray
    accepted: bool
    reason: str
    fitness: float
    paired: int
    rmse: float
    correction_deg: float
    correction_m: float
    agreement: ViewAgreement | None
    ms: float

    def to_json(self) -> dict[str, Any]:
        return {
            "method": "tracked",
            "accepted": bool(self.accepted),
            "reason": self.reason,
            "fitness": round(self.fitness, 4),
            "paired": int(self.paired),
            "inlier_rmse_m": round(self.rmse, 5),
            "correction_deg": round(self.correction_deg, 3),
            "correction_m": round(self.correction_m, 4),
            "view": None if self.agreement is None else self.agreement.to_json(),
            "ms": round(self.ms, 3),
        }


def track_with_icp(
    target: IcpTarget,
    src_cloud: np.ndarray,
    T_prior: np.ndarray,
    settings: TrackingSettings,
    ref_view: DepthView | None = None,
    src_view: DepthView | None = None,
    threads: int = 2,
) -> TrackOutcome:
    """Refine the predicted pose ``T_prior`` (4, 4, src -> ref) by ICP of ``src_cloud`` (N, 3) metres
    onto ``target`` and verify it (module docstring)."""
    t0 = time.perf_counter()
    src = cap_points(np.asarray(src_cloud, dtype=np.float64), settings.max_source_points)
    if src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise InputError(f"tracking src_cloud: expected an (N >= 3, 3) array of points, got shape {src.shape}")
    T_prior = np.asarray(T_prior, dtype=np.float64)
    T, _, _ = coarse_to_fine_icp(target, src, T_prior, settings, threads)
    fit = nearest_partners(target.tree, src @ T[:3, :3].T + T[:3, 3], settings.fitness_radius_m, threads)
    correction_deg = relative_rotation_error_deg(T[:3, :3], T_prior[:3, :3])
    correction_m = float(np.linalg.norm(T[:3, 3] - T_prior[:3, 3]))
    agreement = None
    reason = ""
    if not np.isfinite(T).all():
        reason = "ICP diverged (non-finite pose)"
    elif fit.fitness < settings.min_fitness:
        reason = (
            f"only {fit.fitness:.0%} of the frame overlaps the keyframe under the tracked pose "
            f"(at least {settings.min_fitness:.0%})"
        )
    elif correction_deg > settings.max_correction_deg or correction_m > settings.max_correction_m:
        reason = (
            f"ICP moved the predicted pose by {correction_deg:.1f} deg / {correction_m:.3f} m (at most "
            f"{settings.max_correction_deg:g} deg / {settings.max_correction_m:g} m)"
        )
    elif settings.view is not None and ref_view is not None and src_view is not None:
        agreement = view_agreement(ref_view, src_view, T)
        reason = settings.view.view_rejection(agreement) or ""
    return TrackOutcome(
        T=T,
        accepted=reason == "",
        reason=reason,
        fitness=float(fit.fitness),
        paired=len(fit.src_index),
        rmse=float(fit.rmse),
        correction_deg=correction_deg,
        correction_m=correction_m,
        agreement=agreement,
        ms=(time.perf_counter() - t0) * 1e3,
    )
