"""The per-scene table of a training recipe's runs beside the classical pipeline (models/README.md).

    dinoreg-edge bench scene-table --run RUN [--run RUN2 ...] --baselines BASE [--json-out F]

Reads each run's ``RUN/eval/<scene>.json`` and the baselines' ``BASE/<scene>.json`` (both written
by ``dinoreg-edge bench registration`` through ``scripts/evaluate_recipe.sh``) and prints, per scene and
overlap bin, RR (RMSE < 0.2 m) and fine RR (RRE < 2 deg and RTE < 5 cm: ``core.metrics.passes``)
of the run's bundle with and without the ICP refinement, next to Open3D FPFH + RANSAC + ICP on the
same pairs. A run's ``fold.txt`` names the scenes it trained on, so each row says whether the scene was
seen or unseen. All rates are over every pair of the bin (failures count as
not registered). Below the table: the release bar's cells 1-3 per run, and item 4 (unseen RR >=
FPFH + RANSAC + ICP's) for each leave-one-scene-out fold (a run trained on all scenes but one).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from dinoreg_edge.bench.common import moved_to_cli
from dinoreg_edge.bench.evaluate import read_runs
from dinoreg_edge.errors import InputError

SCENES = ("redkitchen", "tum", "apc")
BINS = ("3DMatch", "3DLoMatch")


def _runs(path: Path) -> dict[tuple[str, str], dict[str, Any]]:
    """(method, bin) -> the bench run's pair-averaged metrics (a ``{"runs": [...]}`` file or an old flat one)."""
    return {(r["method"], r["bin"]): {**r.get("pair_mean", r), "n": r["n"]} for r in read_runs(path)}


def _pick(runs: dict[tuple[str, str], dict[str, Any]], needle: str, bin_: str, *also: str) -> dict[str, Any] | None:
    """The first run of ``bin_`` whose method names ``needle`` (or one of ``also``, older spellings)."""
    for n in (needle, *also):
        for (method, b), row in runs.items():
            if b == bin_ and n in method:
                return row
    return None


def _used_scenes(run: Path) -> set[str]:
    """Scenes the run trained on: ``RUN/fold.txt`` (written by ``scripts/train_recipe.sh``)."""
    path = run / "fold.txt"
    if not path.is_file():
        raise InputError(
            f"{path} not found: the run's training scenes are unknown (a scripts/train_recipe.sh run writes it)"
        )
    return set(path.read_text().split())


def scene_rows(run: Path, baselines: Path) -> list[dict[str, Any]]:
    """One row per (scene, bin) of a run, with the baseline's numbers on the same pairs."""
    seen = _used_scenes(run)
    rows = []
    for scene in SCENES:
        ours_path, base_path = run / "eval" / f"{scene}.json", baselines / f"{scene}.json"
        if not ours_path.is_file():
            continue
        ours = _runs(ours_path)
        base = _runs(base_path) if base_path.is_file() else {}
        for bin_ in BINS:
            icp, none, fpfh = (
                _pick(ours, "refine=icp", bin_),
                _pick(ours, "refine=off", bin_, "refine=none"),  # 'none': results written before 'off'
                _pick(base, "fpfh_icp", bin_),
            )
            if icp is None:
                continue
            rows.append(
                {
                    "run": run.name,
                    "scene": scene,
                    "seen": scene in seen,
                    "bin": bin_,
                    "n": icp["n"],
                    # a leave-one-scene-out fold trains on all scenes but one: its unseen rows are bar item 4
                    "fold_unseen": scene not in seen and len(seen & set(SCENES)) == len(SCENES) - 1,
                    "RR_icp": icp["RR"],
                    "fine_icp": icp.get("pass"),
                    "RR_lgr": None if none is None else none["RR"],
                    "fine_lgr": None if none is None else none.get("pass"),
                    "RR_fpfh_icp": None if fpfh is None else fpfh["RR"],
                    "fine_fpfh_icp": None if fpfh is None else fpfh.get("pass"),
                    "RRE_icp": icp.get("RRE_median_registered"),
                    "RTE_icp": icp.get("RTE_median_registered"),
                    "RRE_fpfh_icp": None if fpfh is None else fpfh.get("RRE_median_registered"),
                    "RTE_fpfh_icp": None if fpfh is None else fpfh.get("RTE_median_registered"),
                }
            )
    return rows


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.1f}"


