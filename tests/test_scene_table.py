"""The recipe's per-scene table, the adaptation table and the ICP-rule comparison: what they read and how they count."""

from __future__ import annotations

import json

import pytest

from dinoreg_edge.bench import adapt_table, icp_rules, scene_table
from dinoreg_edge.errors import InputError


def _bench(path, rows):
    path.write_text(
        json.dumps(
            {
                "runs": [
                    {
                        "method": m,
                        "bin": b,
                        "n": n,
                        "pair_mean": {"RR": rr, "pass": p, "RRE_median_registered": 1.0, "RTE_median_registered": 0.02},
                    }
                    for m, b, n, rr, p in rows
                ]
            }
        )
    )


def test_scene_table_marks_unseen_scenes_and_pairs_each_row_with_the_baseline(tmp_path):
    run, base = tmp_path / "no-tum", tmp_path / "baselines"
    (run / "eval").mkdir(parents=True)
    base.mkdir()
    (run / "fold.txt").write_text("redkitchen apc\n")
    _bench(
        run / "eval" / "tum.json",
        [("bundle:x refine=icp", "3DMatch", 10, 0.9, 0.6), ("bundle:x refine=none", "3DMatch", 10, 0.8, 0.4)],
    )
    _bench(run / "eval" / "redkitchen.json", [("bundle:x refine=icp", "3DLoMatch", 4, 1.0, 0.25)])
    _bench(base / "tum.json", [("baseline:fpfh_icp", "3DMatch", 10, 0.7, 0.5)])
    rows = scene_table.scene_rows(run, base)
    by = {(r["scene"], r["bin"]): r for r in rows}
    assert set(by) == {("tum", "3DMatch"), ("redkitchen", "3DLoMatch")}
    tum = by[("tum", "3DMatch")]
    assert not tum["seen"] and tum["RR_icp"] == 0.9 and tum["fine_lgr"] == 0.4 and tum["RR_fpfh_icp"] == 0.7
    assert by[("redkitchen", "3DLoMatch")]["seen"] and by[("redkitchen", "3DLoMatch")]["RR_fpfh_icp"] is None
    text = scene_table.markdown(rows)
    assert "| no-tum | tum | **no** | 3DMatch | 10 | 90.0 | 60.0 | 80.0 | 40.0 | 70.0 | 50.0 |" in text
    (run / "fold.txt").unlink()
    with pytest.raises(InputError, match="fold.txt"):
        scene_table.scene_rows(run, base)


def test_adapt_table_names_each_bundle_by_its_folder_and_checks_the_targets_in_pairs(tmp_path):
    (tmp_path / "eval").mkdir()
    adapted, upper = tmp_path / "adapted" / "bundle", tmp_path / "true-poses" / "bundle"
    _bench(tmp_path / "eval" / "fpfh_icp.json", [("baseline:fpfh_icp", "3DMatch", 20, 0.9, 0.5)])
    _bench(
        tmp_path / "eval" / "bundles.json",
        [
            ("bundle:models/base refine=icp acceptance=bundle", "3DMatch", 20, 0.8, 0.4),
            (f"bundle:{adapted} refine=icp acceptance=bundle", "3DMatch", 20, 0.9, 0.45),
            (f"bundle:{adapted} refine=icp acceptance=bundle fallback=classical", "3DMatch", 20, 0.95, 0.5),
            (f"bundle:{upper} refine=icp acceptance=bundle", "3DMatch", 20, 1.0, 0.6),
        ],
    )
    for sub, ate in (("adapted", 0.011), ("true-poses", None)):
        errors = None if ate is None else {"tracked": {"ate_rmse_m": 0.02}, "optimised": {"ate_rmse_m": ate}}
        (tmp_path / sub).mkdir(exist_ok=True)
        (tmp_path / sub / "adapt.json").write_text(
            json.dumps({"poses": {"errors": errors}, "training": {"steps": 7}, "seconds": {"a": 60.0, "b": 30.0}})
        )
    doc = adapt_table.adapt_table(tmp_path, json_out=tmp_path / "t.json", plot_to=tmp_path / "t.png")
    methods = {r["method"] for r in doc["rows"]}
    assert methods == {
        "FPFH + RANSAC + ICP",
        "base, fallback off",
        "adapted, fallback off",
        "adapted, fallback classical",
        "true poses (upper bound), fallback off",
    }
    met = {(c["fallback"], c["criterion"]): c["pass"] for c in doc["targets"]}
    # 18/20 registered = FPFH's 18/20; fine 9/20 < 10/20; 18/20 < (100 - 3) % of 20 = 19.4 -> 19 pairs
    assert met[("off", "RR >= FPFH + RANSAC + ICP")] and not met[("off", "fine RR >= FPFH + RANSAC + ICP")]
    assert not met[("off", "RR >= upper bound - 3")]
    assert met[("classical", "fine RR >= FPFH + RANSAC + ICP")] and ("classical", "RR >= upper bound - 3") not in met
    assert doc["adapt"]["adapted"]["ate_optimised_m"] == 0.011 and doc["adapt"]["adapted"]["minutes_total"] == 1.5
    assert json.loads((tmp_path / "t.json").read_text())["targets"] == doc["targets"]
    assert "| adapted | 2.00 / 1.10 | 7 | None | 1.5 | – |" in adapt_table.markdown(
        doc["rows"], doc["targets"], doc["adapt"]
    )
    assert (tmp_path / "t.png").read_bytes()[:4] == b"\x89PNG"
    (tmp_path / "eval" / "bundles.json").unlink()
    with pytest.raises(InputError, match="bundles.json not found"):
        adapt_table.adapt_table(tmp_path)


