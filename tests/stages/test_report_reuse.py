"""Run figures drawn on reused matplotlib figures (fusionctl.report.figure_pool) are
byte-identical to those drawn on fresh ones, whatever was drawn on them before.
No timing is asserted (the speed is `fusionctl bench report`'s)."""

from __future__ import annotations

import pytest
from tests.support.slow import slow_setup

from fusionctl.report import drawing, figure_pool, run_figures
from fusionctl.report.model import palette_for
from fusionctl.report.run_loader import load_run
from fusionctl.report.synthetic import write_synthetic_run


@pytest.fixture(scope="module")
@slow_setup
def datas(tmp_path_factory):
    """Runs that exercise every layout and its variants: an ISO run (the iso detail), a run
    without truth, one without tracker and with two estimators (other axes counts)."""
    root = tmp_path_factory.mktemp("reuse-runs")
    specs = {
        "iso": dict(path="iso", feed_mm_s=150.0, seed=3),
        "triangle": dict(path="triangle", feed_mm_s=50.0, seed=1),
        "notruth": dict(path="circle", feed_mm_s=150.0, truth=False, seed=5),
        "notracker": dict(path="triangle", feed_mm_s=150.0, tracker=False, seed=6, estimators=("rpd", "ekf")),
    }
    return {k: load_run(write_synthetic_run(root / k, **kw)) for k, kw in specs.items()}


def _pngs(data) -> dict[str, bytes]:
    with palette_for(data.estimators):
        return {f.id: f.png for f in run_figures.run_figures(data) if f.png is not None}


def test_reused_figures_draw_the_same_bytes_as_fresh_ones(datas, monkeypatch):
    monkeypatch.setenv("FUSIONCTL_REPORT_REUSE", "0")
    figure_pool.clear()
    fresh = {k: _pngs(d) for k, d in datas.items()}
    assert figure_pool.idle() == 0
    monkeypatch.setenv("FUSIONCTL_REPORT_REUSE", "1")
    # every run after every other, so each layout is reused after different data
    order = ["iso", "triangle", "notruth", "notracker", "iso", "notracker", "triangle", "notruth", "iso"]
    for k in order:
        assert _pngs(datas[k]) == fresh[k], k
    assert figure_pool.idle() > 0


def test_pool_keeps_few_figures_and_leaves_fresh_figures_alone():
    figure_pool.clear()

    @drawing.report_style
    def draw(w, reuse):
        fig, axes = drawing.new_figure(w, 2.0, reuse=reuse)
        axes[0, 0].plot([0, 1], [1, 0])
        return fig, drawing.encode_png(fig)

    fig, png = draw(3.0, False)
    assert figure_pool.idle() == 0                  # a fresh figure is not pooled
    first, png1 = draw(3.0, True)
    again, png2 = draw(3.0, True)
    assert again is first and png1 == png2 == png   # the same figure, the same bytes
    for k in range(figure_pool.MAX_FIGURES + 5):
        draw(2.0 + 0.1 * k, True)
    assert figure_pool.idle() == figure_pool.MAX_FIGURES
    figure_pool.clear()
