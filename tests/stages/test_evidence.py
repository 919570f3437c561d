"""Issue 15 items 4 and 5: the fusion's marginal gain apart from the calibration's, and the
paper's own metrics beside Tables 4-6 (aggregation, campaign page, campaign-summary.json)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.report import aggregate as agg_mod
from fusionctl.report.synthetic import write_synthetic_campaign

ROLES = agg_mod.estimator_roles([("rpd", "rpd", "none"), ("fk-nominal", "fk", "none"),
                                 ("fk-calibrated", "fk", "fit"), ("ekf-paper", "ekf", "none"),
                                 ("ekf-elastic", "ekf-elastic", "fit"), ("complementary", "complementary", None)])


def _doc(vals: dict[str, float]) -> dict:
    est = {}
    for name, v in vals.items():
        axes = {a: {"rmse_m": v, "maxae_m": 3 * v, "std_m": v / 2, "mean_m": 0.0} for a in ("x", "y", "z", "3d")}
        est[name] = {"axes": axes, "axes_nominal_registration": {a: dict(s, rmse_m=2 * v) for a, s in axes.items()}}
    return {"registration": {"mode": "calibration-run"}, "estimators": est}


# per repetition: rpd, fk-nominal, fk-calibrated, ekf-paper, ekf-elastic (m)
REPS = [(400e-6, 420e-6, 50e-6, 380e-6, 45e-6),
        (410e-6, 405e-6, 56e-6, 400e-6, 49e-6),
        (390e-6, 430e-6, 53e-6, 395e-6, 55e-6)]
NAMES = ("rpd", "fk-nominal", "fk-calibrated", "ekf-paper", "ekf-elastic")


def _agg():
    entries = [("triangle", 150.0, i + 1, f"tri-{i}", _doc(dict(zip(NAMES, r)))) for i, r in enumerate(REPS)]
    return agg_mod.aggregate(entries)


def _row(block, kind, est, axis, metric):
    return next(r for r in block["rows"] if (r["kind"], r["estimator"], r["axis"], r["metric"]) == (kind, est, axis, metric))


def test_roles_follow_the_pipeline_and_rpd_is_always_nominal():
    assert ROLES["rpd"].model == "nominal" and not ROLES["rpd"].fused
    assert ROLES["complementary"].model == "nominal" and ROLES["complementary"].fused   # run.toml's: no calibration
    assert ROLES["ekf-elastic"].model == "fit" and ROLES["ekf-paper"].model == "nominal"
    guessed = agg_mod.default_roles(["rpd", "fk-nominal", "fk-calibrated", "ekf-paper", "ekf-elastic", "mine"])
    assert {k: (v.plugin, v.model) for k, v in guessed.items()} == {
        "rpd": ("rpd", "nominal"), "fk-nominal": ("fk", "nominal"), "fk-calibrated": ("fk", "fit"),
        "ekf-paper": ("ekf", "nominal"), "ekf-elastic": ("ekf-elastic", "fit")}


def test_marginal_gain_is_paired_against_the_best_plain_estimator_on_the_same_model():
    blocks = agg_mod.attribution(_agg(), ROLES)
    tracker = next(b for b in blocks if b["reference"] == "tracker")
    r = np.array(REPS)
    rpd, fkn, fkc, ekfp, ekfe = r.T
    # nominal model: the best plain estimator by mean RMSE is rpd (400 < 418.3 um)
    assert rpd.mean() < fkn.mean()
    cal = _row(tracker, "calibration", "fk-calibrated", "x", "rmse_m")
    assert cal["baseline"] == "rpd" and cal["n"] == 3
    assert cal["delta_m"] == pytest.approx(np.mean(rpd - fkc))
    assert cal["delta_std_m"] == pytest.approx(np.std(rpd - fkc, ddof=1))
    assert cal["percent"] == pytest.approx(np.mean(100 * (rpd - fkc) / rpd))
    fused = _row(tracker, "fusion", "ekf-elastic", "3d", "rmse_m")
    assert fused["baseline"] == "fk-calibrated" and fused["model"] == "fit"
    assert fused["delta_m"] == pytest.approx(np.mean(fkc - ekfe))
    assert fused["percent_std"] == pytest.approx(np.std(100 * (fkc - ekfe) / fkc, ddof=1))
    paper = _row(tracker, "fusion", "ekf-paper", "y", "std_m")
    assert paper["baseline"] == "rpd" and paper["delta_m"] == pytest.approx(np.mean(rpd - ekfp) / 2)
    # the nominal-model registration's scores are attributed on their own
    nominal = next(b for b in blocks if b["reference"] == "tracker-nominal-registration")
    assert _row(nominal, "fusion", "ekf-elastic", "x", "rmse_m")["delta_m"] == pytest.approx(2 * np.mean(fkc - ekfe))


def test_the_paper_comparison_carries_table_4_and_our_table_3_metrics():
    comp = agg_mod.paper_comparison(_agg())
    (block,) = comp
    assert block["table"] == "Table 4" and block["group"] == "triangle@150"
    ekf_y = next(r for r in block["rows"] if r["estimator"] == "ekf-paper" and r["axis"] == "y")
    assert ekf_y["paper_std_m"] == pytest.approx(53.33e-6)
    ekfp = np.array(REPS)[:, 3]
    assert ekf_y["std_m"]["mean_m"] == pytest.approx(ekfp.mean() / 2)
    assert ekf_y["maxae_m"]["std_m"] == pytest.approx(np.std(3 * ekfp, ddof=1))
    rpd_x = next(r for r in block["rows"] if r["estimator"] == "rpd" and r["axis"] == "x")
    assert rpd_x["paper_std_m"] == pytest.approx(52.82e-6) and rpd_x["paper_estimator"] == "RPD"


def test_campaign_report_and_summary_show_the_gains_and_the_paper(tmp_path):
    write_synthetic_campaign(tmp_path, groups=(("triangle", 150.0),), reps=2)
    (tmp_path / "pipeline.toml").write_text(
        'name = "t"\n[[estimators]]\nname = "rpd"\n[[estimators]]\nname = "fk"\ncalibration = "none"\n'
        '[[estimators]]\nname = "ekf"\ncalibration = "none"\n')
    res = CliRunner().invoke(cli, ["report", str(tmp_path), "--runs", "none"])
    assert res.exit_code == 0, res.output
    html = (tmp_path / "report" / "index.html").read_text(encoding="utf-8")
    assert 'id="gains"' in html and 'id="paper"' in html
    assert 'data-kind="fusion" data-estimator="ekf"' in html
    assert "53.33" in html and "52.82" in html            # Table 4 at 150 mm/s beside ours
    docs = [json.loads((tmp_path / f"triangle-150-rep{r}" / "evaluation" / "metrics.json").read_text())
            for r in (1, 2)]
    rpd = np.array([d["estimators"]["rpd"]["axes"]["x"]["std_m"] for d in docs])
    fk = np.array([d["estimators"]["fk"]["axes"]["x"]["std_m"] for d in docs])
    ekf = np.array([d["estimators"]["ekf"]["axes"]["x"]["std_m"] for d in docs])
    base = rpd if rpd.mean() <= fk.mean() else fk
    from fusionctl.report.render import fmt_um
    assert f'{fmt_um(np.mean(base - ekf))} ± {fmt_um(np.std(base - ekf, ddof=1))}' in html


def test_campaign_summary_json_carries_the_attribution_and_the_paper(tmp_path):
    from fusionctl.campaign.summary import Summary, write_summary

    write_synthetic_campaign(tmp_path, groups=(("triangle", 150.0),), reps=2)
    runs = {f"triangle-150-rep{r}": {"status": "ok", "dir": f"triangle-150-rep{r}", "stages": {}} for r in (1, 2)}
    write_summary(tmp_path, Summary(pipeline="t", root=tmp_path, runs=runs, campaign={}, failed=[],
                                    elapsed_s=0.0, computed_stages=0, skipped_stages=0, blocked_stages=0))
    doc = json.loads((tmp_path / "campaign-summary.json").read_text())
    ev = doc["evidence"]
    assert ev["roles"]["ekf"] == {"plugin": "ekf", "fused": True, "model": "fit"}   # no pipeline.toml: guessed
    assert {b["reference"] for b in ev["attribution"]} >= {"tracker", "truth"}
    (paper,) = ev["paper"]
    assert paper["table"] == "Table 4" and {r["estimator"] for r in paper["rows"]} == {"rpd", "ekf"}
    # an empty campaign folder has nothing to attribute yet
    empty = tmp_path / "empty"
    empty.mkdir()
    write_summary(empty, Summary(pipeline="t", root=empty, runs={}, campaign={}, failed=[], elapsed_s=0.0,
                                 computed_stages=0, skipped_stages=0, blocked_stages=0))
    assert json.loads((empty / "campaign-summary.json").read_text())["evidence"] is None


def test_ekf_paper_is_configured_as_the_paper_did():
    """Table 1's DH read from the controller, eq. 7's dynamics as the process model, no calibration."""
    from fusionctl.campaign.pipeline import load_pipeline
    from fusionctl.robots import load_robot

    pipe = load_pipeline("walderich2024")
    e = pipe.estimator("ekf-paper")
    assert e.robot == "ur5e-walderich2024" and pipe.estimator_calibration(e) == "none"
    assert e.config["process"] == "dynamics" and e.config["torque_source"] == "target_moment"
    assert load_robot("ur5e-walderich2024").name == "ur5e-walderich2024"
