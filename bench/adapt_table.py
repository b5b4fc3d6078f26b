"""The table of one adaptation measured by ``scripts/adapt_recipe.sh`` (docs/adapt.md).

    dinoreg-edge bench adapt-table OUT [--json-out F] [--plot F.png]

Reads what the recipe left in ``OUT``: ``eval/fpfh_icp.json`` and ``eval/bundles.json`` (``bench
registration`` on ``OUT/val.json``: the base bundle, ``OUT/adapted/bundle`` and ``OUT/true-poses/bundle``,
acceptance from the bundle, fallback off and classical) and both runs' ``adapt.json``. Prints, per
overlap bin, RR and fine RR (``core.metrics``) of every method on the same validation pairs, the
issue's targets for the adapted bundle (RR and fine RR >= FPFH + RANSAC + ICP's, RR within 3 points of
the true-pose upper bound; rates compared in pairs, like the release bar), the pseudo-pose ATE and
the time each ``adapt`` took. ``--plot`` draws RR and fine RR per bin as grouped bars.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from dinoreg_edge.bench.evaluate import read_runs
from dinoreg_edge.bench.scene_table import _at_least, _pct
from dinoreg_edge.errors import InputError

BINS = ("3DMatch", "3DLoMatch")
BUNDLE_RUNS = {"adapted": "adapted", "true-poses": "true poses (upper bound)"}
UPPER_BOUND_POINTS = 0.03


def _bundle_label(method: str, out: Path) -> str:
    """``base``, ``adapted`` or ``true poses (upper bound)``, + the fallback, of a bundle run's method."""
    found = re.match(r"bundle:(.*?) refine=", method)
    if found is None:
        raise InputError(f"{out / 'eval' / 'bundles.json'}: method {method!r} is not a bundle run")
    folder = Path(found.group(1)).resolve()
    name = next((label for sub, label in BUNDLE_RUNS.items() if folder == (out / sub / "bundle").resolve()), "base")
    return f"{name}, fallback {'classical' if 'fallback=classical' in method else 'off'}"


def _method_rows(out: Path) -> list[dict[str, Any]]:
    """One row per (method, bin): n, RR, fine RR, wrong poses returned ``ok``, ms per pair."""
    files = {"fpfh": out / "eval" / "fpfh_icp.json", "bundles": out / "eval" / "bundles.json"}
    for path in files.values():
        if not path.is_file():
            raise InputError(f"{path} not found: run scripts/adapt_recipe.sh to the end first")
    rows = []
    for kind, path in files.items():
        for run in read_runs(path):
            label = "FPFH + RANSAC + ICP" if kind == "fpfh" else _bundle_label(run["method"], out)
            stats = run.get("pair_mean", run)
            rows.append(
                {
                    "method": label,
                    "bin": run["bin"],
                    "n": run["n"],
                    "RR": stats["RR"],
                    "fine_RR": stats.get("pass"),
                    "ok_wrong": run.get("ok_wrong"),
                    "ms_per_pair": run.get("ms_per_pair"),
                }
            )
    return rows


def _row(rows: list[dict[str, Any]], method: str, bin_: str) -> dict[str, Any] | None:
    return next((r for r in rows if r["method"] == method and r["bin"] == bin_), None)


def targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The issue's targets per bin, for the adapted bundle with the fallback off and on."""
    cells = []
    for bin_ in BINS:
        fpfh = _row(rows, "FPFH + RANSAC + ICP", bin_)
        for fallback in ("off", "classical"):
            ours = _row(rows, f"adapted, fallback {fallback}", bin_)
            upper = _row(rows, f"true poses (upper bound), fallback {fallback}", bin_)
            if ours is None or fpfh is None:
                continue
            wanted = [("RR >= FPFH + RANSAC + ICP", ours["RR"], fpfh["RR"])]
            wanted.append(("fine RR >= FPFH + RANSAC + ICP", ours["fine_RR"], fpfh["fine_RR"]))
            if upper is not None:
                wanted.append(("RR >= upper bound - 3", ours["RR"], max(0.0, upper["RR"] - UPPER_BOUND_POINTS)))
            for criterion, value, target in wanted:
                cells.append(
                    {
                        "bin": bin_,
                        "fallback": fallback,
                        "criterion": criterion,
                        "value": value,
                        "target": target,
                        "pass": _at_least(value, target, ours["n"]),
                    }
                )
    return cells


