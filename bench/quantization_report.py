"""Accuracy and latency report, FP32 vs INT8, on the same pairs.

* ``subgraphs``: per subgraph, its precision, the nodes kept float, and each output's cosine
  similarity and max error against FP32 on the held-back calibration frames (from the manifest).
* ``end_to_end`` (with evaluation pairs): PIR / IR / FMR / RR / RRE / RTE of both bundles on the same
  pairs, per overlap bin (:func:`bench.evaluate.run_benchmark`), and the INT8 - FP32 differences in
  percentage points.
* ``latency`` (with evaluation pairs): :func:`bench.profile.run_profile` with the two bundles run
  alternately (A, B, A, B) on the thread budget, pairwise and streaming (tracking off: the model on
  every frame, which is what quantization speeds up), per stage, with speedups.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

METRICS = ("PIR", "IR", "FMR", "RR", "RRE", "RTE", "RRE_median_registered", "RTE_median_registered", "ms_per_pair")
FRACTIONS = ("PIR", "IR", "FMR", "RR")


def subgraph_section(manifest: dict[str, Any]) -> dict[str, Any]:
    """Per-subgraph precision, kept-float nodes and held-back errors, from an INT8 manifest."""
    out = {}
    for name, r in (manifest.get("quantization") or {}).get("subgraphs", {}).items():
        errors = r.get("errors") or {}
        out[name] = {
            "precision": r["precision"],
            "quantized_nodes": r.get("quantized_nodes", 0),
            "excluded_nodes": r.get("excluded_nodes", []),
            "outputs": errors.get("outputs", {}),
            "worst_cosine": errors.get("worst_cosine"),
            "tolerance_met": r.get("tolerance_met", True),
            "timing": r.get("timing"),
            "why_float": r.get("kept_float") or (r["policy"]["reason"] if r["precision"] == "fp32" else ""),
        }
    return out


def _pick(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: summary.get(k) for k in ("n", *METRICS)}


def end_to_end_section(
    fp32: Path,
    int8: Path,
    pairs: Path,
    root: Path | None,
    bins: Sequence[str | None],
    limit: int | None,
    threads: int,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Both bundles on the same pairs, per bin: metrics and INT8 - FP32 differences (points for fractions)."""
    from dinoreg_edge.bench.evaluate import run_benchmark

    rows = []
    for b in bins:
        got = {}
        for label, path in (("fp32", fp32), ("int8", int8)):
            if progress is not None:
                progress(f"end to end: {label} on {b or 'all pairs'}")
            got[label] = _pick(run_benchmark(pairs, root, ("bundle", path), b, limit, 0, threads)[0])
        delta = {}
        for k in FRACTIONS:
            x, y = got["fp32"].get(k), got["int8"].get(k)
            delta[f"{k}_points"] = None if x is None or y is None else round(100 * (y - x), 2)
        rows.append({"bin": b, **got, "int8_minus_fp32": delta})
    return rows


def latency_section(
    fp32: Path, int8: Path, pairs: Path, root: Path | None, threads: int, num_pairs: int | None, repeats: int
) -> dict[str, Any]:
    """Interleaved profile of the INT8 bundle against the FP32 one, pairwise and streaming."""
    from dinoreg_edge.bench.profile import run_profile

    # the model's per-frame cost is what quantization changes: stream with the model on every frame
    # (tracking off; a tracked frame runs no subgraph), a keyframe and one frame per latency pair
    rep = run_profile(
        int8,
        pairs,
        threads=threads,
        stream=True,
        vs=fp32,
        repeats=repeats,
        num_pairs=num_pairs,
        pairs_root=root,
        stream_frames=(num_pairs or 3) + 1,
        tracking="off",
        vs_tracking="off",
    )

    def block(b: dict[str, Any]) -> dict[str, Any]:
        return {
            "end_to_end_ms_p50": b["end_to_end_ms"]["p50"],
            "stages_ms_p50": {k: v["p50"] for k, v in b["stages"].items()},
        }

    out = {"threads": threads, "pairs": rep["pairs"], "repeats": repeats}
    for mode, mine, theirs in (("pairwise", rep, rep["vs"]), ("stream", rep["stream"], rep["vs"]["stream"])):
        out[mode] = {
            "int8": block(mine),
            "fp32": block(theirs),
            "speedup": mine["speedup_p50"],
            "stage_speedup": mine["stage_speedup_p50"],
        }
    return out


