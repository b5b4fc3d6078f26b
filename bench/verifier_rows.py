"""The pose verifier's calibration rows: candidate poses of real pairs, their evidence and whether they are right.

``dinoreg-edge bench verifier`` (``bench/verifier.py``) fits and rates the verifier on these rows.

**Pairs**, per split (``calibration`` from the frames the default model trained on and ICL frames
0-239; ``test`` from the validation splits: redkitchen 400-499, TUM 210 on, shelf sequences
``seq-L`` / ``seq-tote``, ICL 240 on), drawn like the validation pairs files:

* true pairs of each scene in both overlap bins, 10-30 % and 30-70 % (ground-truth overlap);
* pairs of different places: two scenes, two shelf bins, frames of one scene that do not overlap
  (kitchen, living room), and a frame against its mirror image.

**Poses** per pair, each a row (``pose``): what the runtime would judge - the learned estimate at
the pair's model scale (``learned``) and at scale 1 when that is coarser (``learned_s1``), LGR's
pose before ICP (``lgr``), FPFH + RANSAC (``ransac``) and it refined by the runtime's ICP
(``classical``) - and, on true pairs, the ground truth (``gt``), the ground truth deliberately
misregistered (``rotated``: 5-30 deg about the source cloud's centre, ``shifted``: 0.1-0.5 m) and
turned 180 deg about the source cloud's principal axes (``flipped``: what symmetric objects invite),
each also after the runtime's ICP from there (``..._icp``). A row is *right* when the pose registers
the pair (RMSE < 0.2 m against the ground truth; never on a pair of different places).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.bench.acceptance import FrameRef, _scene_frames, random_pairs
from dinoreg_edge.core import metrics as M
from dinoreg_edge.core.misregistration import misregistered

# (scene, folder under the data root, validation split: first frame index or the shelf sequences,
#  the largest frame gap a pair is drawn with (None: any))
SCENES = {
    "redkitchen": ("redkitchen", 400, 80),
    "tum": ("tum-fr1-xyz", 210, 60),
    "apc": ("apc-shelf", ("seq-L", "seq-tote"), None),
    "icl": ("icl-livingroom-kt2", 240, 60),
}
BINS = {"3DLoMatch": (0.1, 0.3), "3DMatch": (0.3, 0.7)}


@dataclass(frozen=True)
class PairSpec:
    kind: str  # "true" or the kind of different places
    split: str
    scene: str  # the true pair's scene, or "a+b"
    bin: str | None
    ref: FrameRef
    src: FrameRef
    mirror: bool = False
    overlap: float | None = None


def _index(f: FrameRef) -> int:
    return int(f.key.split(":")[1])


def _split_frames(data: Path) -> dict[str, dict[str, list[list[FrameRef]]]]:
    """split -> scene -> groups of frames (one group per shelf bin, one for the other scenes)."""
    out: dict[str, dict[str, list[list[FrameRef]]]] = {"calibration": {}, "test": {}}
    for scene, (folder, test, _) in SCENES.items():
        if isinstance(test, tuple):
            seqs = {p.name: _scene_frames(p, p.name) for p in sorted((data / folder).iterdir()) if p.is_dir()}
            out["calibration"][scene] = [f for n, f in seqs.items() if n not in test]
            out["test"][scene] = [f for n, f in seqs.items() if n in test]
        else:
            frames = _scene_frames(data / folder, scene)
            out["calibration"][scene] = [[f for f in frames if _index(f) < test]]
            out["test"][scene] = [[f for f in frames if _index(f) >= test]]
    return out


def _binned(
    groups: list[list[FrameRef]], rng: np.random.Generator, want: int, lo: float, hi: float, gap: int | None
) -> Iterator[tuple[FrameRef, FrameRef, float]]:
    """Up to ``want`` random pairs inside one group of ``groups`` (drawn per try) with overlap in [lo, hi)."""
    return random_pairs(lambda: groups[int(rng.integers(len(groups)))], rng, want, lo, hi, gap, 60 * want)


def build_pairs(
    data: Path, per_bin: int, unrelated: int, seed: int = 0, leave_out: str | None = None
) -> list[PairSpec]:
    """``per_bin`` true pairs per scene, bin and split, and ``unrelated`` pairs of each kind of
    different places per split; deterministic for a seed.

    ``leave_out`` (a key of :data:`SCENES`): the same sample without every calibration pair that shows
    that scene, and without the other scenes' true test pairs - the rows a verifier for a
    leave-one-scene-out fold is fitted and rated on (:func:`fold_keeps`)."""
    pairs = _all_pairs(data, per_bin, unrelated, seed)
    return [p for p in pairs if fold_keeps(p.split, p.kind, p.scene, leave_out)]


def fold_keeps(split: str, kind: str, scene: str, leave_out: str | None) -> bool:
    """Whether a pair (or row) of ``split`` / ``kind`` / ``scene`` ("a+b" for two scenes) belongs to the
    fold that leaves ``leave_out`` out: no calibration pair shows it; of the test split, its true pairs
    and every pair of different places."""
    if leave_out is None:
        return True
    shows = leave_out in scene.split("+")
    return not shows if split == "calibration" else shows or kind != "true"


def _all_pairs(data: Path, per_bin: int, unrelated: int, seed: int) -> list[PairSpec]:
    rng = np.random.default_rng(seed)
    out: list[PairSpec] = []
    for split, scenes in _split_frames(data).items():
        for scene, groups in scenes.items():
            for name, (lo, hi) in BINS.items():
                out += [
                    PairSpec("true", split, scene, name, a, b, overlap=ov)
                    for a, b, ov in _binned(groups, rng, per_bin, lo, hi, SCENES[scene][2])
                ]
        out += _unrelated(scenes, split, rng, unrelated)
    return out


def _pick(frames: list[FrameRef], rng: np.random.Generator) -> FrameRef:
    return frames[int(rng.integers(len(frames)))]


def _unrelated(scenes: dict[str, list[list[FrameRef]]], split: str, rng: np.random.Generator, n: int) -> list[PairSpec]:
    pools = {s: [f for g in groups for f in g] for s, groups in scenes.items()}
    names, shelves = sorted(pools), scenes["apc"]
    out = []
    for _ in range(n):
        a, b = rng.choice(len(names), size=2, replace=False)
        sa, sb = names[a], names[b]
        out.append(
            PairSpec("different_scenes", split, f"{sa}+{sb}", None, _pick(pools[sa], rng), _pick(pools[sb], rng))
        )
    if len(shelves) > 1:
        for _ in range(n):
            a, b = rng.choice(len(shelves), size=2, replace=False)
            out.append(
                PairSpec("different_shelf_bins", split, "apc", None, _pick(shelves[a], rng), _pick(shelves[b], rng))
            )
    for scene in ("redkitchen", "icl"):
        out += [
            PairSpec("no_overlap", split, scene, None, a, b, overlap=ov)
            for a, b, ov in _binned(scenes[scene], rng, n // 2, 0.0, 0.02, None)
        ]
    for _ in range(n):
        scene = names[int(rng.integers(len(names)))]
        f = _pick(pools[scene], rng)
        out.append(PairSpec("mirror", split, scene, None, f, f, mirror=True))
    return out


def _correspondences(result: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A result's learned correspondences (ref (C, 3), src (C, 3) metres, scores (C,)), or None."""
    return (result.ref_points, result.src_points, result.scores) if result.num_correspondences else None


