"""fusionctl report / view: the report's arithmetic, the stage on synthetic runs, the CLI.

Numbers are checked against independent derivations (numpy, scipy, core.registration,
the plain DH product); the browser test is tests/stages/test_report_browser.py.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from html.parser import HTMLParser

import numpy as np
import pytest
from tests.support.slow import slow_setup
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.errors import ReportError
from fusionctl.report import aggregate as agg_mod
from fusionctl.report import analysis
from fusionctl.report.render import fmt_pct, fmt_um
from fusionctl.report.run_loader import load_run, waypoint_array
from fusionctl.report.synthetic import write_synthetic_campaign, write_synthetic_run
from fusionctl.stages.report import report_campaign, report_run

XSS = "<script>alert(1)</script>"
IMG_XSS = "<img src=x onerror=alert(2)>"


# --------------------------------------------------------------------------- helpers
class Cells(HTMLParser):
    """Every element with a data-key attribute: key -> (text, data-value); and all <img> src."""

    def __init__(self) -> None:
        super().__init__()
        self.cells: dict[str, tuple[str, str]] = {}
        self.imgs: list[str] = []
        self._key: str | None = None
        self._value = ""
        self._text: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a.get("src", ""))
        if "data-key" in a:
            self._key, self._value, self._text = a["data-key"], a.get("data-value", ""), []

    def handle_endtag(self, tag):
        if self._key is not None and tag == "td":
            self.cells[self._key] = ("".join(self._text).strip(), self._value)
            self._key = None

    def handle_data(self, data):
        if self._key is not None:
            self._text.append(data)


def parse(html: str) -> Cells:
    p = Cells()
    p.feed(html)
    return p


def metric_items(metrics: dict):
    """(key path, value) of every per-axis statistic in metrics.json."""
    for name, entry in metrics["estimators"].items():
        for block in ("axes", "truth"):
            for axis, stats in (entry.get(block) or {}).items():
                for m in ("rmse_m", "maxae_m", "std_m", "mean_m"):
                    yield f"estimators.{name}.{block}.{axis}.{m}", stats[m]


@pytest.fixture(scope="module")
@slow_setup
def runs(tmp_path_factory):
    """Synthetic runs: a full triangle run (reported), an iso run, and one with an unsafe name."""
    root = tmp_path_factory.mktemp("report-runs")
    tri = write_synthetic_run(root / "tri", path="triangle", feed_mm_s=150.0, seed=3)
    report_run(tri)
    iso = write_synthetic_run(root / "iso", path="iso", feed_mm_s=150.0, seed=4,
                              estimators=("rpd", "ekf"))
    return {"root": root, "tri": tri, "iso": iso}


# --------------------------------------------------------------------------- analysis
def test_tracker_mapping_matches_core_registration():
    from fusionctl.core.registration import tracker_to_tcp
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 1.3]).as_matrix()
    T[:3, 3] = [1.2, -0.4, 0.3]
    smr = np.array([-0.045, 0.0, -0.07])
    R = Rotation.from_rotvec(rng.normal(0, 0.3, (50, 3))).as_matrix()
    tcp = rng.normal(0, 0.3, (50, 3))
    y = (tcp + np.einsum("nij,j->ni", R, smr)) @ T[:3, :3].T + T[:3, 3]   # model (1) forward
    smr_base = analysis.tracker_to_base(y, T)
    inv = np.linalg.inv(T)
    np.testing.assert_allclose(smr_base, y @ inv[:3, :3].T + inv[:3, 3], atol=1e-12)
    np.testing.assert_allclose(smr_base - np.einsum("nij,j->ni", R, smr), tcp, atol=1e-12)
    np.testing.assert_allclose(tracker_to_tcp(T, smr, y, R), tcp, atol=1e-12)   # what the stage uses


def test_interpolation_and_errors():
    t = np.array([0.0, 1.0, 2.0])
    xyz = np.array([[0.0, 0, 0], [1, 2, 3], [2, 4, 6]])
    out = analysis.interp_xyz(t, xyz, np.array([-0.5, 0.5, 1.5, 2.5]))
    assert np.all(np.isnan(out[[0, 3]]))
    np.testing.assert_allclose(out[1:3], [[0.5, 1, 1.5], [1.5, 3, 4.5]])
    ref = np.array([[0.5, 1, 1.5], [np.nan, np.nan, np.nan], [1.0, 2.0, 3.0]])
    te, e = analysis.errors_against(np.array([0.5, 1.0, 1.25]), ref, t, xyz)
    np.testing.assert_allclose(te, [0.5, 1.25])            # the dropout row is skipped
    np.testing.assert_allclose(e, [[0, 0, 0], [0.25, 0.5, 0.75]])


def test_minmax_decimation_keeps_extremes():
    rng = np.random.default_rng(2)
    y = rng.normal(0, 1, 100_000)
    y[12_345], y[67_890] = 9.0, -8.0
    keep = analysis.minmax_indices(y, 2000)
    assert len(keep) <= 2100 and np.all(np.diff(keep) > 0)
    assert 12_345 in keep and 67_890 in keep
    assert y[keep].max() == y.max() and y[keep].min() == y.min()
    np.testing.assert_array_equal(analysis.minmax_indices(y[:50], 2000), np.arange(50))


def _spans_by_dense_sampling(x, y, width, samples=200_001):
    """The rows each column's pixels hold when every segment is sampled 200 000 times."""
    lo = np.full(width, np.iinfo(np.int64).max)
    hi = np.full(width, np.iinfo(np.int64).min)
    f = np.linspace(0.0, 1.0, samples)
    for i in range(len(x)):
        ends = [(x[i], y[i])] + ([(x[i + 1], y[i + 1])] if i + 1 < len(x) else [])
        if not np.all(np.isfinite(ends)):
            ends = ends[:1] if np.all(np.isfinite(ends[0])) else []
        if not ends:
            continue
        xs = ends[0][0] + (ends[-1][0] - ends[0][0]) * f
        ys = ends[0][1] + (ends[-1][1] - ends[0][1]) * f
        c, r = np.floor(xs).astype(int), np.floor(ys).astype(int)
        inside = (c >= 0) & (c < width)
        np.minimum.at(lo, c[inside], r[inside])
        np.maximum.at(hi, c[inside], r[inside])
    return lo, hi


