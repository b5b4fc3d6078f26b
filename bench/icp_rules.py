"""Which ICP refinement rule gives the sharper pose: the first one (fine points, kept only with at
least LGR's learned support) or the runtime's (dense clouds, learned support as a veto).

    dinoreg-edge bench icp-rules PAIRS [PAIRS ...] --bundle models/default-int8 --root DATA \
        [--per-file 40] [--threads 2] [--json-out out.json]

For every binned pair (``--per-file`` spread evenly over each file) it registers once with the
runtime (``refine='icp'``: LGR, then the runtime rule) and applies the first rule to the same LGR
pose and correspondences. Per scene and bin it prints RR (RMSE < 0.2 m), fine RR (RRE < 2 deg and
RTE < 5 cm) and median RRE / RTE for LGR alone, the first rule and the runtime rule, and how often
each rule kept its ICP pose. Ground truth: the pairs file's T.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.bench.common import moved_to_cli
from dinoreg_edge.core.metrics import (
    is_registered,
    passes,
    registration_rmse,
    rmse_source_cloud,
    rotation_translation_error,
)
from dinoreg_edge.core.threads import pin_threads
from dinoreg_edge.data.pairs import load_pairs, read_pair
from dinoreg_edge.runtime.icp import IcpSettings, IcpTarget, refine_with_icp

RULES = ("lgr", "first_rule", "runtime_rule")


def _scene(name: str) -> str:
    scene = name.split(":")[0]
    return "apc-shelf" if scene.startswith("seq-") else scene


def evaluate(
    pairs_files: list[Path], bundle: Path, root: Path | None, per_file: int, threads: int
) -> list[dict[str, Any]]:
    from dinoreg_edge.runtime.pipeline import Registrar

    reg = Registrar(bundle, threads=threads, refine="icp")
    first = IcpSettings.for_model(reg.spec.acceptance_radius, reg.spec.positive_radius)
    rows = []
    for path in pairs_files:
        doc = load_pairs(path, root)
        binned = [p for p in doc.pairs if p.bin is not None]
        picks = sorted({int(round(k)) for k in np.linspace(0, len(binned) - 1, min(per_file, len(binned)))})
        for k in picks:
            spec = binned[k]
            pair = read_pair(spec)
            ref = reg.prepare_rgbd(pair.ref_color, pair.ref_depth, pair.K)
            src = reg.prepare_rgbd(pair.src_color, pair.src_depth, pair.K)
            result = reg.register(ref, src)
            row: dict[str, Any] = {"pair": spec.name, "scene": _scene(spec.name), "bin": spec.bin, "ok": result.ok}
            if result.ok:
                old = refine_with_icp(
                    IcpTarget.build(ref.fine_points_m, first.distances_m[0], threads),
                    src.fine_points_m,
                    result.T_lgr,
                    result.ref_points,
                    result.src_points,
                    first,
                    threads,
                )
                poses = {"lgr": result.T_lgr, "first_rule": old.T, "runtime_rule": result.T}
                row["kept"] = {"first_rule": old.accepted, "runtime_rule": bool(result.refinement["accepted"])}
                cloud = rmse_source_cloud(pair.src_depth, pair.K)
                for rule, T in poses.items():
                    rre, rte = rotation_translation_error(T, spec.T)
                    row[rule] = {
                        "RRE": float(rre),
                        "RTE": float(rte),
                        "RMSE": float(registration_rmse(cloud, T, spec.T)),
                    }
            rows.append(row)
    return rows


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[(r["scene"], r["bin"])].append(r)
    out = []
    for (scene, bin_), rs in sorted(groups.items()):
        entry: dict[str, Any] = {"scene": scene, "bin": bin_, "n": len(rs)}
        for rule in RULES:
            got = [r[rule] for r in rs if r["ok"]]
            reg = [g for g in got if is_registered(g["RMSE"])]
            entry[rule] = {
                "RR": len(reg) / len(rs),
                "fine_RR": sum(passes(g["RRE"], g["RTE"]) for g in got) / len(rs),
                "RRE_median": float(np.median([g["RRE"] for g in reg])) if reg else None,
                "RTE_median": float(np.median([g["RTE"] for g in reg])) if reg else None,
            }
        for rule in RULES[1:]:
            entry[f"{rule}_kept"] = sum(r["kept"][rule] for r in rs if r["ok"])
        out.append(entry)
    return out


def table(summary: list[dict[str, Any]]) -> str:
    lines = [
        "| scene | bin | pairs | "
        + " | ".join(f"{r}: RR / fine RR % (RRE, RTE med)" for r in RULES)
        + " | ICP kept (first / runtime rule) |",
        "|" + "---|" * (4 + len(RULES)),
    ]
    for e in summary:
        cells = []
        for rule in RULES:
            m = e[rule]
            med = "–" if m["RRE_median"] is None else f"{m['RRE_median']:.2f} deg, {m['RTE_median']:.3f} m"
            cells.append(f"{100 * m['RR']:.0f} / {100 * m['fine_RR']:.0f} ({med})")
        lines.append(
            f"| {e['scene']} | {e['bin']} | {e['n']} | "
            + " | ".join(cells)
            + f" | {e['first_rule_kept']} / {e['runtime_rule_kept']} |"
        )
    return "\n".join(lines)


def compare_icp_rules(
    pairs_files: list[Path],
    bundle: Path,
    root: Path | None = None,
    per_file: int = 40,
    threads: int = 2,
    json_out: Path | None = None,
) -> dict[str, Any]:
    """Register the pairs, apply both rules, print the summary (JSON) and its table; ``json_out`` adds every pair's row."""
    pin_threads(threads)
    rows = evaluate(pairs_files, bundle, root, per_file, threads)
    summary = summarise(rows)
    print(json.dumps({"summary": summary}))
    print(table(summary))
    if json_out is not None:
        json_out.write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))
    return {"summary": summary, "rows": rows}


if __name__ == "__main__":
    moved_to_cli("icp-rules")
