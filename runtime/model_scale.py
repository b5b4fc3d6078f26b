"""The model scale: the unit of length the network sees, chosen per pair from the depth.

The network's grids are fixed in its own units (the default model: 3 cm input voxel, 24 cm
superpoints). A room-scale RGB-D frame holds far more superpoints than a close-range one (a
redkitchen frame about 200, a TUM desk frame about 75, a shelf scan about 15 at the same voxel),
and the transformer's cost grows with the square of that count. With a model scale ``s`` the
network sees the cloud in units of ``s`` metres: every length it sees is divided by ``s``, so the
same grids hold about ``1 / s^2`` of the points and superpoints. Rotations are unchanged by the
scaling and translations are multiplied back by ``s``; ICP, the acceptance rule and every result
stay in metres.

``auto`` picks, per pair, the coarsest step of :data:`SCALE_STEPS` at which both frames keep at
least ``min_superpoints`` superpoints, counted exactly on the frames' dense clouds (the pyramid's
grids nest the dense grid, so the count of occupied superpoint voxels is the pyramid's superpoint
count). Close-range frames stay at 1; room-scale ones get coarser. The steps are multiples of 1/2
so that the model's input grid (the model voxel times ``s``) stays a whole multiple of the ICP's
dense grid (half the model voxel) and is built from it.

**A second opinion at scale 1.** A coarse scale sees fewer, coarser points, so its estimate is
only as good as the geometry confirms. ``auto`` registers a pair again at scale 1, the unit the
network was trained in, when ICP does not verify the coarse estimate (the learned correspondences
lose their support under the ICP pose, or ICP moves too far from it: :mod:`runtime.icp`) or when
the coarse result is not trusted (the pose verifier, :mod:`runtime.verifier`, or the acceptance rule
refuses it, or a step failed): the scale-1 result is the one returned (:meth:`ModelScaleRule.second_opinion_scale`); a pair ICP verifies and the verifier trusts pays
nothing (how often it happens: docs/accuracy.md).
Without ICP (``refine='off'``) nothing can verify a coarse estimate, so ``auto`` keeps every pair at
scale 1 (:meth:`ModelScaleRule.unverified`). A fixed scale is never changed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dinoreg_edge.core.voxel import occupied_voxels
from dinoreg_edge.errors import ConfigError

SCALE_STEPS = (1.0, 1.5, 2.0)
# Measured on the validation pairs (models/README.md, "Model scale"): redkitchen frames at s = 2 keep
# ~64 superpoints and register as at s = 1 (RR 100 % at 10-30 % overlap, LGR alone and with ICP);
# TUM fr1/xyz frames at s = 1.5 keep ~43 and lose pairs at 10-30 % overlap (70 % RR with LGR alone
# on 30 pairs, against 100 % at s = 1). The bound sits between the two.
MIN_SUPERPOINTS = 60


@dataclass(frozen=True)
class ModelScaleRule:
    """How the model scale is chosen: ``fixed`` (a number >= 1) or, when None, ``auto``.

    Attributes:
        fixed: the scale for every pair, or None for the automatic choice.
        min_superpoints: auto: the fewest superpoints a frame may keep at the chosen scale.
        steps: auto: the scales it chooses from, ascending, starting at 1.
    """

    fixed: float | None = None
    min_superpoints: int = MIN_SUPERPOINTS
    steps: tuple[float, ...] = SCALE_STEPS

    @classmethod
    def parse(cls, value: str | float | int | ModelScaleRule) -> ModelScaleRule:
        """'auto', a number >= 1 (or its string), or a rule -> a rule; anything else is a ConfigError."""
        if isinstance(value, ModelScaleRule):
            return value
        if isinstance(value, str) and value.strip().lower() == "auto":
            return cls()
        try:
            scale = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"model_scale: expected 'auto' or a number >= 1, got {value!r}") from None
        if isinstance(value, bool) or not np.isfinite(scale) or scale < 1.0:
            raise ConfigError(f"model_scale: expected 'auto' or a number >= 1, got {value!r}")
        return cls(fixed=scale)

    @property
    def label(self) -> str:
        return "auto" if self.fixed is None else f"{self.fixed:g}"

    def frame_limit(self, dense_points: np.ndarray, superpoint_voxel_m: float) -> float:
        """The coarsest scale this frame allows: the largest step at which its dense cloud (N, 3 m)
        still occupies ``min_superpoints`` superpoint voxels (``superpoint_voxel_m`` metres at scale 1)."""
        if self.fixed is not None:
            return self.fixed
        best = self.steps[0]
        for step in self.steps[1:]:
            if occupied_voxels(dense_points, superpoint_voxel_m * step) < self.min_superpoints:
                break
            best = step
        return best

    def unverified(self) -> ModelScaleRule:
        """The rule for registrations no ICP verifies (LGR alone): ``auto`` keeps the finest step
        (scale 1: LGR at a coarse scale alone measured coarser poses, models/README.md); a fixed
        scale stays as it is."""
        return self if self.fixed is not None else dataclasses.replace(self, steps=self.steps[:1])

    def second_opinion_scale(self, scale: float, icp_verified: bool | None, accepted: bool = True) -> float | None:
        """The scale to register a pair at again after a result at ``scale``, or None to keep it.

        ``icp_verified``: whether ICP verified the estimate (None: ICP did not run, e.g. LGR failed or
        ``refine='off'``); ``accepted``: whether the result came back ``ok`` (the pose verifier or
        the acceptance rule trusted it). Only ``auto`` asks again, and only for an estimate ICP
        refused or the verifier did not trust, at a scale coarser than the finest step (the network's
        own unit).
        """
        if self.fixed is not None or scale <= self.steps[0]:
            return None
        return self.steps[0] if icp_verified is False or not accepted else None

    @staticmethod
    def for_pair(limits: Sequence[float]) -> float:
        """The scale of a pair: the smallest of its frames' limits (both frames must share one)."""
        return float(min(limits))


def to_model_units(points: np.ndarray, scale: float) -> np.ndarray:
    """(N, 3) metres -> (N, 3) in units of ``scale`` metres (the array itself at scale 1)."""
    return points if scale == 1.0 else points / np.asarray(scale, points.dtype)


def to_metres(points: np.ndarray, scale: float) -> np.ndarray:
    """(N, 3) in units of ``scale`` metres -> (N, 3) metres (the array itself at scale 1)."""
    return points if scale == 1.0 else points * np.asarray(scale, points.dtype)


def pose_to_model_units(T: np.ndarray, scale: float) -> np.ndarray:
    """(4, 4) rigid transform in metres -> the same motion in units of ``scale`` metres (translation / s)."""
    out = np.array(T, dtype=np.float64)
    out[:3, 3] /= scale
    return out


def pose_to_metres(T: np.ndarray, scale: float) -> np.ndarray:
    """(4, 4) rigid transform in units of ``scale`` metres -> metres (translation * s)."""
    out = np.array(T, dtype=np.float64)
    out[:3, 3] *= scale
    return out