def test_a_polyline_covers_in_each_pixel_column_the_rows_it_passes_through():
    rng = np.random.default_rng(3)
    x = np.sort(rng.uniform(-2.0, 30.0, 40))     # segments of up to 4 columns; some leave the raster
    y = rng.uniform(-5.0, 40.0, 40)
    y[17] = np.nan                               # breaks the line: 16 and 18 are not joined
    for xs, ys in ((x, y), (x[::-1], y[::-1])):
        lo, hi = analysis.polyline_column_spans(xs, ys, 26)
        want_lo, want_hi = _spans_by_dense_sampling(xs, ys, 26)
        np.testing.assert_array_equal(lo, want_lo)
        np.testing.assert_array_equal(hi, want_hi)
    lo, hi = analysis.polyline_column_spans(np.array([2.5, np.nan, 7.5]), np.array([3.2, 0.0, 4.9]), 10)
    assert (lo[2], hi[2], lo[7], hi[7]) == (3, 3, 4, 4)   # lone points are a pixel each
    assert np.all(lo[[0, 1, 3, 4, 5, 6, 8, 9]] > hi[[0, 1, 3, 4, 5, 6, 8, 9]])   # nothing between


def test_dense_series_are_drawn_where_matplotlib_draws_the_same_line():
    """draw_dense_lines' pixels against matplotlib's own non-anti-aliased 1 px line of the same
    data on the same axes: the same places (placement, orientation, limits), within a pixel."""
    from scipy.ndimage import binary_dilation

    from fusionctl.report import drawing

    t = np.linspace(0.0, 6.0, 3000)
    y = 40 * np.sin(2.3 * t) + 15 * np.sin(17 * t)
    y[1200:1300] = np.nan                                # a dropout stays a gap

    def pixels(dense: bool) -> np.ndarray:
        fig, axes = drawing.new_figure(6.0, 2.5)
        ax = axes[0, 0]
        if dense:
            drawing.draw_dense_lines({ax: [(t, y, "#d62728")]})
        else:
            ax.plot(t, y, color="#d62728", lw=72 / drawing.DPI, antialiased=False, solid_capstyle="butt")
        ax.grid(False)
        fig.canvas.draw()
        rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(int)
        return np.all(np.abs(rgb - [214, 39, 40]) <= 2, axis=-1)

    image, line = pixels(True), pixels(False)
    assert image.sum() > 1000 and line.sum() > 1000
    near = binary_dilation(line, iterations=1)
    assert (image & near).sum() / image.sum() > 0.99
    assert (line & binary_dilation(image, iterations=1)).sum() / line.sum() > 0.99
    gap_columns = np.flatnonzero(image.any(axis=0))
    assert np.diff(gap_columns).max() > 5             # the dropout's columns hold nothing


def test_corners_and_turns():
    tri = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0]], float)
    ang = analysis.turn_angles(tri)
    np.testing.assert_allclose(ang[:3], [90.0, 135.0, 135.0])
    assert np.isnan(ang[3])                                  # the closing repeat of W1
    assert analysis.pick_corner(tri) == 0
    assert analysis.pick_corner(np.array([[0, 0], [1, 0], [2, 0.0]])) is None
    # a measured square path: four 90° corners found at the right places
    s = np.linspace(0, 4, 4001)
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], float) * 0.05
    xy = np.column_stack([np.interp(s, np.arange(5), sq[:, 0]), np.interp(s, np.arange(5), sq[:, 1])])
    found = analysis.corners_from_path(xy)
    assert len(found) == 3                                   # the start/end vertex has no turn on the path
    np.testing.assert_allclose(sorted(found[:, 2]), [90, 90, 90], atol=3)
    for c in ([0.05, 0], [0.05, 0.05], [0, 0.05]):
        assert np.min(np.linalg.norm(found[:, :2] - c, axis=1)) < 1e-3


