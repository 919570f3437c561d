"""`fusionctl compare A B`: per path, estimator and axis, A vs B (campaign roots or single runs)."""

from __future__ import annotations

import json
from html.parser import HTMLParser

import pytest
from click.testing import CliRunner

from fusionctl.cli import cli

AXES = ("x", "y", "z", "3d")


def _metrics(run: str, path: str, rmse_um: dict[str, float], *, truth: bool = False) -> dict:
    def axes(scale):
        return {a: {"rmse_m": rmse_um[a] * 1e-6 * scale, "std_m": 1e-6, "maxae_m": 2 * rmse_um[a] * 1e-6,
                    "mean_m": 0.0, "n": 100} for a in AXES}
    est = {"rpd": {"label": "rpd", "axes": axes(10.0), "association": {}},
           "ekf": {"label": "ekf", "axes": axes(1.0), "association": {}}}
    if truth:
        for e in est.values():
            e["truth"] = axes(0.5)
    return {"run": run, "path": path, "feed_mm_s": 150.0, "estimators": est}


def _write(root, run, doc):
    (root / run / "evaluation").mkdir(parents=True)
    (root / run / "run.toml").write_text("")
    (root / run / "evaluation" / "metrics.json").write_text(json.dumps(doc))


@pytest.fixture
def roots(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    # A: two repetitions of one path (averaged: x 15 um), B: one repetition (x 12 um).
    _write(a, "tri_r01", _metrics("tri_r01", "tri<script>", {"x": 10, "y": 20, "z": 30, "3d": 40}))
    _write(a, "tri_r02", _metrics("tri_r02", "tri<script>", {"x": 20, "y": 20, "z": 50, "3d": 60}))
    _write(b, "tri_r01", _metrics("tri_r01", "tri<script>", {"x": 12, "y": 18, "z": 20, "3d": 30}, truth=True))
    return a, b


def test_compare_json_gives_a_b_and_the_difference_per_axis(roots):
    a, b = roots
    res = CliRunner().invoke(cli, ["compare", str(a), str(b), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    rows = {(r["estimator"], r["reference"], r["axis"]): r for r in doc["rows"]}
    x = rows[("ekf", "tracker", "x")]["rmse_m"]
    assert x["a"] == pytest.approx(15e-6) and x["b"] == pytest.approx(12e-6)
    assert x["diff"] == pytest.approx(-3e-6) and x["change_percent"] == pytest.approx(-20.0)
    z = rows[("rpd", "tracker", "z")]["rmse_m"]
    assert z["a"] == pytest.approx(400e-6) and z["b"] == pytest.approx(200e-6)
    truth = rows[("ekf", "truth", "3d")]["rmse_m"]
    assert truth["a"] is None and truth["b"] == pytest.approx(15e-6) and truth["diff"] is None
    assert doc["groups"] == [{"path": "tri<script>", "feed_mm_s": 150.0, "runs_a": ["tri_r01", "tri_r02"],
                              "runs_b": ["tri_r01"]}]


def test_compare_table_and_html_page(roots, tmp_path):
    a, b = roots
    page = tmp_path / "cmp.html"
    res = CliRunner().invoke(cli, ["compare", str(a), str(b / "tri_r01"), "--html", str(page)])
    assert res.exit_code == 0, res.output
    line = next(ln for ln in res.stdout.splitlines() if " ekf " in ln and ln.split()[4] == "x")
    assert line.split()[5:] == ["15.00", "12.00", "-3.00", "-20.0", "%"]
    html = page.read_text()
    assert "<script>" not in html and "tri&lt;script&gt;" in html          # escaped
    cells = []

    class Cells(HTMLParser):
        def handle_starttag(self, tag, attrs):
            cls = dict(attrs).get("class") or ""
            if tag == "td" and ("worse" in cls or "better" in cls):
                cells.append(cls)

    Cells().feed(html)
    assert "num better" in cells and "not in the paper" in html and "report.css" not in html


def test_compare_without_evaluated_runs_says_what_to_do(tmp_path):
    (tmp_path / "empty").mkdir()
    res = CliRunner().invoke(cli, ["compare", str(tmp_path / "empty"), str(tmp_path / "empty")])
    assert res.exit_code == 1 and "fusionctl evaluate" in res.stderr
