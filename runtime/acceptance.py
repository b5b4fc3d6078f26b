"""The acceptance rule: whether a registration is trusted (``ok``) or returned as ``failed``.

Two frames of different places must come back ``failed``, never ``ok`` with a made-up pose. LGR
always finds *some* rigid motion that a few learned correspondences agree with, so an estimate is
accepted only when at least ``min_inliers`` correspondences lie within the acceptance radius under
the final pose, and then

* for two RGB-D frames (both have a depth image), by the **view rule** (:class:`ViewRule`): the
  inlier ratio, and the dense view check of :mod:`runtime.view_check` - under the pose, few pixels
  land in space the other camera saw empty, enough land on its surface, and the two images agree
  there (intensity correlation);
* otherwise (LiDAR, ready-made clouds), by the **sparse rule**: an inlier ratio of at least
  ``min_inlier_ratio``, or at least ``min_verified_ratio`` with at most ``max_free_space`` of
  either cloud's fine points in the other's free space (:func:`free_space_violation`).

``dinoreg-edge bench acceptance`` calibrates both on real pairs that overlap and real
pairs that do not (different scenes, different shelf bins, frames of one scene with no overlap,
mirrored frames), measures their false-accept and false-reject rates on held-out frames, and with
``--write-bundle`` stores the rule in the bundle's manifest (``acceptance``), where
``Registrar(acceptance="bundle")`` - the default of ``register``, ``run`` and ``demo`` - reads it
(README, "Acceptance").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from dinoreg_edge.errors import ConfigError
from dinoreg_edge.runtime.verifier import PoseEvidence, PoseVerifier
from dinoreg_edge.runtime.view_check import ViewAgreement


@dataclass(frozen=True)
class ViewRule:
    """Thresholds on the dense view check (:mod:`runtime.view_check`) for a pair of RGB-D frames.

    An estimate is accepted when its inlier ratio is at least ``min_inlier_ratio``, at most
    ``max_free_space`` of the pixels land in space the other camera saw empty, at least
    ``min_consistent`` of each view's pixels land on the other's surface, and the intensities of
    those pixels correlate by at least ``min_correlation`` (smooth) and ``min_detail_correlation``
    (band-pass detail). Fractions in [0, 1], correlations in [-1, 1].
    """

    min_inlier_ratio: float
    max_free_space: float
    min_consistent: float
    min_correlation: float
    min_detail_correlation: float

    def __post_init__(self) -> None:
        for name in ("min_inlier_ratio", "max_free_space", "min_consistent"):
            _check_range(self, name, 0.0, 1.0)
        for name in ("min_correlation", "min_detail_correlation"):
            _check_range(self, name, -1.0, 1.0)

    def rejection(self, inliers: int, correspondences: int, agreement: ViewAgreement) -> str | None:
        """Why the estimate is not accepted, or None when it is."""
        ratio = inliers / correspondences if correspondences else 0.0
        failed = (
            []
            if ratio >= self.min_inlier_ratio
            else [f"inlier ratio {ratio:.3f} ({inliers} of {correspondences}) below {self.min_inlier_ratio:g}"]
        )
        return _not_accepted(failed + self.view_failures(agreement))

    def view_rejection(self, agreement: ViewAgreement) -> str | None:
        """The dense view tests alone (no learned correspondences: a tracked pose); None when they pass."""
        return _not_accepted(self.view_failures(agreement))

    def view_failures(self, agreement: ViewAgreement) -> list[str]:
        """Each failed dense view test, said in words (empty when all pass)."""
        a = agreement
        checks = [
            (
                a.free_space <= self.max_free_space,
                f"under the pose {a.free_space:.1%} of the pixels land in space the "
                f"other camera saw empty (at most {self.max_free_space:.0%})",
            ),
            (
                a.consistent >= self.min_consistent,
                f"only {a.consistent:.1%} of the pixels land on the other view's "
                f"surface (at least {self.min_consistent:.0%})",
            ),
            (
                a.correlation >= self.min_correlation,
                f"the images disagree where the surfaces meet (intensity "
                f"correlation {a.correlation:.2f}, at least {self.min_correlation:g})",
            ),
            (
                a.detail_correlation >= self.min_detail_correlation,
                f"the image detail disagrees where the surfaces meet (detail correlation {a.detail_correlation:.2f}, "
                f"at least {self.min_detail_correlation:g})",
            ),
        ]
        return [why for passed, why in checks if not passed]


def _not_accepted(failed: list[str]) -> str | None:
    return None if not failed else "not accepted: " + "; ".join(failed) + " (the frames may not show the same place)"


def _check_range(rule: object, name: str, lo: float, hi: float) -> None:
    value = getattr(rule, name)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= float(value) <= hi:
        raise ConfigError(f"acceptance {name} must be a number in [{lo:g}, {hi:g}], got {value!r}")


# the view rule keeps a pose the verifier refused only where the correspondences' handedness log ratio
# (runtime.mirror_check) is below this: a rigid motion fits them better than a reflection does
RIGID_MATCHES_BELOW = 0.0


@dataclass(frozen=True)
class AcceptanceRule:
    """The thresholds (see the module docstring); ratios are fractions in [0, 1].

    ``view``: the rule for pairs whose frames both have a depth image (RGB-D); when it is set, such
    pairs are decided by it (after ``min_inliers``) and the sparse thresholds decide the others.
    ``verifier``: the pose verifier (:mod:`runtime.verifier`); when it is set, it decides every
    candidate pose of an RGB-D pair, and the view rule keeps only what the verifier refused where the
    learned correspondences fit a rigid motion better than a reflection (:meth:`keeps_rigid_view`; and
    it judges tracked poses).
    """

    min_inliers: int
    min_inlier_ratio: float
    min_verified_ratio: float | None = None
    max_free_space: float = 0.0
    view: ViewRule | None = None
    verifier: PoseVerifier | None = None

    def __post_init__(self) -> None:
        if isinstance(self.min_inliers, bool) or not isinstance(self.min_inliers, int) or self.min_inliers < 3:
            raise ConfigError(f"acceptance min_inliers must be an integer >= 3, got {self.min_inliers!r}")
        for name in ("min_inlier_ratio", "max_free_space"):
            _check_range(self, name, 0.0, 1.0)
        if self.min_verified_ratio is not None and not 0.0 <= self.min_verified_ratio <= self.min_inlier_ratio:
            raise ConfigError(
                f"acceptance min_verified_ratio must be in [0, min_inlier_ratio], got {self.min_verified_ratio!r}"
            )

    @classmethod
    def from_json(cls, data: Any, where: str = "acceptance") -> AcceptanceRule:
        """The rule from its :meth:`to_json` form (a bundle manifest's ``acceptance``); ConfigError
        naming ``where`` and the field for anything else."""
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: expected a mapping of thresholds, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known - {"calibration"})
        if unknown:
            raise ConfigError(f"{where}: unknown field(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        values = {k: v for k, v in data.items() if k in known}
        view = values.pop("view", None)
        verifier = values.pop("verifier", None)
        if verifier is not None:
            verifier = PoseVerifier.from_json(verifier, f"{where}.verifier")
        try:
            if view is not None:
                if not isinstance(view, dict):
                    raise ConfigError(f"field 'view': expected a mapping of thresholds, got {type(view).__name__}")
                view_known = {f.name for f in fields(ViewRule)}
                if set(view) != view_known:
                    raise ConfigError(
                        f"field 'view': expected exactly the fields {', '.join(sorted(view_known))}, "
                        f"got {', '.join(sorted(view)) or 'none'}"
                    )
                view = ViewRule(**view)
            return cls(**values, view=view, verifier=verifier)
        except TypeError as exc:  # a missing required field
            raise ConfigError(f"{where}: {exc}") from None
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None

    def to_json(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("view", "verifier")}
        out["view"] = None if self.view is None else asdict(self.view)
        if self.verifier is not None:
            out["verifier"] = self.verifier.to_json()
        return out

    def view_accepts(self, evidence: PoseEvidence, learned_pose: bool) -> bool:
        """Whether the view rule's thresholds accept a pose, read from its evidence: the learned
        estimate with its correspondences' inlier tests too, another candidate (the classical one) by
        the view tests alone, as :meth:`rejection` and a tracked pose are. False without a view rule."""
        if self.view is None:
            return False
        agreement = ViewAgreement(
            evidence.free_space, evidence.consistent, evidence.correlation, evidence.detail_correlation
        )
        if not learned_pose:
            return self.view.view_rejection(agreement) is None
        total = round(evidence.inliers / evidence.inlier_ratio) if evidence.inlier_ratio > 0 else 0
        return self.rejection(evidence.inliers, total, None, lambda: agreement) is None

    def keeps_rigid_view(self, evidence: PoseEvidence, learned_pose: bool) -> bool:
        """Whether the view rule keeps a pose the verifier refused: :meth:`view_accepts`, only where the
        learned correspondences fit a rigid motion better than a reflection (``evidence.mirror_rigid``
        below :data:`RIGID_MATCHES_BELOW`), so that a mirror-like pair never gets through this way.
        A rule of thresholds generalises to a scene neither saw better than the logistic fit, which
        learns its calibration scenes (docs/acceptance.md, *Either judge*)."""
        return evidence.mirror_rigid < RIGID_MATCHES_BELOW and self.view_accepts(evidence, learned_pose)

    def rejection(
        self,
        inliers: int,
        correspondences: int,
        free_space: Callable[[], float] | None = None,
        view: Callable[[], ViewAgreement | None] | None = None,
    ) -> str | None:
        """Why an estimate with ``inliers`` of ``correspondences`` is not accepted, or None when it is.

        ``view()`` gives the dense view agreement of the pair (None when a frame has no depth
        image); with a ``view`` rule it decides. Otherwise ``free_space()`` gives the estimate's
        sparse free-space violation; it is called only when the inlier ratio alone does not decide.
        """
        ratio = inliers / correspondences if correspondences else 0.0
        if inliers < self.min_inliers:
            return (
                f"not accepted: {inliers} inliers of {correspondences} correspondences, fewer than the "
                f"{self.min_inliers} a trusted registration has (the frames may not overlap)"
            )
        agreement = view() if self.view is not None and view is not None else None
        if agreement is not None:
            return self.view.rejection(inliers, correspondences, agreement)
        if ratio >= self.min_inlier_ratio:
            return None
        if self.min_verified_ratio is None or ratio < self.min_verified_ratio or free_space is None:
            return (
                f"not accepted: inlier ratio {ratio:.3f} ({inliers} of {correspondences}) below "
                f"{self.min_inlier_ratio:g} (the frames may not overlap)"
            )
        violation = float(free_space())
        if violation > self.max_free_space:
            return (
                f"not accepted: inlier ratio {ratio:.3f} below {self.min_inlier_ratio:g}, and under the pose "
                f"{violation:.1%} of the points land in space the other view saw empty (more than "
                f"{self.max_free_space:.0%}; the frames may not overlap)"
            )
        return None


# ---------------------------------------------------------------------------------------------
# free-space consistency


FREE_SPACE_BIN_DEG = 1.0  # angular cell of the range images (fine points are ~1.4 deg apart at 2 m)
FREE_SPACE_MARGIN_M = 0.1  # a point counts as in free space when this much in front of the surface


def _cells(points: np.ndarray, bin_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(cell key (N,) int64 of each point's (azimuth, elevation) cell seen from the origin, range (N,) metres)."""
    p = np.asarray(points, dtype=np.float64)
    r = np.linalg.norm(p, axis=1)
    az = np.floor(np.arctan2(p[:, 0], p[:, 2]) / bin_rad).astype(np.int64)
    el = np.floor(np.arctan2(p[:, 1], np.hypot(p[:, 0], p[:, 2])) / bin_rad).astype(np.int64)
    return (az + 4096) * 8192 + (el + 4096), r


def _one_way_violation(seen: np.ndarray, moved: np.ndarray, margin_m: float, bin_rad: float) -> float:
    """Fraction of ``moved`` points, among those in cells ``seen`` has points in, that lie more than
    ``margin_m`` in front of the nearest ``seen`` point of their cell."""
    keys, ranges = _cells(seen, bin_rad)
    order = np.lexsort((ranges, keys))
    keys, ranges = keys[order], ranges[order]
    first = np.r_[True, keys[1:] != keys[:-1]]
    cell_keys, surface = keys[first], ranges[first]  # nearest range per seen cell, sorted by key
    moved_keys, moved_ranges = _cells(moved, bin_rad)
    at = np.clip(np.searchsorted(cell_keys, moved_keys), 0, len(cell_keys) - 1)
    looked = cell_keys[at] == moved_keys
    if not looked.any():
        return 0.0
    return float(np.mean(moved_ranges[looked] < surface[at[looked]] - margin_m))


def free_space_violation(
    ref_points: np.ndarray,
    src_points: np.ndarray,
    T: np.ndarray,
    margin_m: float = FREE_SPACE_MARGIN_M,
    bin_deg: float = FREE_SPACE_BIN_DEG,
) -> float:
    """Fraction of moved points that land in space the other frame saw as empty, both ways (the max).

    Each cloud (N, 3) is in its own sensor frame (the sensor at the origin, as depth back-projection
    and LiDAR give it). Under a right ``T`` (4, 4, src -> ref) a src point seen from the ref sensor
    lies on or behind the surface the ref sensor saw in that direction; a point more than
    ``margin_m`` in front of it would be in free space, which a wrong alignment of two unrelated
    views produces a lot of. Directions the other sensor did not see are not counted.

    Returns:
        the larger of the two violation fractions, in [0, 1] (0 when no point lands on a seen cell).
    """
    from dinoreg_edge.core.transforms import invert_transform, transform_points

    bin_rad = np.radians(bin_deg)
    return max(
        _one_way_violation(ref_points, transform_points(T, src_points), margin_m, bin_rad),
        _one_way_violation(src_points, transform_points(invert_transform(T), ref_points), margin_m, bin_rad),
    )