def test_cross_track_signed_and_along():
    poly = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    pts = np.array([[1.0, 0.5], [1.0, -0.25], [2.5, 1.0]])
    along, cross, seg = analysis.cross_track(pts, poly)
    np.testing.assert_allclose(along, [1.0, 1.0, 3.0])
    np.testing.assert_allclose(cross, [0.5, -0.25, -0.5])   # + = left of the direction of motion
    np.testing.assert_array_equal(seg, [0, 0, 1])
    # against a given segment instead of the nearest: (2.5, 1.0) measured on segment 0
    along, cross = analysis.cross_track_on(pts, poly, np.array([0, 0, 0]))
    np.testing.assert_allclose(along, [1.0, 1.0, 2.5])
    np.testing.assert_allclose(cross, [0.5, -0.25, 1.0])


def test_nis_band_and_moving_mean():
    from scipy.stats import chi2

    lo, hi = analysis.nis_band(3, 50)
    assert lo == pytest.approx(chi2.ppf(0.025, 150) / 50, rel=1e-10)
    assert hi == pytest.approx(chi2.ppf(0.975, 150) / 50, rel=1e-10)
    x = np.arange(10, dtype=float)
    mm = analysis.moving_mean(x, 3)
    np.testing.assert_allclose(mm[1:-1], np.convolve(x, np.ones(3) / 3, mode="valid"))
    rng = np.random.default_rng(0)
    s = analysis.nis_summary(rng.chisquare(3, 5000), 3, 100)
    assert s["mean"] == pytest.approx(3.0, rel=0.05) and s["inside"] > 0.8
    s = analysis.nis_summary(rng.chisquare(3, 5000) * 3, 3, 100)   # over-confident filter
    assert s["inside"] < 0.05


def test_standstill_intervals():
    t = np.arange(0, 4, 0.002)
    x = np.clip(t - 1.0, 0, 2.0) * 0.05                        # rest 1 s, move 2 s at 50 mm/s, rest 1 s
    xyz = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
    iv = analysis.standstill_intervals(t, xyz)
    assert len(iv) == 2
    assert iv[0][0] == 0.0 and iv[0][1] == pytest.approx(1.0, abs=0.03)
    assert iv[1][0] == pytest.approx(3.0, abs=0.03) and iv[1][1] == pytest.approx(t[-1])


def test_improvement_and_formats():
    assert analysis.improvement_pct(50e-6, 45e-6) == pytest.approx(10.0)
    assert analysis.improvement_pct(None, 1.0) is None and analysis.improvement_pct(0.0, 1.0) is None
    assert fmt_um(5.282e-5) == "52.82" and fmt_um(-2.5e-7) == "-0.25"
    assert fmt_um(None) == "–" and fmt_um(float("nan")) == "–" and fmt_um(True) == "–"
    assert fmt_pct(10.0) == "+10.0 %" and fmt_pct(-3.25) == "-3.2 %" and fmt_pct(None) == "–"


def test_waypoints_from_simulator_metadata():
    meta = {"P0": [-0.03, 0, 0.2], "W2": [0.05, 0, 0.2], "W1": [0, 0, 0.2], "W3": [0, 0.05, 0.2]}
    wp = waypoint_array(meta)
    np.testing.assert_allclose(wp, [[0, 0, 0.2], [0.05, 0, 0.2], [0, 0.05, 0.2], [0, 0, 0.2]])
    assert waypoint_array({"W1": "x"}) is None and waypoint_array(None) is None


def test_colours_distinct_on_a_page_and_stable_across_pages():
    from fusionctl.report.model import colour, estimator_order, palette_for

    names = ["rpd", "fk-nominal", "fk-calibrated", "ekf", "ekf_rts", "mine", "theirs", "complementary"]
    with palette_for(names):
        page = {n: colour(n) for n in names}
    assert len(set(page.values())) == len(names)
    assert page["rpd"] == colour("rpd") == "#1f77b4"                     # fixed, with or without a page
    with palette_for(reversed(names)):                                   # the campaign lists them otherwise
        assert {n: colour(n) for n in names} == page
    assert estimator_order(names) == ["rpd", "fk-calibrated", "fk-nominal", "complementary", "ekf", "ekf_rts",
                                      "mine", "theirs"]


# --------------------------------------------------------------------------- aggregation
def _doc(vals: dict[str, float], mode="leave-one-out", iso=None) -> dict:
    est = {}
    for name, v in vals.items():
        axes = {a: {"rmse_m": v, "maxae_m": 3 * v, "std_m": v / 2, "mean_m": 0.0} for a in ("x", "y", "3d")}
        est[name] = {"axes": axes, "iso9283": {"AT_m": v * 2, **(iso or {})}}
    return {"registration": {"mode": mode}, "estimators": est}


