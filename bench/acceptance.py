"""Calibrate and measure the runtime's acceptance rule on real pairs that overlap and pairs that do not.

    dinoreg-edge bench acceptance [--bundle models/default-int8] [--data ../shared/data]
        [--per-split 60] [--threads 2] [--json-out OUT.json] [--write-bundle]

**Pairs.** Two splits of disjoint frames (``calibration`` picks the rule, ``test`` measures it):

* *true pairs*: overlapping pairs (ground-truth overlap >= 0.1) of redkitchen (calibration: frames
  0-399, test: 400-499), apc-shelf (calibration: sequences A-K, test: L and tote) and
  tum-fr1-xyz (calibration: associated frames 0-209, test: 210 on): the test split is the training
  recipe's validation split of each scene (``scripts/train_recipe.sh``);
* *unrelated pairs* (two frames of different places): frames of two different scenes
  (kitchen / shelf / desk), two different shelf bins, frames of one scene with no overlap
  (ground-truth overlap < 0.02), and a frame against its mirror image (no rigid motion maps one
  onto the other).

Every pair is registered with the bundle's runtime with the acceptance rule switched off, and the
features the rule may read are recorded (inliers, inlier ratio, the sparse free-space violation,
the dense view agreement of :mod:`runtime.view_check`; also the verified-ICP support and fitness).
A true pair *should be accepted* when the registration is right (RR: RMSE < 0.2 m), an unrelated
pair never. The chosen rule (sparse and view parts, :func:`choose_rule`) is the one with the fewest
false accepts on the calibration split, then the fewest false rejects; its false-accept and
false-reject rates are reported on both splits (false rejects also among the *fine* registrations,
RRE < 2 deg and RTE < 5 cm). Prints JSON and a table; ``--write-bundle`` stores the rule in the
bundle's manifest, where the runtime applies it by default.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.bench.common import emit, moved_to_cli
from dinoreg_edge.core import metrics as M
from dinoreg_edge.core.threads import pin_threads
from dinoreg_edge.data.locations import MODELS_DIR, SHARED_DATA
from dinoreg_edge.runtime.acceptance import AcceptanceRule, ViewRule
from dinoreg_edge.runtime.view_check import DepthView, ViewAgreement, view_agreement

# The test split is the training recipe's validation split of each scene (scripts/train_recipe.sh;
# tests/test_acceptance.py checks that they agree), so "held out" means frames the multi-scene
# default never trained on; the calibration split is drawn from the training frames.
KITCHEN_TEST_FROM = 400  # redkitchen frames 400-499
DESK_TEST_FROM = 210  # tum-fr1-xyz associated frames 210-
SHELF_TEST_SEQUENCES = ("seq-L", "seq-tote")  # apc-shelf


@dataclass(frozen=True)
class FrameRef:
    """One RGB-D frame on disk: colour and depth paths, depth scale, K (3, 3) and camera-to-world pose."""

    key: str
    color: Path
    depth: Path
    depth_scale: float
    K: np.ndarray
    pose: np.ndarray | None


@dataclass(frozen=True)
class Candidate:
    kind: str  # "true" or one of the unrelated kinds
    split: str  # "calibration" or "test"
    ref: FrameRef
    src: FrameRef
    mirror: bool = False
    overlap: float | None = None

    @property
    def related(self) -> bool:
        return self.kind == "true"


def _scene_frames(folder: Path, prefix: str) -> list[FrameRef]:
    """The posed frames of one scene of any layout (:mod:`data.scenes`), with its own K and depth units."""
    from dinoreg_edge.data.scenes import find_scenes

    (scene,) = find_scenes(folder)
    return [FrameRef(f"{prefix}:{f.index}", f.color, f.depth, scene.depth_scale, scene.K, f.pose) for f in scene.frames]


_CLOUDS: dict[str, np.ndarray | None] = {}


def _cloud(f: FrameRef) -> np.ndarray | None:
    """The frame's cloud voxelised at 2.5 cm (the benchmark's overlap), computed once per frame."""
    from dinoreg_edge.data.pair_builder import frame_cloud
    from dinoreg_edge.errors import GeometryError

    if f.key not in _CLOUDS:
        try:
            _CLOUDS[f.key] = frame_cloud(f.depth, f.K, 0.025, f.depth_scale)
        except GeometryError:
            _CLOUDS[f.key] = None
    return _CLOUDS[f.key]


def _overlap(ref: FrameRef, src: FrameRef) -> float:
    from dinoreg_edge.core.overlap import pair_overlap

    a, b = _cloud(ref), _cloud(src)
    return 0.0 if a is None or b is None else pair_overlap(a, b, np.linalg.solve(ref.pose, src.pose))


def random_pairs(
    pick: Callable[[], list[FrameRef]],
    rng: np.random.Generator,
    want: int,
    lo: float,
    hi: float,
    max_gap: int | None,
    tries: int,
) -> Iterator[tuple[FrameRef, FrameRef, float]]:
    """Up to ``want`` random pairs with overlap in [lo, hi): each try draws two frames (ordered by
    index, at most ``max_gap`` apart) of the list ``pick()`` gives (one list, or one of several)."""
    found = 0
    for _ in range(tries):
        if found >= want:
            return
        frames = pick()
        if len(frames) < 2:
            return
        i = int(rng.integers(0, len(frames) - 1))
        j = int(rng.integers(i + 1, len(frames) if max_gap is None else min(len(frames), i + 1 + max_gap)))
        ov = _overlap(frames[i], frames[j])
        if lo <= ov < hi:
            found += 1
            yield frames[i], frames[j], ov


def _pairs_of(
    frames: list[FrameRef],
    rng: np.random.Generator,
    want: int,
    lo: float,
    hi: float,
    max_gap: int | None,
    tries: int = 400,
) -> Iterator[tuple[FrameRef, FrameRef, float]]:
    """Up to ``want`` random pairs of ``frames`` (ordered by index) with overlap in [lo, hi)."""
    return random_pairs(lambda: frames, rng, want, lo, hi, max_gap, tries)


def build_candidates(data: Path, per_split: int, seed: int = 0) -> list[Candidate]:
    """The true and unrelated pairs of both splits (see the module docstring); deterministic for a seed."""
    rng = np.random.default_rng(seed)
    kitchen = _scene_frames(data / "redkitchen", "kitchen")
    shelves = {p.name: _scene_frames(p, p.name) for p in sorted((data / "apc-shelf").iterdir()) if p.is_dir()}
    desk = _scene_frames(data / "tum-fr1-xyz", "tum")
    names = sorted(shelves)

    def index(f: FrameRef) -> int:
        return int(f.key.split(":")[1])

    splits = {
        "calibration": {
            "kitchen": [f for f in kitchen if index(f) < KITCHEN_TEST_FROM],
            "shelf": [shelves[n] for n in names if n not in SHELF_TEST_SEQUENCES],
            "desk": [f for f in desk if index(f) < DESK_TEST_FROM],
        },
        "test": {
            "kitchen": [f for f in kitchen if index(f) >= KITCHEN_TEST_FROM],
            "shelf": [shelves[n] for n in names if n in SHELF_TEST_SEQUENCES],
            "desk": [f for f in desk if index(f) >= DESK_TEST_FROM],
        },
    }
    out: list[Candidate] = []
    share = max(1, per_split // 3)
    for split, s in splits.items():
        # true pairs: a third from each scene kind
        out += [
            Candidate("true", split, a, b, overlap=ov)
            for a, b, ov in _pairs_of(s["kitchen"], rng, share, 0.1, 1.01, 60)
        ]
        per_seq = max(1, share // len(s["shelf"]))
        for seq in s["shelf"]:
            out += [
                Candidate("true", split, a, b, overlap=ov) for a, b, ov in _pairs_of(seq, rng, per_seq, 0.1, 1.01, None)
            ]
        out += [
            Candidate("true", split, a, b, overlap=ov) for a, b, ov in _pairs_of(s["desk"], rng, share, 0.1, 1.01, 40)
        ]
        # unrelated pairs
        quarter = max(1, per_split // 4)
        pools = [s["kitchen"], [f for seq in s["shelf"] for f in seq], s["desk"]]
        for _ in range(quarter):
            a, b = rng.choice(3, size=2, replace=False)
            out.append(
                Candidate(
                    "different_scenes",
                    split,
                    pools[a][rng.integers(len(pools[a]))],
                    pools[b][rng.integers(len(pools[b]))],
                )
            )
        for _ in range(quarter):
            a, b = rng.choice(len(s["shelf"]), size=2, replace=False)
            out.append(
                Candidate(
                    "different_shelf_bins",
                    split,
                    s["shelf"][a][rng.integers(len(s["shelf"][a]))],
                    s["shelf"][b][rng.integers(len(s["shelf"][b]))],
                )
            )
        out += [
            Candidate("no_overlap", split, a, b, overlap=ov)
            for a, b, ov in _pairs_of(s["kitchen"], rng, quarter, 0.0, 0.02, None)
        ]
        for _ in range(quarter):
            pool = pools[int(rng.integers(3))]
            f = pool[rng.integers(len(pool))]
            out.append(Candidate("mirror", split, f, f, mirror=True))
    return out


def _features(result: Any) -> dict[str, Any]:
    ref = result.refinement or {}
    patches = np.unique(result.patch_index) if result.patch_index is not None else np.zeros(0, int)
    agree = [float(result.inlier_mask[result.patch_index == k].mean()) for k in patches]
    inl = result.src_points[result.inlier_mask]
    spread = np.sqrt(np.sort(np.linalg.eigvalsh(np.cov(inl.T)))) if len(inl) > 3 else np.zeros(3)
    allp = result.src_points
    spread_all = np.sqrt(np.sort(np.linalg.eigvalsh(np.cov(allp.T)))) if len(allp) > 3 else np.ones(3)
    return {
        "status": result.status,
        "reason": result.reason,
        "inliers": int(result.inliers),
        "correspondences": int(result.num_correspondences),
        "inlier_ratio": float(result.confidence),
        "icp_kept": bool(ref.get("accepted", False)),
        "support": int(ref.get("support_icp", 0) if ref.get("accepted") else ref.get("support_initial", 0)),
        "icp_fitness": float(ref.get("fitness", 0.0)),
        "icp_rmse": float(ref.get("inlier_rmse", 0.0)),
        "patches": int(len(patches)),
        "patches_half_inliers": int(sum(a >= 0.5 for a in agree)),
        "patch_agreement": float(np.mean([a >= 0.5 for a in agree])) if agree else 0.0,
        "inlier_spread": [float(x) for x in spread],
        "spread_all": [float(x) for x in spread_all],
    }


def measure(candidates: list[Candidate], bundle: Path, threads: int, progress=print) -> list[dict[str, Any]]:
    """Register every candidate (acceptance off) and return one row of features per pair."""
    from dinoreg_edge.data.pairs import read_rgbd
    from dinoreg_edge.errors import InputError
    from dinoreg_edge.runtime.acceptance import free_space_violation
    from dinoreg_edge.runtime.pipeline import Registrar

    registrar = Registrar(bundle, threads=threads, acceptance="off")
    cache: dict[tuple[str, bool], Any] = {}

    def prepared(f: FrameRef, mirror: bool):
        key = (f.key, mirror)
        if key not in cache:
            color, depth = read_rgbd(f.color, f.depth, f.depth_scale)
            if mirror:  # the mirror image, with K mirrored too (cx -> W - 1 - cx)
                color, depth = np.ascontiguousarray(color[:, ::-1]), np.ascontiguousarray(depth[:, ::-1])
                K = f.K.copy()
                K[0, 2] = color.shape[1] - 1 - K[0, 2]
            else:
                K = f.K
            frame = registrar.prepare_rgbd(color, depth, K)
            # the rule is off here, so the runtime keeps no view: build the one it would read
            frame.view = DepthView.from_rgbd(color, depth, K)
            cache[key] = frame
        return cache[key]

    rows = []
    t0 = time.perf_counter()
    for n, c in enumerate(candidates, 1):
        row: dict[str, Any] = {
            "kind": c.kind,
            "split": c.split,
            "ref": c.ref.key,
            "src": c.src.key,
            "mirror": c.mirror,
            "overlap": c.overlap,
        }
        try:
            result = registrar.register(prepared(c.ref, False), prepared(c.src, c.mirror))
        except InputError as exc:  # e.g. a frame without enough valid depth: it cannot be accepted
            row.update(
                status="failed",
                reason=str(exc),
                inliers=0,
                correspondences=0,
                inlier_ratio=0.0,
                icp_kept=False,
                support=0,
                icp_fitness=0.0,
                icp_rmse=0.0,
                correct=False,
            )
            rows.append(row)
            continue
        row.update(_features(result))
        if result.ok:
            ref_frame, src_frame = prepared(c.ref, False), prepared(c.src, c.mirror)
            # in metres, as the runtime's rule reads it (the geometry is in the model scale's units)
            row["free_space"] = free_space_violation(ref_frame.fine_points_m, src_frame.fine_points_m, result.T)
            if ref_frame.view is not None and src_frame.view is not None:
                row["view"] = view_agreement(ref_frame.view, src_frame.view, result.T).to_json()
        correct = False
        if c.related and result.ok:
            T_gt = np.linalg.solve(c.ref.pose, c.src.pose)
            depth = read_rgbd(c.src.color, c.src.depth, c.src.depth_scale)[1]
            correct = M.is_registered(M.registration_rmse(M.rmse_source_cloud(depth, c.src.K), result.T, T_gt))
            rre, rte = M.rotation_translation_error(result.T, T_gt)
            row["fine"] = bool(correct and M.passes(rre, rte))  # RRE < 2 deg and RTE < 5 cm as well
        row["correct"] = correct
        rows.append(row)
        if n % 20 == 0 or n == len(candidates):
            rate = n / (time.perf_counter() - t0)
            progress(f"{n}/{len(candidates)} pairs, {rate:.2f} pairs/s, ETA {(len(candidates) - n) / rate:.0f} s")
    return rows


def _view(row: dict[str, Any]) -> ViewAgreement | None:
    return ViewAgreement(**row["view"]) if row.get("view") else None


def rates(rows: list[dict[str, Any]], rule: AcceptanceRule) -> dict[str, Any]:
    """False-accept rate (unrelated pairs accepted) and false-reject rate (correctly registered true pairs
    rejected) of ``rule`` on measured rows, plus wrong accepts (true pairs registered wrongly but accepted)."""

    def accepted(r):
        return (
            r["status"] == "ok"
            and rule.rejection(r["inliers"], r["correspondences"], lambda: r.get("free_space", 1.0), lambda: _view(r))
            is None
        )

    unrelated = [r for r in rows if r["kind"] != "true"]
    good = [r for r in rows if r["kind"] == "true" and r["correct"]]
    wrong = [r for r in rows if r["kind"] == "true" and not r["correct"]]
    fa = sum(accepted(r) for r in unrelated)
    fr = sum(not accepted(r) for r in good)
    fine = [r for r in good if r.get("fine")]
    fr_fine = sum(not accepted(r) for r in fine)
    wa = sum(accepted(r) for r in wrong)
    by_kind = {
        k: [sum(accepted(r) for r in unrelated if r["kind"] == k), sum(r["kind"] == k for r in unrelated)]
        for k in sorted({r["kind"] for r in unrelated})
    }
    return {
        "unrelated": len(unrelated),
        "false_accepts": fa,
        "false_accept_rate": fa / max(1, len(unrelated)),
        "true_registered": len(good),
        "false_rejects": fr,
        "false_reject_rate": fr / max(1, len(good)),
        "true_fine": len(fine),
        "false_rejects_fine": fr_fine,
        "false_reject_rate_fine": fr_fine / max(1, len(fine)),
        "true_misregistered": len(wrong),
        "wrong_accepts": wa,
        "false_accepts_by_kind": by_kind,
    }


def choose_sparse_rule(rows: list[dict[str, Any]], must_accept: list[dict[str, Any]] = ()) -> AcceptanceRule:
    """The sparse rule (inlier ratio and free space on the fine points, for frames without a depth
    image) with the fewest false accepts plus wrong accepts on ``rows``, then the fewest false rejects,
    then the loosest thresholds, among those that accept every row of ``must_accept``."""
    rows = [{k: v for k, v in r.items() if k != "view"} for r in rows]
    grid = [
        AcceptanceRule(3, float(round(hi, 2)), float(round(lo, 2)), float(round(f, 2)))
        for hi in np.arange(0.2, 0.505, 0.01)
        for lo in np.arange(0.05, hi + 1e-9, 0.01)
        for f in np.arange(0.0, 0.205, 0.01)
    ]
    grid = [
        g
        for g in grid
        if all(rates([dict(r, kind="true", correct=True)], g)["false_rejects"] == 0 for r in must_accept)
    ]

    def cost(g: AcceptanceRule):
        r = rates(rows, g)
        return (
            r["false_accepts"] + r["wrong_accepts"],
            r["false_rejects"],
            g.min_inlier_ratio,
            g.min_verified_ratio,
            -g.max_free_space,
        )

    return min(grid, key=cost)


# the view rule's grid: inlier ratio, free space, consistent, correlation, detail correlation
# (a correlation threshold of -1 switches that test off)
VIEW_GRID = (
    np.round(np.arange(0.0, 0.405, 0.01), 2),
    np.round(np.arange(0.02, 0.305, 0.01), 2),
    np.round(np.arange(0.0, 0.405, 0.02), 2),
    np.r_[-1.0, np.round(np.arange(0.0, 0.905, 0.05), 2)],
    np.r_[-1.0, np.round(np.arange(0.0, 0.805, 0.05), 2)],
)


def choose_view_rule(rows: list[dict[str, Any]]) -> ViewRule | None:
    """The view rule (:class:`ViewRule`) with the fewest false accepts plus wrong accepts on the rows
    that have a view, then the fewest false rejects; among the grid points that tie, the one nearest
    the centre of their set (in grid steps), so that no threshold sits on the edge of what the
    calibration pairs allowed. None when no row has a view."""
    have = [r for r in rows if r["status"] == "ok" and r.get("view")]
    if not have:
        return None
    feats = np.array(
        [
            [
                r["inlier_ratio"],
                -r["view"]["free_space"],
                r["view"]["consistent"],
                r["view"]["correlation"],
                r["view"]["detail_correlation"],
            ]
            for r in have
        ]
    )
    bad = np.array([r["kind"] != "true" or not r["correct"] for r in have])
    # every threshold as "feature >= value" (free space negated): a boolean (grid size, rows) per axis
    axes = [feats[None, :, k] >= (-g if k == 1 else g)[:, None] for k, g in enumerate(VIEW_GRID)]
    bad_rows, good_rows = np.flatnonzero(bad), np.flatnonzero(~bad)
    cost_bad = np.zeros([len(g) for g in VIEW_GRID], np.int32)
    cost_good = np.zeros_like(cost_bad)
    rest = (
        axes[1][:, None, None, None, :]
        & axes[2][None, :, None, None, :]
        & axes[3][None, None, :, None, :]
        & axes[4][None, None, None, :, :]
    )
    for i in range(len(VIEW_GRID[0])):
        accepted = axes[0][i][None, None, None, None, :] & rest
        cost_bad[i] = accepted[..., bad_rows].sum(axis=-1)
        cost_good[i] = len(good_rows) - accepted[..., good_rows].sum(axis=-1)
    best = cost_bad == cost_bad.min()
    best &= cost_good == cost_good[best].min()
    at = np.argwhere(best)
    centre = np.median(at, axis=0)
    pick = at[np.argmin(np.abs(at - centre).sum(axis=1))]
    ratio, free, cons, corr, detail = (float(g[i]) for g, i in zip(VIEW_GRID, pick))
    return ViewRule(ratio, free, cons, corr, detail)


def choose_rule(rows: list[dict[str, Any]], must_accept: list[dict[str, Any]] = ()) -> AcceptanceRule:
    """The sparse rule (:func:`choose_sparse_rule`) plus, when rows have views, the view rule for RGB-D pairs."""
    sparse = choose_sparse_rule(rows, must_accept)
    return AcceptanceRule(
        sparse.min_inliers,
        sparse.min_inlier_ratio,
        sparse.min_verified_ratio,
        sparse.max_free_space,
        view=choose_view_rule(rows),
    )


def update_acceptance(bundle: Path, change: Callable[[dict[str, Any] | None], dict[str, Any]]) -> Path:
    """Replace ``bundle``'s manifest field ``acceptance`` by ``change(the current one or None)``
    (:func:`runtime.bundle.update_manifest`). Returns the manifest's path."""
    from dinoreg_edge.runtime.bundle import update_manifest

    return update_manifest(bundle, "acceptance", change)


