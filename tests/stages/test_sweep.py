"""Issue 15 item 6: the pipeline's [sweep] (a matrix over simulation parameters with repetitions),
its validation, its expansion into campaigns, and the sweep report (CLI through CliRunner)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.errors import ConfigError
from fusionctl.campaign.pipeline import load_pipeline, point_pipeline, sweep_points
from fusionctl.report import aggregate as agg_mod

SIM = """\
name = "sens"
robot = "ur5e"
tool = "sensing-unit"
calibration = "fit"

[simulate]
seed = 3

[[simulate.runs]]
path = "calibration"
feed_mm_s = 100.0
repetitions = 1

[[simulate.runs]]
path = "triangle"
feed_mm_s = 150.0
repetitions = 1

[[estimators]]
name = "rpd"
calibration = "none"

[[estimators]]
name = "fk"
label = "fk-calibrated"

[[estimators]]
name = "ekf"
label = "ekf-calibrated"
"""

SWEEP = """
[sweep]
matrix = "{matrix}"
repetitions = 3

[[sweep.parameters]]
key = "{key}"
values = {values}

[[sweep.parameters]]
key = "feed_mm_s"
values = [50.0, 150.0]
"""


def write(tmp_path: Path, *, matrix="one-at-a-time", key="optical.noise_m_s", values="[7e-3, 1e-3]") -> Path:
    p = tmp_path / "sens.toml"
    p.write_text(SIM + SWEEP.format(matrix=matrix, key=key, values=values))
    return p


def test_a_sweep_expands_into_campaigns_one_at_a_time_or_as_a_grid(tmp_path):
    pipe = load_pipeline(write(tmp_path), check_estimators=False)
    points = sweep_points(pipe.sweep)
    assert [p.name for p in points] == ["optical.noise_m_s=0.007", "optical.noise_m_s=0.001",
                                        "feed_mm_s=50", "feed_mm_s=150"]
    one = point_pipeline(pipe, points[1])
    assert one.sweep is None and one.simulate["optical"]["noise_m_s"] == 1e-3
    # the sweep's repetitions for every run but the calibration run; the pipeline's own spec untouched
    assert [(r["path"], r["repetitions"]) for r in one.simulate["runs"]] == [("calibration", 1), ("triangle", 3)]
    assert "optical" not in pipe.simulate and pipe.simulate["runs"][1]["repetitions"] == 1
    feed = point_pipeline(pipe, points[2])
    assert [r["feed_mm_s"] for r in feed.simulate["runs"]] == [100.0, 50.0]
    grid = load_pipeline(write(tmp_path, matrix="grid"), check_estimators=False)
    assert len(sweep_points(grid.sweep)) == 4
    assert sweep_points(grid.sweep)[0].values == (("optical.noise_m_s", 7e-3), ("feed_mm_s", 50.0))


@pytest.mark.parametrize("kw, key, words", [
    ({"key": "optical.noise_ms"}, "sweep.parameters[1].key", "Did you mean 'noise_m_s'"),
    ({"key": "opticl.noise_m_s"}, "sweep.parameters[1].key", "Did you mean 'optical.noise_m_s'"),
    ({"values": "[-1.0]"}, "sweep.parameters[1].values", "noise_m_s"),
    ({"values": "[]"}, "sweep.parameters[1].values", "non-empty list"),
    ({"matrix": "grdi"}, "sweep.matrix", "Did you mean 'grid'"),
])
def test_bad_sweeps_are_refused_with_the_key_and_the_nearest_name(tmp_path, kw, key, words):
    with pytest.raises(ConfigError) as info:
        load_pipeline(write(tmp_path, **kw), check_estimators=False)
    assert info.value.key == key and words in str(info.value), str(info.value)
    assert info.value.file is not None and info.value.line is not None


def test_an_unknown_sweep_key_through_the_cli_exits_2(tmp_path):
    p = write(tmp_path)
    p.write_text(p.read_text().replace("repetitions = 3", "repetitons = 3"))
    res = CliRunner().invoke(cli, ["campaign", str(p), "--root", str(tmp_path / "c")])
    assert res.exit_code == 2 and "Did you mean 'repetitions'?" in res.output and "sweep.repetitons" in res.output
    assert not (tmp_path / "c" / "points").exists()


def test_sweep_series_spread_and_marginal_gain_against_numbers():
    def doc(vals):
        return {"registration": {"mode": "calibration-run"}, "estimators": {
            n: {"truth": {"3d": {"rmse_m": v, "maxae_m": v, "std_m": v, "mean_m": 0.0}}} for n, v in vals.items()}}

    roles = agg_mod.default_roles(["rpd", "fk-calibrated", "ekf-calibrated"])
    points = []
    for noise, (fk, ekf) in ((1e-3, ((50e-6, 60e-6), (40e-6, 44e-6))), (7e-3, ((50e-6, 60e-6), (70e-6, 64e-6)))):
        entries = [("triangle", 150.0, r + 1, f"t{r}", doc({"rpd": 400e-6, "fk-calibrated": fk[r],
                                                            "ekf-calibrated": ekf[r]})) for r in range(2)]
        points.append(({"optical.noise_m_s": noise}, agg_mod.aggregate(entries)))
    (ser,) = agg_mod.sweep_series(points[::-1], roles)
    assert ser.x == [1e-3, 7e-3] and ser.reference == "truth"
    assert ser.errors["ekf-calibrated"] == [[40e-6, 44e-6], [70e-6, 64e-6]]
    assert ser.baselines["ekf-calibrated"] == ["fk-calibrated", "fk-calibrated"]
    assert ser.gains["ekf-calibrated"][0] == pytest.approx([10e-6, 16e-6])
    assert ser.gains["ekf-calibrated"][1] == pytest.approx([-20e-6, -4e-6])


def test_the_sweep_report_plots_and_tables_every_point(tmp_path):
    """`fusionctl report ROOT` on a sweep: one figure per swept key, a table of mean ± std per
    point from the points' own metrics, links to the points' reports."""
    import numpy as np

    from fusionctl.report.render import fmt_um
    from fusionctl.report.synthetic import write_synthetic_campaign

    points = []
    for k, noise in enumerate((7e-3, 1e-3)):
        folder = tmp_path / "points" / f"p{k}"
        write_synthetic_campaign(folder, groups=(("triangle", 150.0),), reps=2, seed=10 * k)
        points.append({"name": f"optical.noise_m_s={noise:g}", "values": [["optical.noise_m_s", noise]],
                       "root": f"points/p{k}", "ok": True})
    (tmp_path / "sweep.json").write_text(json.dumps({"name": "s", "matrix": "one-at-a-time",
                                                     "parameters": ["optical.noise_m_s"], "points": points}))
    res = CliRunner().invoke(cli, ["report", str(tmp_path)])
    assert res.exit_code == 0, res.output
    html = (tmp_path / "report" / "index.html").read_text(encoding="utf-8")
    assert (tmp_path / "report" / "figures" / "sweep_01.png").is_file()
    assert 'data-key="optical.noise_m_s"' in html and "optical.noise_m_s=0.001" in html
    docs = [json.loads((tmp_path / "points" / "p1" / f"triangle-150-rep{r}" / "evaluation" / "metrics.json")
                       .read_text()) for r in (1, 2)]
    v = [d["estimators"]["ekf"]["truth"]["3d"]["rmse_m"] for d in docs]
    assert f"{fmt_um(np.mean(v))} ± {fmt_um(np.std(v, ddof=1))}" in html


def test_a_broken_sweep_json_is_a_clear_error(tmp_path):
    (tmp_path / "sweep.json").write_text("{")
    res = CliRunner().invoke(cli, ["report", str(tmp_path)])
    assert res.exit_code == 1 and "sweep.json" in res.output
