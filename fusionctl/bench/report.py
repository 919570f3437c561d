"""Report rendering: one run report (target < 5 s) and a 25-run campaign report (target < 30 s).

Inputs are synthetic run folders of realistic size (fusionctl.report.synthetic: 500 Hz
robot, 490 Hz tracker and optical, 100 Hz IMU, an EKF with covariance and NIS), written
to a temporary folder first and not timed. Baselines measured side by side: reading a
run's inputs (load_run) and a campaign's metrics (load_campaign), so the figures say how
much of the time is drawing rather than reading. Times are wall-clock seconds on this
machine, best of the repeats; ``*_cpu_s`` process CPU seconds (the goal: at most 1 CPU-s
per run report), split into reading, figures, recording and HTML.

Batch: ``batch_*`` renders several runs of the same size in this process, as a campaign's
report worker does: the first with an empty figure pool, then the median warm per-run CPU
(the goal's figure), with figure reuse (``fusionctl.report.figure_pool``) and, as the
same-run baseline, with every figure built fresh (``FUSIONCTL_REPORT_REUSE=0``).

Paper-like runs: ``paper_*`` renders runs with the paper campaign's seven estimators (three
EKFs with covariance and NIS) one after another in this process, figures reused: the warm
per-run CPU a campaign's report worker pays, and each page's and recording's size. The
figures' cost grows with the estimators (lines, legend entries, NIS panels, annotated bars).

Floors: ``figure_floor_cpu_s`` draws the same figures (the same sizes and axes grids, as
``run_figures.pooled_figure`` was called for the run) with no data in them on fresh figures
and encodes them the same way: what matplotlib's axes, ticks, labels and the PNG cost before
a single line is drawn. ``figure_floor_reused_cpu_s`` is the same on reused figures: what a
warm run still pays before its data (drawing the ticks' labels and lines, the PNG encoding).
``paper_profile_cpu_shares``: one warm paper-like run report under cProfile, each function's
own time by kind of work (``PROFILE_KINDS``): how much is matplotlib's text, how much the
Agg rasteriser, the PNG, matplotlib's Python and the project's own reading and data.
Sizes: ``run_page_kb`` is index.html alone and ``run_page_with_figures_kb`` what a browser
loads for it (index.html and the figures/*.png it shows; goal 600 KB); the self-contained
page (``--self-contained``, figures embedded) is the same-run baseline; the recording is
the one ``fusionctl view`` makes on request.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import tempfile
import time
from pathlib import Path

from fusionctl.bench._measure import best_of, verdict


@contextlib.contextmanager
def _reuse(on: bool):
    """Figure reuse on or off (fusionctl.report.figure_pool), starting from an empty pool."""
    from fusionctl.report import figure_pool

    old = os.environ.get("FUSIONCTL_REPORT_REUSE")
    os.environ["FUSIONCTL_REPORT_REUSE"] = "1" if on else "0"
    figure_pool.clear()
    try:
        yield
    finally:
        figure_pool.clear()
        if old is None:
            del os.environ["FUSIONCTL_REPORT_REUSE"]
        else:
            os.environ["FUSIONCTL_REPORT_REUSE"] = old


def _batch_cpu(run_dirs: list[Path], reuse: bool) -> tuple[float, float]:
    """Process CPU seconds of report_run over ``run_dirs`` in this process, the figure pool
    empty at the start: (the first run, the median of the others)."""
    from fusionctl.stages.report import report_run

    cpu = []
    with _reuse(reuse):
        for run_dir in run_dirs:
            c0 = time.process_time()
            report_run(run_dir)
            cpu.append(time.process_time() - c0)
    return cpu[0], statistics.median(cpu[1:]) if len(cpu) > 1 else cpu[0]


def _parts_cpu(run_dir: Path, repeats: int) -> dict:
    """CPU seconds of a warm run report's parts (best of ``repeats``, figures reused) and the
    figures' floors: the same layouts drawn empty on fresh figures and on reused ones."""
    from fusionctl.report import drawing, recording, render, run_figures
    from fusionctl.report.model import palette_for
    from fusionctl.report.run_loader import load_run

    _, read, _ = best_of(lambda: load_run(run_dir), repeats)
    data = load_run(run_dir)
    layouts, n_axes = [], []
    pooled = run_figures.pooled_figure

    def recording_pooled(*a, **kw):
        layouts.append((a, kw))
        fig, axes = pooled(*a, **kw)
        n_axes.append(axes.size)
        return fig, axes

    with palette_for(data.estimators):
        run_figures.pooled_figure = recording_pooled
        try:
            figs = run_figures.run_figures(data)
        finally:
            run_figures.pooled_figure = pooled
        with _reuse(False):
            _, draw_fresh, _ = best_of(lambda: run_figures.run_figures(data), repeats)
        with _reuse(True):
            run_figures.run_figures(data)     # the pool filled: what every later run finds
            _, draw, _ = best_of(lambda: run_figures.run_figures(data), repeats)
            _, rrd, _ = best_of(lambda: recording.run_recording(data), repeats)
            _, html, _ = best_of(lambda: render.render_run(data, figs, recording=None), repeats)

    def empty_figures(make):
        @drawing.report_style
        def draw():
            for a, kw in layouts:
                drawing.encode_png(make(*a, **kw)[0])
        return draw

    with _reuse(False):
        _, floor, _ = best_of(empty_figures(drawing.new_figure), repeats)
    with _reuse(True):
        empty_figures(pooled)()
        _, floor_reused, _ = best_of(empty_figures(pooled), repeats)
    return {"run_read_cpu_s": round(read, 3), "run_figures_cpu_s": round(draw, 3),
            "run_figures_fresh_cpu_s (baseline: no reuse)": round(draw_fresh, 3),
            "run_recording_cpu_s": round(rrd, 3), "run_html_cpu_s": round(html, 3),
            "figure_floor_cpu_s (same axes, no data, fresh figures)": round(floor, 3),
            "figure_floor_reused_cpu_s (same axes, no data, reused figures)": round(floor_reused, 3),
            "figures_drawn": sum(f.png is not None for f in figs), "axes_drawn": sum(n_axes)}