def build_report(
    fp32: Path,
    int8: Path,
    pairs: Path | None = None,
    root: Path | None = None,
    bins: Sequence[str | None] = ("3DMatch", "3DLoMatch"),
    limit: int | None = None,
    threads: int = 2,
    latency_pairs: int | None = 3,
    repeats: int = 3,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The full report (see the module docstring); end-to-end and latency need ``pairs``."""
    manifest = json.loads((Path(int8) / "manifest.json").read_text())
    report: dict[str, Any] = {
        "fp32_bundle": str(fp32),
        "int8_bundle": str(int8),
        "subgraphs": subgraph_section(manifest),
    }
    if pairs is None:
        report["end_to_end"] = None
        report["latency"] = None
        report["note"] = "no evaluation pairs given (--eval-pairs): subgraph errors only"
        return report
    report["eval_pairs"] = str(pairs)
    report["end_to_end"] = end_to_end_section(Path(fp32), Path(int8), Path(pairs), root, bins, limit, threads, progress)
    if progress is not None:
        progress("latency: INT8 vs FP32, interleaved")
    report["latency"] = latency_section(Path(fp32), Path(int8), Path(pairs), root, threads, latency_pairs, repeats)
    return report


def render_report(report: dict[str, Any]):
    """Rich tables: subgraph errors, end-to-end metrics, latency."""
    from rich.console import Group
    from rich.table import Table

    sub = Table(title="INT8 vs FP32 per subgraph (held-back calibration frames)")
    for col in (
        "subgraph",
        "precision",
        "quantized",
        "kept float",
        "output",
        "cosine",
        "row cosine",
        "max abs err",
        "max rel err",
        "INT8 speedup",
    ):
        sub.add_column(col)
    for name, s in report["subgraphs"].items():
        t = s.get("timing")
        speed = "-" if not t else f"{t['speedup']:.2f}x"
        if not s["outputs"]:
            sub.add_row(name, s["precision"], "0", "all", s["why_float"][:60], "-", "-", "-", "-", speed)
        for out, e in s["outputs"].items():
            sub.add_row(
                name,
                s["precision"],
                str(s["quantized_nodes"]),
                str(len(s["excluded_nodes"])),
                out,
                f"{e['cosine']:.5f}",
                f"{e['row_cosine']:.5f}",
                f"{e['max_abs_error']:.3g}",
                f"{e['max_rel_error']:.3g}",
                speed,
            )
    parts = [sub]
    if report.get("end_to_end"):
        e2e = Table(title="end to end on the same pairs")
        for col in ("bin", "bundle", "n", "PIR %", "IR %", "FMR %", "RR %", "RRE med (deg)", "RTE med (m)", "ms/pair"):
            e2e.add_column(col)
        pct = lambda v: "-" if v is None else f"{100 * v:.1f}"  # noqa: E731
        num = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
        for row in report["end_to_end"]:
            for label in ("fp32", "int8"):
                m = row[label]
                e2e.add_row(
                    str(row["bin"] or "all"),
                    label,
                    str(m["n"]),
                    pct(m["PIR"]),
                    pct(m["IR"]),
                    pct(m["FMR"]),
                    pct(m["RR"]),
                    num(m["RRE_median_registered"], ".2f"),
                    num(m["RTE_median_registered"], ".3f"),
                    num(m["ms_per_pair"], ".0f"),
                )
            d = row["int8_minus_fp32"]
            e2e.add_row("", "INT8 - FP32 (points)", "", *(num(d[f"{k}_points"], "+.1f") for k in FRACTIONS), "", "", "")
        parts.append(e2e)
    if report.get("latency"):
        lat = Table(title=f"latency p50 (ms), {report['latency']['threads']} threads, bundles interleaved")
        for col in ("mode", "stage", "FP32", "INT8", "speedup"):
            lat.add_column(col)
        for mode in ("pairwise", "stream"):
            b = report["latency"][mode]
            for stage, v in b["int8"]["stages_ms_p50"].items():
                f = b["fp32"]["stages_ms_p50"].get(stage)
                s = b["stage_speedup"].get(stage)
                lat.add_row(
                    mode, stage, "-" if f is None else f"{f:.1f}", f"{v:.1f}", "-" if s is None else f"{s:.2f}x"
                )
            lat.add_row(
                mode,
                "[bold]end to end[/]",
                f"{b['fp32']['end_to_end_ms_p50']:.1f}",
                f"{b['int8']['end_to_end_ms_p50']:.1f}",
                f"[bold]{b['speedup']:.2f}x[/]",
            )
        parts.append(lat)
    return Group(*parts)