def test_campaign_aggregation_against_numpy():
    rpd = [50e-6, 54e-6, 58e-6]
    ekf = [45e-6, 47e-6, 52e-6]
    entries = [("iso", 150.0, i + 1, f"iso-{i}", _doc({"rpd": r, "ekf": e})) for i, (r, e) in enumerate(zip(rpd, ekf))]
    entries.append(("triangle", 50.0, 1, "tri-50", _doc({"rpd": 60e-6}, mode="self")))
    entries.append(("triangle", 150.0, 1, "tri-150", _doc({"rpd": 61e-6})))
    agg = agg_mod.aggregate(entries)
    assert [g.key for g in agg.groups] == ["triangle@50", "triangle@150", "iso@150"]
    assert agg.groups[0].optimistic and not agg.groups[2].optimistic
    g = agg.groups[2]
    st = g.stat("tracker", "ekf", "x", "rmse_m")
    assert st.mean == pytest.approx(np.mean(ekf)) and st.std == pytest.approx(np.std(ekf, ddof=1))
    assert st.values == ekf and st.runs == ["iso-0", "iso-1", "iso-2"]
    assert g.improvement("tracker", "ekf", "x", "rmse_m") == pytest.approx(100 * (np.mean(rpd) - np.mean(ekf))
                                                                           / np.mean(rpd))
    assert g.improvement("tracker", "ekf", "3d", "maxae_m") == pytest.approx(
        100 * (np.mean(rpd) - np.mean(ekf)) / np.mean(rpd))
    assert g.iso["ekf"]["AT_m"].mean == pytest.approx(2 * np.mean(ekf))
    one = agg.groups[1].stat("tracker", "rpd", "x", "std_m")
    assert one.n == 1 and one.std is None and one.mean == pytest.approx(30.5e-6)


# --------------------------------------------------------------------------- the run report
def test_run_report_files_and_metrics_table(runs):
    tri = runs["tri"]
    index = tri / "report" / "index.html"
    html = index.read_text(encoding="utf-8")
    metrics = json.loads((tri / "evaluation" / "metrics.json").read_text())
    cells = parse(html).cells
    items = dict(metric_items(metrics))
    assert len(items) == 3 * 2 * 4 * 4                         # 3 estimators, tracker+truth, 4 axes, 4 stats
    for key, value in items.items():
        text, dv = cells[key]
        assert text == f"{value * 1e6:.2f}", key                # µm, two decimals (docs/report.md)
        assert float(dv) == value
    # improvement over RPD: the table's EKF RMSE x change is 100 (rpd - ekf) / rpd
    r, e = (metrics["estimators"][n]["axes"]["x"]["rmse_m"] for n in ("rpd", "ekf"))
    assert f"{100 * (r - e) / r:+.1f} %" in html
    # figures: decodable PNGs in figures/ beside the page, which shows them by relative path
    from PIL import Image
    import io

    imgs = parse(html).imgs
    assert len(imgs) >= 8
    for src in imgs:
        assert src.startswith("figures/") and src.endswith(".png"), src
        im = Image.open(io.BytesIO((index.parent / src).read_bytes()))
        assert im.width > 300 and im.height > 200
    pngs = sorted(p.name for p in (tri / "report" / "figures").glob("*.png"))
    assert {"xy.png", "corner.png", "fk_rpd.png", "errors_tracker.png", "errors_truth.png", "bars_tracker.png",
            "nis.png", "streams.png"} <= set(pngs)
    assert sorted(src.removeprefix("figures/") for src in imgs) == pngs     # every file shown, nothing else
    # no external reference of any kind; the CSP allows the page's own images and nothing else
    assert "http://" not in html and "https://" not in html and "<script" not in html
    assert "img-src 'self' file: data:;" in html
    # the recording is made on request (fusionctl view), and the page says how
    assert not (tri / "report" / "recording.rrd").exists()
    assert "fusionctl view" in html and "report --recording" in html
    assert not list((tri).glob(".tmp-*"))


def test_self_contained_run_report_embeds_the_same_figures(runs, tmp_path):
    import base64
    import shutil as sh

    tri = runs["tri"]
    copy = tmp_path / "tri"
    sh.copytree(tri, copy, ignore=sh.ignore_patterns("report"))
    index = report_run(copy, self_contained=True, recording=True)
    html = index.read_text(encoding="utf-8")
    imgs = parse(html).imgs
    embedded = sorted(base64.b64decode(src.removeprefix("data:image/png;base64,")) for src in imgs)
    beside = sorted(p.read_bytes() for p in (tri / "report" / "figures").glob("*.png"))
    assert all(src.startswith("data:image/png;base64,") for src in imgs)
    assert embedded == beside                                  # the same PNGs, byte for byte
    assert not (copy / "report" / "figures").exists()          # nothing beside the page but the recording
    assert sorted(p.name for p in (copy / "report").iterdir()) == ["index.html", "recording.rrd"]
    assert '<a href="recording.rrd">recording.rrd</a>' in html
    # embedding costs base64's third on top of the PNGs; the default page is text only
    default = (tri / "report" / "index.html").stat().st_size
    assert index.stat().st_size > default + sum(map(len, beside)) * 4 / 3 * 0.99


def test_recording_is_made_on_request_and_again_when_stale(runs, tmp_path):
    import os
    import shutil as sh

    from fusionctl.stages.report import run_recording_file

    run = tmp_path / "tri"
    sh.copytree(runs["tri"], run)
    rrd, made = run_recording_file(run)
    assert made and rrd == run / "report" / "recording.rrd" and rrd.stat().st_size > 10_000
    assert (run / "report" / "index.html").read_bytes() == (runs["tri"] / "report" / "index.html").read_bytes()
    assert run_recording_file(run) == (rrd, False)             # up to date: kept
    metrics = run / "evaluation" / "metrics.json"
    later = rrd.stat().st_mtime + 5
    os.utime(metrics, (later, later))                          # the run was evaluated again
    assert run_recording_file(run) == (rrd, True)
    (run / "evaluation" / "metrics.json").unlink()
    (run / "report" / "recording.rrd").unlink()
    with pytest.raises(ReportError, match="fusionctl evaluate"):
        run_recording_file(run)
    assert not (run / "report" / "recording.rrd").exists()