PAPER_ESTIMATORS = ("rpd", "fk-nominal", "fk-calibrated", "complementary", "ekf-calibrated", "ekf-elastic",
                    "ekf-paper")   # the paper campaign's (fusionctl/pipelines/walderich2024.toml)


# Where a warm run report's CPU goes, by kind of work: each profiled function's own time
# (cProfile's tottime) goes to the first kind whose pattern its file or name contains.
PROFILE_KINDS = (
    ("text (layout, glyphs, fonts)", ("ft2font", "matplotlib/text.py", "font_manager", "_text_helpers", "textpath",
                                      "draw_text", "_draw_text", "get_sfnt_table", "mathtext")),
    ("rasterising (Agg paths, markers, fills)", ("_backend_agg", "draw_path", "draw_markers", "draw_image")),
    ("PNG (quantise, zlib)", ("ImagingEncoder", "quantize", "PIL/")),
    ("matplotlib's Python (artists, transforms, ticks)", ("matplotlib",)),
    ("reading and data (fusionctl, numpy, polars, pyarrow)", ("fusionctl", "numpy", "polars", "pyarrow",
                                                             "ufunc", "ndarray")),
)


def _profile_kinds(run_dir: Path) -> dict:
    """Shares of a warm run report's profiled CPU by kind of work (``PROFILE_KINDS``; the rest
    is "other": builtins, jinja2, the interpreter). cProfile inflates Python calls against C
    ones, so the text and rasterising shares are, if anything, understated."""
    import cProfile
    import pstats

    from fusionctl.stages.report import report_run

    report_run(run_dir)                   # warm: the figure pool filled, imports paid
    profiler = cProfile.Profile()
    profiler.enable()
    report_run(run_dir)
    profiler.disable()
    own = {}
    for (path, _line, name), (_cc, _nc, tottime, _ct, _callers) in pstats.Stats(profiler).stats.items():
        where = f"{path}:{name}"
        kind = next((k for k, pats in PROFILE_KINDS if any(p in where for p in pats)), "other")
        own[kind] = own.get(kind, 0.0) + tottime
    total = sum(own.values())
    return {kind: round(own.get(kind, 0.0) / total, 3) for kind in [k for k, _ in PROFILE_KINDS] + ["other"]}


