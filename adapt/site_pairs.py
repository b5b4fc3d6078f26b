"""Training and self-check pairs of a recording, from the poses ``adapt`` gave it (step 2a).

The recording is opened as a scene of its layout (a recorder / 3DMatch folder or a TUM sequence)
with every frame listed, posed or not (:func:`data.scenes.find_scenes` with ``require_pose=False``);
its frames then get the estimated poses (:meth:`Scene.with_poses`) and the pairs are built by the
same construction as every other pairs file (:func:`data.pair_builder.build_pairs`): overlaps and
bins follow from those poses, never from the recording's own.

The frames are split in time: the first ``1 - holdout`` of the posed frames train, the
time-contiguous tail is held back for the self-check (step 4), so the check registers frames the
fine-tuning never saw.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.data.pair_builder import TRAIN_CONSTRUCTION, build_pairs
from dinoreg_edge.data.pairs import DEFAULT_BINS
from dinoreg_edge.data.scenes import Scene, find_scenes
from dinoreg_edge.errors import InputError


@dataclass(frozen=True)
class SitePairSettings:
    """How the recording's pairs are drawn.

    Attributes:
        holdout: share of the posed frames, the last ones in time, held back for the self-check.
        check_every: frame step of the self-check's samples (the training side uses
            :data:`TRAIN_CONSTRUCTION`).
        check_per_bin: self-check pairs kept per overlap bin, spread evenly over the tail's pairs.
    """

    holdout: float = 0.2
    check_every: int = 2
    check_per_bin: int = 20

    def __post_init__(self) -> None:
        if not 0.05 <= self.holdout <= 0.5:
            raise InputError(f"--holdout: expected a share of the frames in [0.05, 0.5], got {self.holdout}")


def recording_scene(recording: Path) -> Scene:
    """The recording as one :class:`Scene` with every frame (NaN poses where it has none)."""
    scenes = find_scenes(recording, require_pose=False)
    if len(scenes) != 1:
        raise InputError(
            f"{recording}: adapt takes one recording, this folder holds {len(scenes)} "
            f"({', '.join(s.name for s in scenes)}); pass one of them"
        )
    return scenes[0]


def split_in_time(keys: np.ndarray, holdout: float) -> tuple[np.ndarray, np.ndarray]:
    """(training keys, held-back tail keys) of the (N,) frame indices in time order."""
    keys = np.asarray(keys)
    tail = max(2, int(round(holdout * len(keys))))
    if len(keys) - tail < 4:
        raise InputError(f"only {len(keys)} frames have a pose: too few to train on and hold back a tail")
    return keys[:-tail], keys[-tail:]


def site_pairs(
    scene: Scene, poses: Mapping[int, np.ndarray], keys: np.ndarray, construction: Mapping[str, Any]
) -> dict[str, Any]:
    """The pairs document (:func:`build_pairs`) of ``scene``'s frames ``keys`` under ``poses``."""
    chosen = {int(k): poses[int(k)] for k in keys}
    return build_pairs([scene.with_poses(chosen)], **construction)


def training_pairs(scene: Scene, poses: Mapping[int, np.ndarray], keys: np.ndarray) -> dict[str, Any]:
    """Step 2a, training side: the training construction (:data:`TRAIN_CONSTRUCTION`) of ``keys``."""
    doc = site_pairs(scene, poses, keys, TRAIN_CONSTRUCTION)
    if not any(p["bin"] for p in doc["pairs"]):
        raise InputError(
            f"{scene.folder}: no training pair with 10-70 % overlap under the estimated poses "
            "(the camera barely moved, or the recording is too short)"
        )
    return doc


def check_pairs(
    scene: Scene, poses: Mapping[int, np.ndarray], keys: np.ndarray, settings: SitePairSettings
) -> dict[str, Any]:
    """Step 2a, self-check side: the tail's binned pairs, at most ``check_per_bin`` per bin, evenly spread."""
    construction = dict(TRAIN_CONSTRUCTION, sample_every=settings.check_every)
    doc = site_pairs(scene, poses, keys, construction)
    kept = []
    for name in DEFAULT_BINS:
        in_bin = [p for p in doc["pairs"] if p["bin"] == name]
        if len(in_bin) > settings.check_per_bin:
            picks = np.linspace(0, len(in_bin) - 1, settings.check_per_bin).round().astype(int)
            in_bin = [in_bin[i] for i in sorted(set(picks))]
        kept += in_bin
    if not kept:
        raise InputError(
            f"{scene.folder}: the held-back tail ({len(keys)} frames) has no pair with 10-70 % overlap; "
            "record longer or pass a larger --holdout"
        )
    return dict(doc, pairs=kept, counts={**doc["counts"], "kept_for_check": len(kept)})