def write_rule(bundle: Path, rule: AcceptanceRule, result: dict[str, Any], command: str) -> None:
    """Store ``rule`` in ``bundle``'s manifest (field ``acceptance``), with the rates it was chosen and
    tested with and the ``command`` that chose it. A pose verifier stored there (``bench verifier``)
    is kept: it does not read the view rule's thresholds."""
    calibration = {"command": command, "calibration": result["calibration"], "test": result["test"]}

    def change(current: dict[str, Any] | None) -> dict[str, Any]:
        kept = {} if not current or "verifier" not in current else {"verifier": current["verifier"]}
        return dict(rule.to_json(), calibration=calibration, **kept)

    update_acceptance(bundle, change)


def calibrate_acceptance(
    bundle: Path = MODELS_DIR / "default-int8",
    data: Path = SHARED_DATA,
    per_split: int = 60,
    threads: int = 2,
    seed: int = 0,
    rows_out: Path | None = None,
    rows_in: Path | None = None,
    json_out: Path | None = None,
    write_bundle: bool = False,
) -> dict[str, Any]:
    """Measure the features on the candidate pairs (or read them, ``rows_in``), choose the rule on the
    calibration split, rate it on both splits, print JSON and a table; ``write_bundle`` stores it."""
    pin_threads(threads)
    import json

    if rows_in is not None:
        rows = json.loads(rows_in.read_text())
    else:
        candidates = build_candidates(data, per_split, seed)
        print(
            f"{len(candidates)} pairs: {sum(c.related for c in candidates)} true, "
            f"{sum(not c.related for c in candidates)} unrelated",
            flush=True,
        )
        rows = measure(candidates, bundle, threads, progress=lambda m: print(m, flush=True))
    if rows_out is not None:
        rows_out.write_text(json.dumps(rows, indent=1) + "\n")
    calibration = [r for r in rows if r["split"] == "calibration"]
    rule = choose_rule(calibration)
    result = {
        "bundle": str(bundle),
        "rule": asdict(rule),
        "calibration": rates(calibration, rule),
        "test": rates([r for r in rows if r["split"] == "test"], rule),
    }
    table = [
        (
            split,
            str(result[split]["unrelated"]),
            f"{100 * result[split]['false_accept_rate']:.1f}",
            str(result[split]["true_registered"]),
            f"{100 * result[split]['false_reject_rate']:.1f}",
            f"{result[split]['wrong_accepts']}/{result[split]['true_misregistered']}",
            f"{100 * result[split]['false_reject_rate_fine']:.1f} of {result[split]['true_fine']}",
        )
        for split in ("calibration", "test")
    ]
    print(f"rule: {rule}")
    if write_bundle:
        source = (
            f"--rows-in {rows_in}" if rows_in is not None else f"--data {data} --per-split {per_split} --seed {seed}"
        )
        write_rule(bundle, rule, result, f"dinoreg-edge bench acceptance --bundle {bundle} {source} --write-bundle")
        print(f"wrote the rule into {bundle / 'manifest.json'} (field 'acceptance')")
    emit(
        result,
        table,
        (
            "split",
            "unrelated pairs",
            "false accept %",
            "registered true pairs",
            "false reject %",
            "wrong accepted / misregistered",
            "false reject % of fine (RRE < 2 deg, RTE < 5 cm)",
        ),
        json_out,
    )
    return result


if __name__ == "__main__":
    moved_to_cli("acceptance")