def test_timing_and_registration_sections(runs):
    tri = runs["tri"]
    html = (tri / "report" / "index.html").read_text(encoding="utf-8")
    timing = json.loads((tri / "timing.json").read_text())
    from fusionctl.report.synthetic import CLOCKS

    for name, s in timing["streams"].items():
        assert f"{s['offset_s']:.6f}" in html
        assert f"{(s['offset_s'] - CLOCKS[name]['offset_s']) * 1e6:+.1f}" in html   # error vs the true clock
    reg = json.loads((tri / "evaluation" / "registration.json").read_text())
    assert "leave-one-out" in html and all(r in html for r in reg["fitted_on"])
    assert fmt_um(reg["rms_m"]) + " µm" in html


def test_tracker_reference_and_chain_are_right(runs):
    data = load_run(runs["tri"])
    tr, truth = data.traces["tracker"], data.traces["truth"]
    t, e = analysis.errors_against(tr.t, tr.xyz, truth.t, truth.xyz)
    # the synthetic tracker has 10 µm noise and the registration a few µm error
    assert np.all(np.sqrt(np.mean(e ** 2, axis=0)) < 15e-6)
    assert data.standstill and data.waypoints is not None
    # the chain's last point is the TCP: check against the plain DH product + tool offset
    from fusionctl.core.kinematics import dh_forward
    from fusionctl.robots import load_robot, load_tool

    robot, tool = load_robot("ur5e"), load_tool("sensing-unit")
    tc, frames = data.chain
    assert data.chain_frames[0] == "universe" and data.chain_frames[-1] == "tool"
    from fusionctl.io.parquet import read_table

    df, _ = read_table(runs["tri"] / "aligned" / "robot.parquet")
    q = np.column_stack([df[f"actual_q_{i}"].to_numpy() for i in range(6)])
    tq = (df["t_ns"].to_numpy() - data.t0_ns) * 1e-9
    k = len(tc) // 2
    j = int(np.argmin(np.abs(tq - tc[k])))
    T = dh_forward(robot.dh, q[j]) @ tool.T_flange_tool
    np.testing.assert_allclose(frames[k, -1], T[:3, 3], atol=1e-9)
    np.testing.assert_allclose(frames[k, 0], [0, 0, 0], atol=1e-12)