def _report_kb(run_dir: Path) -> dict:
    """KB of a rendered run report: index.html, with the figures it shows, and the recording
    (made on request, as ``fusionctl view`` does)."""
    from fusionctl.stages.report import run_recording_file

    report = run_dir / "report"
    page = (report / "index.html").stat().st_size
    pngs = sum(f.stat().st_size for f in (report / "figures").glob("*.png"))
    rrd, _ = run_recording_file(run_dir)
    return {"page_kb": round(page / 1e3, 1), "page_with_figures_kb": round((page + pngs) / 1e3, 1),
            "figures_kb": round(pngs / 1e3, 1), "recording_kb": round(rrd.stat().st_size / 1e3, 1),
            "page_with_figures_vs_target_600kb": round((page + pngs) / 600e3, 2)}


def run(quick: bool = False) -> dict:
    """Time one run report and a campaign report; returns the figures (s, ratios)."""
    from fusionctl.report.campaign_loader import load_campaign
    from fusionctl.report.run_loader import load_run
    from fusionctl.report.synthetic import write_synthetic_campaign, write_synthetic_run
    from fusionctl.stages.report import report_campaign, report_run

    laps = 1 if quick else 5
    groups = (("triangle", 50.0), ("triangle", 150.0), ("circle", 150.0), ("iso", 150.0))
    reps = 1 if quick else 6
    repeats = 1 if quick else 2
    with tempfile.TemporaryDirectory(prefix="fusionctl-bench-report-") as tmp:
        tmp = Path(tmp)
        one = write_synthetic_run(tmp / "one", path="triangle", feed_mm_s=50.0, laps=laps, seed=1)
        t0 = time.perf_counter()
        report_run(one)                       # includes the imports a fresh `fusionctl report` pays
        first = time.perf_counter() - t0
        warm, warm_cpu, _ = best_of(lambda: report_run(one), repeats)
        # a batch of runs of the same size, as a campaign's report worker renders them:
        # the first with an empty figure pool, then the warm per-run cost; figures reused,
        # and fresh for every figure (the baseline), in this same run
        batch = [one] + [write_synthetic_run(tmp / f"batch{k}", path=p, feed_mm_s=50.0, laps=laps, seed=20 + k)
                         for k, p in enumerate(("circle", "triangle", "iso", "triangle")[: 1 if quick else 4])]
        fresh_first, fresh_warm = _batch_cpu(batch, reuse=False)
        reuse_first, reuse_warm = _batch_cpu(batch, reuse=True)
        # runs like the paper campaign's (seven estimators, three EKFs with covariance and NIS,
        # one lap at 150 mm/s): what its report workers render; the figures' cost and the
        # page's bytes grow with the estimators, not with the samples
        paper = [write_synthetic_run(tmp / f"paper-{p}", path=p, feed_mm_s=150.0, seed=40 + k,
                                     estimators=PAPER_ESTIMATORS)
                 for k, p in enumerate(("triangle", "circle", "iso", "triangle")[: 2 if quick else 4])]
        paper_first, paper_warm = _batch_cpu(paper, reuse=True)
        paper_sizes = {p.name.removeprefix("paper-"): _report_kb(p) for p in paper}
        paper_profile = _profile_kinds(paper[0])
        load, _, _ = best_of(lambda: load_run(one), repeats)
        robot_t = load_run(one).streams[0].t
        run_s = float(robot_t[-1] - robot_t[0])

        camp = tmp / "campaign"
        runs = write_synthetic_campaign(camp, groups=groups, reps=reps, laps=1, seed=10)
        extra = write_synthetic_run(camp / "calibration-100-rep1", path="triangle", feed_mm_s=100.0, seed=99)
        n_runs = len(runs) + 1
        page, page_cpu, _ = best_of(lambda: report_campaign(camp, runs="none"), repeats)
        read, _, _ = best_of(lambda: load_campaign(camp), repeats)
        import resource

        children0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        report_campaign(camp, runs="all", jobs=2)
        with_runs = time.perf_counter() - t0
        children1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        workers_cpu = (children1.ru_utime + children1.ru_stime) - (children0.ru_utime + children0.ru_stime)
        rows = sum(1 for _ in (extra / "estimates").glob("*.parquet"))
        parts = _parts_cpu(one, repeats)
        sizes = _report_kb(one)
        embedded = report_run(one, self_contained=True).stat().st_size     # replaces one's report/
    figures = {
        "run_report_first_s": round(first, 3),
        "run_report_s": round(warm, 3),
        "run_report_cpu_s": round(warm_cpu, 3),
        "run_inputs_read_s (baseline)": round(load, 3),
        "run_report_vs_read": round(warm / load, 1) if load > 0 else None,
        "run_report_vs_target_5s": round(warm / 5.0, 3),
        "run_report_cpu_vs_target_1cpu_s": round(warm_cpu / 1.0, 2),
        "batch_runs": len(batch),
        "batch_first_run_cpu_s (empty figure pool)": round(reuse_first, 3),
        "batch_warm_per_run_cpu_s (goal 1 CPU-s)": round(reuse_warm, 3),
        "batch_first_run_cpu_s_no_reuse (baseline)": round(fresh_first, 3),
        "batch_warm_per_run_cpu_s_no_reuse (baseline)": round(fresh_warm, 3),
        "batch_warm_reuse_vs_no_reuse": round(reuse_warm / fresh_warm, 2) if fresh_warm > 0 else None,
        "batch_warm_vs_target_1cpu_s": round(reuse_warm / 1.0, 2),
        **parts,
        "paper_runs (7 estimators, 3 with NIS)": len(paper),
        "paper_first_run_cpu_s (empty figure pool)": round(paper_first, 3),
        "paper_warm_per_run_cpu_s (goal 1 CPU-s)": round(paper_warm, 3),
        "paper_warm_vs_batch_warm (3 estimators)": round(paper_warm / reuse_warm, 2) if reuse_warm > 0 else None,
        "paper_profile_cpu_shares (a warm run report, own time by kind)": paper_profile,
        **{f"paper_{k}_{path}": v[k] for path, v in paper_sizes.items()
           for k in ("page_kb", "page_with_figures_kb", "recording_kb")},
        "run_page_kb": sizes["page_kb"],
        "run_page_with_figures_kb": sizes["page_with_figures_kb"],
        "run_page_self_contained_kb (baseline: figures embedded)": round(embedded / 1e3, 1),
        "run_page_with_figures_vs_target_600kb": sizes["page_with_figures_vs_target_600kb"],
        "run_figures_png_kb": sizes["figures_kb"],
        "run_recording_kb": sizes["recording_kb"],
        "run_duration_s": round(run_s, 1),
        "campaign_runs": n_runs,
        "campaign_page_s": round(page, 3),
        "campaign_page_cpu_s": round(page_cpu, 3),
        "campaign_metrics_read_s (baseline)": round(read, 3),
        "campaign_page_vs_read": round(page / read, 1) if read > 0 else None,
        "campaign_page_vs_target_30s": round(page / 30.0, 3),
        "campaign_with_every_run_report_s (2 processes)": round(with_runs, 2),
        "campaign_with_every_run_report_vs_target_30s": round(with_runs / 30.0, 3),
        "campaign_run_reports_cpu_s (workers)": round(workers_cpu, 2),
        "estimators_per_run": rows,
    }
    figures.update(_goals(paper_warm, reuse_warm, parts, paper_sizes))
    return figures