def adapt_runs(out: Path) -> dict[str, Any]:
    """Per run (``adapted``, ``true-poses``): pose source and ATE, pairs, steps, seconds per step."""
    runs = {}
    for sub in BUNDLE_RUNS:
        path = out / sub / "adapt.json"
        if not path.is_file():
            continue
        state = json.loads(path.read_text())
        errors = (state.get("poses") or {}).get("errors") or {}
        runs[sub] = {
            "ate_tracked_m": (errors.get("tracked") or {}).get("ate_rmse_m"),
            "ate_optimised_m": (errors.get("optimised") or {}).get("ate_rmse_m"),
            "loops_kept": (state.get("poses") or {}).get("loops_kept"),
            "training_pairs": (state.get("pairs") or {}).get("train"),
            "steps": (state.get("training") or {}).get("steps"),
            "self_check_better": (state.get("self_check") or {}).get("better"),
            "seconds": state.get("seconds", {}),
            "minutes_total": round(sum(state.get("seconds", {}).values()) / 60.0, 1),
            "peak_rss_mb": state.get("peak_rss_mb"),
        }
    return runs


def markdown(rows: list[dict[str, Any]], cells: list[dict[str, Any]], runs: dict[str, Any]) -> str:
    lines = ["| bin | method | pairs | RR % | fine RR % | wrong `ok` | ms / pair |", "|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: BINS.index(r["bin"]) if r["bin"] in BINS else 9):
        ms = "–" if r["ms_per_pair"] is None else f"{r['ms_per_pair']:.0f}"
        lines.append(
            f"| {r['bin']} | {r['method']} | {r['n']} | {_pct(r['RR'])} | {_pct(r['fine_RR'])} | {r['ok_wrong']} | {ms} |"
        )
    lines += ["", "| bin | adapted, fallback | target | value % | target % | met |", "|---|---|---|---|---|---|"]
    for c in cells:
        lines.append(
            f"| {c['bin']} | {c['fallback']} | {c['criterion']} | {_pct(c['value'])} | {_pct(c['target'])} "
            f"| {'yes' if c['pass'] else '**no**'} |"
        )
    lines += [
        "",
        "| run | pose ATE tracked / optimised (cm) | steps | self-check better | minutes | peak RSS (MB) |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in runs.items():
        ate = " / ".join("–" if v is None else f"{100 * v:.2f}" for v in (r["ate_tracked_m"], r["ate_optimised_m"]))
        rss = "–" if r["peak_rss_mb"] is None else r["peak_rss_mb"]
        lines.append(f"| {name} | {ate} | {r['steps']} | {r['self_check_better']} | {r['minutes_total']} | {rss} |")
    return "\n".join(lines)


def plot(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    """RR and fine RR per bin, one bar per method (a PNG at ``path``)."""
    from dinoreg_edge.core.plotting import headless_pyplot

    plt = headless_pyplot()
    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), sharey=True)
    for ax, key, name in zip(axes, ("RR", "fine_RR"), ("RR", "fine RR")):
        for i, method in enumerate(methods):
            values = [100 * ((_row(rows, method, b) or {}).get(key) or 0.0) for b in BINS]
            xs = [j + (i - (len(methods) - 1) / 2) * 0.8 / len(methods) for j in range(len(BINS))]
            ax.bar(xs, values, width=0.8 / len(methods), label=method)
        ax.set_xticks(range(len(BINS)), ["30-70 % overlap", "10-30 % overlap"])
        ax.set_title(name)
        ax.set_ylim(0, 105)
    axes[0].set_ylabel("% of validation pairs")
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.14, 1, 1))  # room below the plots for the legend, which would hide bars
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def adapt_table(out: Path, json_out: Path | None = None, plot_to: Path | None = None) -> dict[str, Any]:
    """Print the JSON document and the markdown tables of the recipe's results in ``out``."""
    rows = _method_rows(out)
    doc = {"rows": rows, "targets": targets(rows), "adapt": adapt_runs(out)}
    print(json.dumps(doc))
    print(markdown(rows, doc["targets"], doc["adapt"]))
    if json_out is not None:
        Path(json_out).write_text(json.dumps(doc, indent=1) + "\n")
    if plot_to is not None:
        plot(rows, Path(plot_to), f"adapt on {out.name}: validation pairs")
    return doc