def candidate_poses(registrar: Any, ref: Any, src: Any) -> tuple[dict[str, tuple], dict[str, Any]]:
    """The runtime's own candidates for a pair: (name -> (pose, the learned correspondences the runtime
    judges it with), facts about the run). Each learned try is judged with its own correspondences;
    the classical candidate with those of the last learned try (the runtime's order)."""
    from dinoreg_edge.runtime.classical import classical_estimate

    scale = registrar.pair_scale(ref, src)
    learned = registrar.register_at(ref, src, scale)
    poses: dict[str, tuple] = {}
    facts: dict[str, Any] = {"model_scale": scale, "learned_status": learned.status, "learned_reason": learned.reason}
    last = _correspondences(learned)
    if learned.T_lgr is not None:
        poses["lgr"] = (learned.T_lgr, last)
        poses["learned"] = (learned.T if learned.ok else learned.T_lgr, last)
        facts["icp_kept"] = bool((learned.refinement or {}).get("accepted", False))
    if scale > 1.0:
        registrar.complete(ref, 1.0)
        registrar.complete(src, 1.0)
        again = registrar.register_at(ref, src, 1.0)
        last = _correspondences(again)
        if again.T_lgr is not None:
            poses["learned_s1"] = (again.T if again.ok else again.T_lgr, last)
            facts["icp_kept_s1"] = bool((again.refinement or {}).get("accepted", False))
    t0 = time.perf_counter()
    estimate = classical_estimate(registrar.dense_points(ref), registrar.dense_points(src), registrar.classical)
    poses["ransac"] = (estimate.T, last)
    poses["classical"] = (registrar.refine_classical(ref, src, estimate.T)[0], last)
    facts["classical_ms"] = round((time.perf_counter() - t0) * 1e3, 1)
    facts["ransac_inliers"] = int(estimate.inliers)
    return poses, facts