def _num(v: float | None, digits: int) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def markdown(rows: list[dict[str, Any]]) -> str:
    head = (
        "| run | scene | seen in training | bin | pairs | RR % | fine RR % | RR % (LGR only) | fine RR % (LGR only) "
        "| FPFH+ICP RR % | FPFH+ICP fine RR % | RRE / RTE med (deg / m) | FPFH+ICP RRE / RTE med |"
    )
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        lines.append(
            f"| {r['run']} | {r['scene']} | {'yes' if r['seen'] else '**no**'} | {r['bin']} | {r['n']} | {_pct(r['RR_icp'])} "
            f"| {_pct(r['fine_icp'])} | {_pct(r['RR_lgr'])} | {_pct(r['fine_lgr'])} | {_pct(r['RR_fpfh_icp'])} "
            f"| {_pct(r['fine_fpfh_icp'])} | {_num(r['RRE_icp'], 2)} / {_num(r['RTE_icp'], 3)} "
            f"| {_num(r['RRE_fpfh_icp'], 2)} / {_num(r['RTE_fpfh_icp'], 3)} |"
        )
    return "\n".join(lines)


def _at_least(value: float, target: float, n: int) -> bool:
    """Whether a rate over ``n`` pairs meets a target, compared in pairs (95.5 % of 132 pairs is 126
    pairs, and a target of 100 % needs all 132), not in rounded percentages."""
    return round(value * n) >= round(target * n - 1e-9)


def release_bar(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The release bar's cells 1-3 (models/README.md, *Multi-scene recipe*) for each run's rows.

    1: RR (30-70 %) >= min(100 %, FPFH + RANSAC + ICP + 5 points); 2: RR (10-30 %) >= min(100 %,
    2 x FPFH + RANSAC + ICP); 3: fine RR >= FPFH + RANSAC + ICP's, both bins. Rates are compared
    in pairs (not rounded percentages).
    """
    cells = []
    for r in rows:
        base_rr, base_fine = r["RR_fpfh_icp"], r["fine_fpfh_icp"]
        if base_rr is None or base_fine is None:
            continue
        n = r["n"]
        target = min(1.0, base_rr + 0.05) if r["bin"] == "3DMatch" else min(1.0, 2.0 * base_rr)
        cells.append(
            {
                "run": r["run"],
                "scene": r["scene"],
                "bin": r["bin"],
                "criterion": "RR",
                "value": r["RR_icp"],
                "target": target,
                "pass": _at_least(r["RR_icp"], target, n),
            }
        )
        cells.append(
            {
                "run": r["run"],
                "scene": r["scene"],
                "bin": r["bin"],
                "criterion": "fine RR",
                "value": r["fine_icp"],
                "target": base_fine,
                "pass": _at_least(r["fine_icp"], base_fine, n),
            }
        )
    return cells


def leave_one_out(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The release bar's item 4: on each leave-one-scene-out fold, RR on the unseen scene >= FPFH +
    RANSAC + ICP's on the same pairs, per bin (compared in pairs, like ``release_bar``)."""
    cells = []
    for r in rows:
        if not r.get("fold_unseen") or r["RR_fpfh_icp"] is None:
            continue
        cells.append(
            {
                "run": r["run"],
                "scene": r["scene"],
                "bin": r["bin"],
                "criterion": "unseen RR",
                "value": r["RR_icp"],
                "target": r["RR_fpfh_icp"],
                "pass": _at_least(r["RR_icp"], r["RR_fpfh_icp"], r["n"]),
            }
        )
    return cells


def scene_table(runs: list[Path], baselines: Path, json_out: Path | None = None) -> dict[str, Any]:
    """Print the table of ``runs`` beside the ``baselines`` (JSON first), the release bar and item 4."""
    rows = [row for run in runs for row in scene_rows(run, baselines)]
    if not rows:
        raise InputError("no evaluated scene found (RUN/eval/<scene>.json): run scripts/evaluate_recipe.sh first")
    cells, unseen = release_bar(rows), leave_one_out(rows)
    doc = {"rows": rows, "release_bar": cells, "leave_one_out": unseen}
    print(json.dumps(doc))
    print(markdown(rows))
    print()
    print("| run | release-bar cells met (items 1-3) | failed cells |")
    print("|---|---|---|")
    for run in dict.fromkeys(c["run"] for c in cells):
        mine = [c for c in cells if c["run"] == run]
        failed = ", ".join(
            f"{c['scene']} {c['bin']} {c['criterion']} {100 * c['value']:.1f} < {100 * c['target']:.1f}"
            for c in mine
            if not c["pass"]
        )
        print(f"| {run} | {sum(c['pass'] for c in mine)} / {len(mine)} | {failed or 'none'} |")
    if unseen:
        print()
        print("| fold | unseen scene | bin | RR % | FPFH+ICP RR % | item 4 |")
        print("|---|---|---|---|---|---|")
        for c in unseen:
            print(
                f"| {c['run']} | {c['scene']} | {c['bin']} | {100 * c['value']:.1f} | {100 * c['target']:.1f} "
                f"| {'met' if c['pass'] else '**not met**'} |"
            )
    if json_out is not None:
        json_out.write_text(json.dumps(doc, indent=1))
    return doc


if __name__ == "__main__":
    moved_to_cli("scene-table")