def test_recording_verifies_and_holds_the_layout(runs, tmp_path):
    from fusionctl.stages.report import run_recording_file

    run = tmp_path / "tri"
    shutil.copytree(runs["tri"], run)
    rrd, _ = run_recording_file(run)
    rerun = shutil.which("rerun")
    if rerun is None:
        pytest.skip("the rerun CLI is not on PATH")
    ok = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    stats = subprocess.run([rerun, "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=60).stdout
    for entity in ("/world/paths/tracker", "/world/paths/ekf", "/world/robot/chain", "/world/tcp/rpd",
                   "/errors/tracker/x:", "/errors/truth/y:", "/signals/imu:", "/signals/tracker:",
                   "/nis/ekf/encoder", "/viewport"):
        assert entity in stats, entity
    # every estimator's errors share the reference's samples: one entity per axis, a series
    # per estimator (the time column stored once), not one entity per estimator
    assert "/errors/tracker/x/" not in stats and "/signals/imu/" not in stats


def test_iso_run_draws_the_fig9_detail(runs, tmp_path):
    out = report_run(runs["iso"])
    html = out.read_text(encoding="utf-8")
    assert 'id="fig-iso_detail"' in html and "<figure id=\"fig-iso_detail\">" in html
    assert (out.parent / "figures" / "iso_detail.png").is_file()
    # no fk estimate here: Fig. 6 still draws RPD against the tracker
    assert (out.parent / "figures" / "fk_rpd.png").is_file()
    data = load_run(runs["iso"])
    assert data.waypoints is not None and len(data.waypoints) >= 31


def test_missing_inputs_are_reported_not_fatal(tmp_path):
    run = write_synthetic_run(tmp_path / "real", estimators=("rpd",), truth=False, tracker=False, seed=5)
    html = report_run(run).read_text(encoding="utf-8")
    assert "No truth.parquet" in html and "No aligned tracker stream" in html
    assert "No estimator wrote NIS diagnostics" in html
    assert "not drawn" in html                                  # e.g. Fig. 6 and the error figures
    assert 'class="figure-missing" id="fig-errors_tracker"' in html
    data = load_run(run)
    assert "tracker" not in data.traces and "truth" not in data.traces


def test_no_robot_stream_and_a_broken_estimate(tmp_path):
    run = write_synthetic_run(tmp_path / "norobot", estimators=("rpd", "ekf"), truth=False, seed=13)
    (run / "aligned" / "robot.parquet").unlink()
    (run / "estimates" / "ekf.parquet").write_bytes(b"not parquet")
    html = report_run(run).read_text(encoding="utf-8")
    assert "tool orientation is unknown" in html                # tracker drawn as the reflector's path
    assert "Left out" in html and "ekf.parquet" in html         # the unreadable estimate, named
    data = load_run(run)
    assert data.traces["tracker"].label == "tracker (SMR)" and data.chain is None
    assert "ekf" not in data.estimators


def test_missing_metrics_is_a_clear_error(tmp_path):
    run = write_synthetic_run(tmp_path / "noeval", metrics=False, seed=6)
    res = CliRunner().invoke(cli, ["report", str(run)])
    assert res.exit_code == 1
    assert "metrics.json" in res.output and "fusionctl evaluate" in res.output
    assert not (run / "report").exists()


def test_malformed_metrics_names_file_and_line(tmp_path):
    run = write_synthetic_run(tmp_path / "bad", seed=7)
    (run / "evaluation" / "metrics.json").write_text('{"estimators": {\n  "rpd": [1,\n}')
    res = CliRunner().invoke(cli, ["report", str(run)])
    assert res.exit_code == 1
    assert "metrics.json" in res.output and "line 3" in res.output


def test_unsafe_strings_are_escaped(tmp_path):
    run = write_synthetic_run(tmp_path / IMG_XSS, path=XSS, description=XSS, estimators=("rpd", "ekf"),
                              labels={"ekf": IMG_XSS}, truth=False, seed=8)
    html = report_run(run).read_text(encoding="utf-8")
    assert XSS not in html and IMG_XSS not in html
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    assert "&lt;img src=x onerror=alert(2)&gt;" in html


def test_report_replaces_the_folder_whole_and_keeps_it_on_failure(tmp_path, monkeypatch):
    tri = write_synthetic_run(tmp_path / "small", estimators=("rpd",), truth=False, tracker=False, seed=10)
    report_run(tri)
    first = {p.name: p.read_bytes() for p in (tri / "report").rglob("*.*") if p.suffix in (".html", ".png")}
    stale = tri / "report" / "stale.txt"
    stale.write_text("from an older report")
    report_run(tri)
    assert not stale.exists()
    before = (tri / "report" / "index.html").read_bytes()
    # the page and its figures are reproducible byte for byte (recording.rrd is not: rerun
    # gives its chunks time-based ids)
    again = {p.name: p.read_bytes() for p in (tri / "report").rglob("*.*") if p.suffix in (".html", ".png")}
    assert again == first and len(first) >= 4

    from fusionctl.report import render

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(render, "render_run", boom)
    with pytest.raises(RuntimeError):
        report_run(tri)
    assert (tri / "report" / "index.html").read_bytes() == before
    assert not [p for p in tri.iterdir() if p.name.startswith(".tmp-")]


# --------------------------------------------------------------------------- campaigns
@pytest.fixture(scope="module")
@slow_setup
def campaign(tmp_path_factory):
    root = tmp_path_factory.mktemp("report-campaign")
    write_synthetic_campaign(root, groups=(("triangle", 150.0),), reps=2,
                             failed={"iso-150-rep9": "tracker.csv, line 12: " + XSS})
    # a calibration run: fitted on, never scored (no metrics.json), listed as a reference
    write_synthetic_run(root / "calibration-100-rep1", path="calibration", feed_mm_s=100.0, metrics=False,
                        estimators=("rpd",), truth=False, seed=12)
    return root


def test_campaign_report(campaign):
    res = CliRunner().invoke(cli, ["report", str(campaign), "--runs", "none"])
    assert res.exit_code == 0, res.output
    html = (campaign / "report" / "index.html").read_text(encoding="utf-8")
    # Tables 4-6: Std per axis = mean over repetitions of each run's Std, ± the spread (N-1)
    docs = [json.loads((campaign / f"triangle-150-rep{r}" / "evaluation" / "metrics.json").read_text())
            for r in (1, 2)]
    v = [d["estimators"]["ekf"]["axes"]["x"]["std_m"] for d in docs]
    assert f"{fmt_um(np.mean(v))} ± {fmt_um(np.std(v, ddof=1))}" in html
    r = np.mean([d["estimators"]["rpd"]["axes"]["3d"]["rmse_m"] for d in docs])
    e = np.mean([d["estimators"]["ekf"]["axes"]["3d"]["rmse_m"] for d in docs])
    assert fmt_pct(100 * (r - e) / r) in html
    # the failed run is listed with its error, escaped; no run report was rendered (--runs none)
    assert "iso-150-rep9" in html and "&lt;script&gt;alert(1)&lt;/script&gt;" in html and XSS not in html
    assert not (campaign / "triangle-150-rep1" / "report").exists()
    assert (campaign / "report" / "figures" / "overview.png").is_file()
    assert "1 reference run(s)" in html and "1 failed or not evaluated" in html


def test_campaign_renders_stale_run_reports_and_links_them(campaign):
    out = report_campaign(campaign)                                 # runs="stale": all are missing
    html = out.read_text(encoding="utf-8")
    for name in ("triangle-150-rep1", "triangle-150-rep2"):
        target = campaign / name / "report" / "index.html"
        assert target.is_file()
        assert f'href="../{name}/report/index.html"' in html
        assert (out.parent / f"../{name}/report/index.html").resolve() == target.resolve()
    mtime = (campaign / "triangle-150-rep1" / "report" / "index.html").stat().st_mtime_ns
    report_campaign(campaign)                                       # nothing stale: not re-rendered
    assert (campaign / "triangle-150-rep1" / "report" / "index.html").stat().st_mtime_ns == mtime


# --------------------------------------------------------------------------- CLI
def test_cli_report_run_and_detection(tmp_path):
    run = write_synthetic_run(tmp_path / "cli", estimators=("rpd",), truth=False, tracker=False, seed=11)
    res = CliRunner().invoke(cli, ["report", str(run)])
    assert res.exit_code == 0, res.output
    assert res.output.strip().endswith("report/index.html")
    (tmp_path / "empty").mkdir()
    res = CliRunner().invoke(cli, ["report", str(tmp_path / "empty")])
    assert res.exit_code == 2 and "neither a run directory" in res.output
    f = tmp_path / "campaign.json"
    f.write_text("{}")
    res = CliRunner().invoke(cli, ["report", str(f)])
    assert res.exit_code == 2 and "skipped" in res.output


def test_cli_report_batch_exits_as_every_batch_command_does(tmp_path):
    """A batch of folders: each failure is printed as it happens, the others are still
    written, and the exit is 1 when any failure was a processing error, 2 when every one was
    a usage or config error (cli._common.runs_failed, as ingest, run and evaluate do)."""
    good = write_synthetic_run(tmp_path / "good", estimators=("rpd",), truth=False, tracker=False, seed=11)
    unevaluated = write_synthetic_run(tmp_path / "unevaluated", estimators=("rpd",), seed=9)
    (unevaluated / "evaluation" / "metrics.json").unlink()
    (tmp_path / "empty").mkdir()

    res = CliRunner().invoke(cli, ["report", str(good), str(tmp_path / "empty")])
    assert res.exit_code == 2, res.output
    assert (good / "report" / "index.html").is_file()
    assert f"1 of 2 reports failed ({tmp_path / 'empty'}); the others were written." in res.output

    res = CliRunner().invoke(cli, ["report", str(tmp_path / "empty"), str(unevaluated), str(good)])
    assert res.exit_code == 1, res.output
    assert "fusionctl evaluate" in res.output and "neither a run directory" in res.output
    assert "2 of 3 reports failed" in res.output
    assert not (unevaluated / "report" / "index.html").exists()


def test_cli_view(runs, monkeypatch, tmp_path):
    tri = tmp_path / "tri"
    shutil.copytree(runs["tri"], tri)
    res = CliRunner().invoke(cli, ["view", "--print-command", str(tri)])   # makes the recording first
    assert res.exit_code == 0, res.output
    assert f"made {tri / 'report' / 'recording.rrd'}" in res.stderr
    assert res.stdout.strip().endswith(str(tri / "report" / "recording.rrd"))
    assert "rerun" in res.stdout.split()[0]
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    res = CliRunner().invoke(cli, ["view", str(tri)])
    assert res.exit_code == 1 and "no display available" in res.output
    calls = []

    class Done:
        returncode = 0

    import fusionctl.report.viewer as viewer

    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(viewer.subprocess, "run", lambda cmd, check: calls.append(cmd) or Done())
    res = CliRunner().invoke(cli, ["view", str(tri)])
    assert res.exit_code == 0, res.output
    assert calls and calls[0][-1] == str(tri / "report" / "recording.rrd")
    assert "made" not in res.stderr                            # the recording was up to date
    fresh = write_synthetic_run(tmp_path / "unevaluated", estimators=("rpd",), seed=9)
    (fresh / "evaluation" / "metrics.json").unlink()
    res = CliRunner().invoke(cli, ["view", str(fresh)])
    assert res.exit_code == 1 and "fusionctl evaluate" in res.output
    assert not (fresh / "report").exists()


def test_fig6_draws_fk_estimates_under_any_label(tmp_path):
    """Fig. 6 promises FK, RPD and tracker: an fk estimate labelled fk-nominal / fk-calibrated
    (the campaign's names) is FK and must be drawn, matched by its plugin, not its file name."""
    import shutil as _sh

    from fusionctl.report import run_figures

    run = write_synthetic_run(tmp_path / "run", estimators=("rpd", "fk"))
    est = run / "estimates"
    _sh.copy(est / "fk.parquet", est / "fk-calibrated.parquet")
    (est / "fk.parquet").rename(est / "fk-nominal.parquet")
    mf = run / "evaluation" / "metrics.json"
    doc = json.loads(mf.read_text())
    fk = doc["estimators"].pop("fk")
    doc["estimators"]["fk-nominal"] = doc["estimators"]["fk-calibrated"] = fk
    mf.write_text(json.dumps(doc))
    fig = run_figures.fk_rpd_tracker(load_run(run))
    assert fig.png is not None, fig.reason
    assert set(fig.sources) == {"tracker", "rpd", "fk-nominal", "fk-calibrated"}


def test_iso_table_has_tracker_and_truth_rows_and_says_it_is_against_the_command(tmp_path):
    run = write_synthetic_run(tmp_path / "run", estimators=("rpd",))
    mf = run / "evaluation" / "metrics.json"
    doc = json.loads(mf.read_text())
    doc["commanded_path"] = "target_TCP_pose"
    doc["reference_iso9283"] = {"AT_m": 123.4e-6, "CO_m": 5e-6, "CR_m": 7e-6}
    doc["truth_iso9283"] = {"AT_m": 234.5e-6, "CO_m": 6e-6, "CR_m": 8e-6}
    mf.write_text(json.dumps(doc))
    html = report_run(run).read_text(encoding="utf-8")
    cells = parse(html).cells
    assert cells["reference_iso9283.AT_m"][0] == "123.40"
    assert cells["truth_iso9283.AT_m"][0] == "234.50"
    assert "deviations from the <strong>commanded path</strong> (target_TCP_pose)" in html


def test_the_tracker_figure_data_are_evaluations_reference(tmp_path):
    """The report drew the tracker re-mapped with run.toml's model (rigid FK orientation) while
    evaluate scored against the campaign calibration's: 0.23 mm apart. The figure's and the
    recording's tracker path must be evaluation/reference.parquet itself, and the errors
    drawn estimate minus that reference."""
    import polars as pl

    from fusionctl.io.parquet import read_table, write_table

    run = write_synthetic_run(tmp_path / "run", estimators=("rpd", "fk"))
    data = load_run(run)
    remapped = data.traces["tracker"]
    # what evaluate wrote: here the re-mapping shifted by (+230, -78, +148) um, one row a dropout
    t_ns = np.round(remapped.t * 1e9).astype(np.int64) + data.t0_ns
    ref = remapped.xyz + np.array([230e-6, -78e-6, 148e-6])
    ref[5] = np.nan
    write_table(pl.DataFrame({"t_ns": t_ns, "x": ref[:, 0], "y": ref[:, 1], "z": ref[:, 2]}).with_columns(
        pl.col(c).fill_nan(None) for c in "xyz"), run / "evaluation" / "reference.parquet")
    data = load_run(run)
    back, _ = read_table(run / "evaluation" / "reference.parquet")
    tr = data.traces["tracker"]
    np.testing.assert_array_equal(np.round(tr.t * 1e9).astype(np.int64) + data.t0_ns, back["t_ns"].to_numpy())
    np.testing.assert_array_equal(tr.xyz, np.column_stack([back[c].fill_null(np.nan).to_numpy() for c in "xyz"]))
    rpd = data.traces["rpd"]
    t, e = analysis.errors_against(tr.t, tr.xyz, rpd.t, rpd.xyz)
    np.testing.assert_allclose(data.errors["tracker"]["rpd"].e, e)
    assert not any("re-mapped" in w for w in data.warnings)


def test_recording_error_entities_share_a_time_column_only_when_the_samples_agree():
    from fusionctl.report.model import ErrorSeries
    from fusionctl.report.recording import _error_entities

    t = np.linspace(0.0, 1.0, 11)
    e = np.zeros((11, 3))
    same = {"rpd": ErrorSeries(t, e), "ekf": ErrorSeries(t.copy(), e)}
    ((path, times, names),) = _error_entities("tracker", "x", same)
    assert path == "errors/tracker/x" and names == ["rpd", "ekf"]
    np.testing.assert_array_equal(times, t)
    # an estimate covering part of the reference's span has fewer samples: one entity each
    apart = {"rpd": ErrorSeries(t, e), "ekf": ErrorSeries(t[2:], e[2:])}
    got = _error_entities("truth", "z", apart)
    assert [(p, list(n)) for p, _, n in got] == [("errors/truth/z/rpd", ["rpd"]), ("errors/truth/z/ekf", ["ekf"])]
    np.testing.assert_array_equal(got[1][1], t[2:])


def test_figure_pngs_keep_every_source_colour_in_their_small_palette(runs):
    """The PNGs are quantised to drawing.PNG_COLOURS colours: the background stays exactly white,
    and every estimator's colour (fusionctl.report.model.colour) is still in the palette, exact
    where it fills bars and where it is a decimated time series (drawn as pixels without
    anti-aliasing, drawing.draw_dense_lines)."""
    from PIL import Image
    import io

    from fusionctl.report import drawing
    from fusionctl.report.model import colour, palette_for

    from matplotlib.colors import to_rgb

    tri = runs["tri"]
    data = load_run(tri)
    with palette_for(data.estimators):
        wanted = {n: np.array(to_rgb(colour(n))) * 255 for n in data.estimators}
    for fig, tolerance in (("bars_tracker", 0.0), ("errors_tracker", 0.0)):
        im = Image.open(io.BytesIO((tri / "report" / "figures" / f"{fig}.png").read_bytes()))
        assert im.mode == "P"
        used = np.unique(np.asarray(im))
        assert len(used) <= drawing.PNG_COLOURS
        palette = np.array(im.getpalette()).reshape(-1, 3)[used]
        assert tuple(np.array(im.convert("RGB").getpixel((0, 0)))) == (255, 255, 255)
        for name, rgb in wanted.items():
            assert np.min(np.linalg.norm(palette - rgb, axis=1)) <= tolerance, (fig, name)
