"""The committed trained default (models/default-int8) on the demo's own synthetic pairs: the M5 acceptance
(every pair RRE < 2 deg, RTE < 5 cm) as a test, and what the LGR estimate alone reaches (``--refine off``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from dinoreg_edge.app import demo as demo_module
from dinoreg_edge.cli import app


def _demo(tmp_path, *args) -> tuple[int, dict]:
    result = CliRunner().invoke(app, ["demo", "--json", "--figure", str(tmp_path / "demo.png"), *args])
    assert result.exit_code in (0, 1), result.output
    return result.exit_code, json.loads(result.stdout)


@pytest.fixture(scope="module")
def default_bundle():
    if not (demo_module.DEFAULT_BUNDLE / "manifest.json").is_file():
        pytest.skip(f"the trained default bundle is absent ({demo_module.DEFAULT_BUNDLE})")
    return demo_module.DEFAULT_BUNDLE


def test_default_bundle_passes_every_demo_pair(default_bundle, tmp_path):
    code, summary = _demo(tmp_path)
    assert summary["bundle"] == str(default_bundle) and summary["random_weights"] is False
    assert summary["refine"] == "icp"
    bad = [(r["name"], round(r["RRE"], 2), round(r["RTE"], 3)) for r in summary["pairs"] if not r["passed"]]
    assert not bad and code == 0, f"demo pairs over 2 deg / 5 cm: {bad}"
    for r in summary["pairs"]:
        assert r["refinement"]["method"] == "icp"
        if not r["refinement"]["accepted"]:
            assert (r["RRE"], r["RTE"]) == (r["RRE_lgr"], r["RTE_lgr"])


def test_refine_off_reports_the_lgr_estimate(default_bundle, tmp_path):
    _, summary = _demo(tmp_path, "--refine", "off", "--count", "2")
    assert summary["refine"] == "off" and len(summary["pairs"]) == 2
    for r in summary["pairs"]:
        assert r["refinement"] is None and "icp" not in r["timings_ms"]
        assert r["registered"] == (r["RMSE"] < 0.2)  # RR, core.metrics.is_registered
    # LGR alone: pair 0's pose is pulled off by one ambiguous shape (18 deg measured), which is what
    # the verified ICP corrects (test_default_bundle_passes_every_demo_pair). The bundle's acceptance
    # rule refuses that wrong estimate: 'failed', and it is kept as T_lgr only.
    first, second = summary["pairs"]
    assert first["status"] == "failed" and first["reason"].startswith("not accepted") and not first["registered"]
    assert first["RRE_lgr"] > 5.0 and first["T"] == np.eye(4).tolist()
    assert summary["acceptance"] == "bundle"
    # pair 1's LGR estimate is right (2.0 deg, RMSE < 0.2 m); whether the rule accepts it, only the
    # rule decides (a refusal names the rule)
    assert second["status"] == "ok" or second["reason"].startswith("not accepted")
    # with the rule off, both estimates come back 'ok' as LGR found them: pair 1 registered, pair 0 not
    _, unchecked = _demo(tmp_path, "--refine", "off", "--count", "2", "--acceptance", "off")
    wrong, right = unchecked["pairs"]
    assert unchecked["acceptance"] == "off" and wrong["status"] == right["status"] == "ok"
    assert wrong["RRE"] == first["RRE_lgr"] and not wrong["registered"]
    assert (
        right["registered"]
        and right["RRE"] < 3.0
        and (right["RRE"], right["RTE"]) == (right["RRE_lgr"], right["RTE_lgr"])
    )


def test_bad_refine_mode_is_one_line_exit_2(tmp_path):
    result = CliRunner().invoke(app, ["demo", "--refine", "fast", "--figure", str(tmp_path / "x.png")])
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines()[-1].startswith("error: refine: expected one of icp, off")