def measure_rows(
    pairs: list[PairSpec], bundle: Path, threads: int, seed: int = 0, progress: Callable[[str], None] = print
) -> list[dict[str, Any]]:
    """Every pose of every pair with its evidence (:func:`runtime.verifier.pose_evidence`) and errors."""
    from dinoreg_edge.data.pairs import read_rgbd
    from dinoreg_edge.errors import GeometryError, InputError
    from dinoreg_edge.runtime.icp import cap_points, coarse_to_fine_icp
    from dinoreg_edge.runtime.pipeline import Registrar
    from dinoreg_edge.runtime.verifier import handedness_of, pose_evidence
    from dinoreg_edge.runtime.view_check import DepthView

    registrar = Registrar(bundle, threads=threads, acceptance="off", fallback="off")
    rng = np.random.default_rng(seed)
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for n, p in enumerate(pairs, 1):
        base = {
            "kind": p.kind,
            "split": p.split,
            "scene": p.scene,
            "bin": p.bin,
            "ref": p.ref.key,
            "src": p.src.key,
            "mirror": p.mirror,
            "overlap": p.overlap,
        }
        try:
            ref, src = (
                _prepared(registrar, f, m, read_rgbd, DepthView) for f, m in ((p.ref, False), (p.src, p.mirror))
            )
            poses, facts = candidate_poses(registrar, ref, src)
        except (GeometryError, InputError) as exc:
            rows.append(dict(base, pose="none", reason=str(exc)))
            continue
        depth = read_rgbd(p.src.color, p.src.depth, p.src.depth_scale)[1]
        T_gt = None if p.kind != "true" else np.linalg.solve(p.ref.pose, p.src.pose)
        src_cloud = np.asarray(src.icp_cloud, np.float64)
        if T_gt is not None:
            # the ground truth and the planted poses are judged with the first try's correspondences
            first = poses["learned"][1] if "learned" in poses else None
            poses["gt"] = (T_gt, first)
            for name, T in misregistered(T_gt, src_cloud, rng).items():
                poses[name] = (T, first)
                cloud = cap_points(src_cloud, registrar.icp.max_source_points)
                T_icp = coarse_to_fine_icp(registrar.icp_target(ref), cloud, T, registrar.icp, threads)[0]
                poses[f"{name}_icp"] = (T_icp, first)
        eval_cloud = M.rmse_source_cloud(depth, p.src.K)
        radius = registrar.spec.acceptance_radius
        # the handedness is the correspondences', not the pose's: once per set (the poses share a few)
        handedness = {id(corr): handedness_of(corr, radius) for _, corr in poses.values()}
        for name, (T, corr) in poses.items():
            if not np.isfinite(T).all():
                continue
            evidence = pose_evidence(
                ref.view, src.view, T, corr, radius, registrar.icp_target(ref).tree, src_cloud, handedness[id(corr)]
            )
            row = dict(base, **facts, pose=name, T=np.round(T, 6).tolist(), **evidence.to_json())
            if T_gt is not None:
                rre, rte = M.rotation_translation_error(T, T_gt)
                rmse = M.registration_rmse(eval_cloud, T, T_gt)
                row.update(
                    rmse=rmse, rre=rre, rte=rte, right=bool(M.is_registered(rmse)), fine=bool(M.passes(rre, rte))
                )
            else:
                row.update(right=False, fine=False)
            rows.append(row)
        if n % 10 == 0 or n == len(pairs):
            rate = n / (time.perf_counter() - t0)
            progress(f"{n}/{len(pairs)} pairs, {rate:.2f} pairs/s, ETA {(len(pairs) - n) / rate:.0f} s")
    return rows


def _prepared(registrar: Any, f: FrameRef, mirror: bool, read_rgbd: Any, DepthView: Any) -> Any:
    """The frame prepared as the runtime would (mirrored, with K mirrored, for a mirror pair), with its view."""
    color, depth = read_rgbd(f.color, f.depth, f.depth_scale)
    K = f.K
    if mirror:
        color, depth = np.ascontiguousarray(color[:, ::-1]), np.ascontiguousarray(depth[:, ::-1])
        K = f.K.copy()
        K[0, 2] = color.shape[1] - 1 - K[0, 2]
    frame = registrar.prepare_rgbd(color, depth, K, lazy=True)
    frame.view = DepthView.from_rgbd(color, depth, K)  # the rule is off here: build the view it would read
    return frame
