"""Pose-by-pose records of the pair pipeline, to show that a change left every pose where it was.

    dinoreg-edge bench poses record PAIRS.json [PAIRS.json ...] --root DIR --bundle B --out poses.json
    dinoreg-edge bench poses compare before.json after.json [--stream-a A/frames.jsonl --stream-b B/frames.jsonl]

``record`` registers every pair of the pairs files with ``Registrar.register_rgbd`` (the public API,
defaults as ``register`` uses them: ICP refinement, the bundle's acceptance rule, model scale auto) and
writes, per pair, the status, the reason, ``T``, ``T_lgr`` and the model scales. ``compare`` matches two
such records pair by pair (and, optionally, two ``run`` streams' ``frames.jsonl`` frame by frame) and
reports every pair whose status changed or whose pose moved by more than ``tolerance`` (largest
absolute difference of a 4x4 entry: rotation entries and metres).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.data.pairs import load_pairs, read_pair
from dinoreg_edge.errors import InputError


def record_poses(
    pairs_files: list[Path], root: Path | None, bundle: Path, threads: int = 2, binned_only: bool = True
) -> dict[str, Any]:
    """The pairs of ``pairs_files`` (with ``binned_only``, those of an overlap bin, as the validation
    splits count them) registered with the default pipeline: ``{"pairs": {name: record}}``."""
    from dinoreg_edge.runtime.pipeline import Registrar

    registrar = Registrar(bundle, threads=threads)
    records: dict[str, Any] = {}
    for path in pairs_files:
        for spec in load_pairs(path, root).pairs:
            if binned_only and spec.bin is None:
                continue
            pair = read_pair(spec)
            result = registrar.register_rgbd(pair.ref_color, pair.ref_depth, pair.src_color, pair.src_depth, pair.K)
            records[f"{path.stem}/{spec.name}"] = {
                "status": result.status,
                "reason": result.reason,
                "T": np.asarray(result.T).tolist(),
                "T_lgr": None if result.T_lgr is None else np.asarray(result.T_lgr).tolist(),
                "model_scale": float(result.model_scale),
                "first_model_scale": getattr(result, "first_model_scale", None),
            }
    return {"bundle": str(bundle), "threads": threads, "pairs": records}


def _pose_gap(a: Any, b: Any) -> float:
    """Largest absolute entry difference of two 4x4 poses (0 when both are missing, inf when one is)."""
    if a is None or b is None:
        return 0.0 if a is None and b is None else float("inf")
    return float(np.max(np.abs(np.asarray(a, float) - np.asarray(b, float))))


def compare_pairs(before: dict[str, Any], after: dict[str, Any], tolerance: float = 1e-6) -> dict[str, Any]:
    """Pair-by-pair differences of two :func:`record_poses` outputs."""
    a, b = before["pairs"], after["pairs"]
    if set(a) != set(b):
        raise InputError(f"the records hold other pairs: {len(set(a) ^ set(b))} pair(s) in one only")
    changed = []
    worst = {"T": 0.0, "T_lgr": 0.0}
    for name in a:
        ra, rb = a[name], b[name]
        gaps = {key: _pose_gap(ra[key], rb[key]) for key in ("T", "T_lgr")}
        for key, gap in gaps.items():
            worst[key] = max(worst[key], gap)
        if ra["status"] != rb["status"] or max(gaps.values()) > tolerance or ra["model_scale"] != rb["model_scale"]:
            changed.append({"pair": name, "status": [ra["status"], rb["status"]], **gaps})
    ok = sum(r["status"] == "ok" for r in b.values())
    return {"pairs": len(a), "ok": ok, "changed": changed, "max_abs_T": worst["T"], "max_abs_T_lgr": worst["T_lgr"]}


def _frames(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise InputError(f"frames file not found: {path}")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def compare_streams(before: Path, after: Path, tolerance: float = 1e-6) -> dict[str, Any]:
    """Frame-by-frame differences of two ``run`` streams' ``frames.jsonl`` (status, method, keyframe, T_key)."""
    fa, fb = _frames(before), _frames(after)
    if len(fa) != len(fb):
        raise InputError(f"{before} has {len(fa)} frames, {after} {len(fb)}")
    changed, worst = [], 0.0
    for ra, rb in zip(fa, fb):
        gap = _pose_gap(ra.get("T_key"), rb.get("T_key"))
        worst = max(worst, gap if np.isfinite(gap) else worst)
        same = all(ra.get(k) == rb.get(k) for k in ("status", "method", "keyframe", "new_keyframe"))
        if not same or gap > tolerance:
            changed.append({"index": ra.get("index"), "status": [ra.get("status"), rb.get("status")], "T_key": gap})
    tracked = sum(r.get("method") == "tracked" for r in fb)
    return {"frames": len(fa), "tracked": tracked, "changed": changed, "max_abs_T_key": worst}


def read_record(path: Path) -> dict[str, Any]:
    """A :func:`record_poses` file (``{"pairs": {name: record}}``)."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a readable pose record ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("pairs"), dict):
        raise InputError(f"{path}: not a pose record (no 'pairs' object; `bench poses record` writes one)")
    return doc


def compare_records(
    before: Path,
    after: Path,
    stream_a: Path | None = None,
    stream_b: Path | None = None,
    tolerance: float = 1e-6,
) -> dict[str, Any]:
    """Two pose records compared pair by pair (and two streams' ``frames.jsonl`` frame by frame):
    ``{"pairs": ..., "streams": ... (with streams), "changed": whether anything changed}``."""
    if (stream_a is None) != (stream_b is None):
        raise InputError("--stream-a and --stream-b go together (the two runs' frames.jsonl)")
    doc: dict[str, Any] = {"pairs": compare_pairs(read_record(before), read_record(after), tolerance)}
    if stream_a is not None:
        doc["streams"] = compare_streams(stream_a, stream_b, tolerance)
    doc["changed"] = bool(doc["pairs"]["changed"] or doc.get("streams", {}).get("changed"))
    return doc