GOAL_RUN_REPORT_CPU_S = 1.0     # issue #17: per run report, the same figures and tables
GOAL_RUN_PAGE_KB = 600.0        # ... and what a browser loads for a run page


def _goals(paper_warm: float, warm: float, parts: dict, paper_sizes: dict) -> dict:
    """Issue #17's report goals, each beside the floor or baseline of this run it is judged by."""
    floor = parts["figure_floor_reused_cpu_s (same axes, no data, reused figures)"]
    largest = max(v["page_with_figures_kb"] for v in paper_sizes.values())
    return {
        "goal_run_report_cpu": (f"{paper_warm:.2f} CPU-s warm with the paper's 7 estimators, {warm:.2f} with 3 "
                                f"(goal <= {GOAL_RUN_REPORT_CPU_S}): {verdict(paper_warm <= GOAL_RUN_REPORT_CPU_S)}; "
                                f"floor: the same axes drawn with no data {floor:.2f} CPU-s (reused figures); "
                                f"where the rest goes: paper_profile_cpu_shares"),
        "goal_run_page_kb": (f"largest 7-estimator page with its figures {largest:.0f} KB "
                             f"(goal <= {GOAL_RUN_PAGE_KB:.0f}): {verdict(largest <= GOAL_RUN_PAGE_KB)}"),
    }