def test_icp_rule_summary_counts_failures_as_not_registered():
    good = {"RRE": 1.0, "RTE": 0.01, "RMSE": 0.02}
    coarse = {"RRE": 3.0, "RTE": 0.01, "RMSE": 0.05}
    rows = [
        {
            "scene": "s",
            "bin": "3DMatch",
            "ok": True,
            "lgr": coarse,
            "first_rule": coarse,
            "runtime_rule": good,
            "kept": {"first_rule": False, "runtime_rule": True},
        },
        {"scene": "s", "bin": "3DMatch", "ok": False},
    ]
    (entry,) = icp_rules.summarise(rows)
    assert entry["n"] == 2
    assert entry["lgr"]["RR"] == 0.5 and entry["lgr"]["fine_RR"] == 0.0
    assert entry["runtime_rule"]["fine_RR"] == 0.5 and entry["runtime_rule"]["RRE_median"] == 1.0
    assert entry["first_rule_kept"] == 0 and entry["runtime_rule_kept"] == 1
    assert "| s | 3DMatch | 2 | 50 / 0 (3.00 deg, 0.010 m)" in icp_rules.table([entry])


def test_release_bar_cells_compare_pair_counts():
    rows = [
        {
            "run": "r",
            "scene": "tum",
            "bin": "3DMatch",
            "n": 132,
            "RR_icp": 130 / 132,
            "fine_icp": 1.0,
            "RR_fpfh_icp": 1.0,
            "fine_fpfh_icp": 1.0,
        },
        {
            "run": "r",
            "scene": "apc",
            "bin": "3DLoMatch",
            "n": 18,
            "RR_icp": 4 / 18,
            "fine_icp": 0.0,
            "RR_fpfh_icp": 2 / 18,
            "fine_fpfh_icp": 0.0,
        },
    ]
    cells = {(c["scene"], c["criterion"]): c for c in scene_table.release_bar(rows)}
    assert not cells[("tum", "RR")]["pass"] and cells[("tum", "RR")]["target"] == 1.0  # 100 + 5 capped at 100
    assert cells[("tum", "fine RR")]["pass"]
    assert cells[("apc", "RR")]["pass"] and cells[("apc", "RR")]["target"] == pytest.approx(
        4 / 18
    )  # 2 x base, met exactly
    assert cells[("apc", "fine RR")]["pass"]  # 0 >= 0


def test_leave_one_out_cells_only_for_folds_that_leave_one_scene_out(tmp_path):
    base = tmp_path / "baselines"
    base.mkdir()
    _bench(base / "apc.json", [("baseline:fpfh_icp", "3DMatch", 10, 0.6, 0.2)])
    runs = {}
    for name, fold in (("no-apc", "redkitchen tum"), ("one-scene", "redkitchen"), ("all", "redkitchen tum apc")):
        run = tmp_path / name
        (run / "eval").mkdir(parents=True)
        (run / "fold.txt").write_text(fold + "\n")
        _bench(run / "eval" / "apc.json", [("bundle:x refine=icp", "3DMatch", 10, 0.5, 0.1)])
        runs[name] = scene_table.scene_rows(run, base)
    (cell,) = scene_table.leave_one_out(runs["no-apc"])
    assert cell["scene"] == "apc" and cell["target"] == 0.6 and not cell["pass"]  # 5 of 10 pairs < 6 of 10
    assert scene_table.leave_one_out(runs["one-scene"]) == []  # unseen, but not a leave-one-out fold
    assert scene_table.leave_one_out(runs["all"]) == []


def test_scene_table_command_reports_a_run_without_fold_txt_in_one_line(tmp_path):
    from typer.testing import CliRunner

    from dinoreg_edge.cli import app

    result = CliRunner().invoke(
        app, ["bench", "scene-table", "--run", str(tmp_path / "nowhere"), "--baselines", str(tmp_path)]
    )
    assert result.exit_code == 2
    err = result.stderr
    assert err.startswith("error: ") and "fold.txt not found" in err and len(err.splitlines()) == 1
