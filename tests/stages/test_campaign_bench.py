"""The campaign and scale benchmarks' own arithmetic and the sizes they measure (not their timings)."""

from __future__ import annotations

import math

import pytest

import fusionctl.bench.scale as scale
from fusionctl.bench.campaign import timeline_figures


def test_growth_exponent_is_taken_between_the_two_largest_points():
    assert scale._exponent([1, 4, 16], [3.0, 4.0, 16.0]) == 1.0
    assert scale._exponent([1, 10, 60], [1.0, 2.0, 6.0]) == round(math.log(3) / math.log(6), 2)
    assert scale._exponent([1, 4], [0.0, 1.0]) is None


def test_linear_or_better_reads_every_growth_exponent_but_the_baselines():
    assert scale.linear_or_better({"a_growth_exponent": 0.9, "b_growth_exponent": 1.05,
                                   "c_growth_exponent (baseline)": 3.0}) is True
    assert scale.linear_or_better({"a_growth_exponent": 1.3}) is False
    assert scale.linear_or_better({"a_growth_exponent": None}) is None


@pytest.mark.parametrize("quick, campaign, base_s", [(False, (1, 4, 16), 6.0), (True, (1, 2, 4), 2.0)])
def test_scale_measures_the_sizes_it_names(monkeypatch, quick, campaign, base_s):
    seen = {}

    def fake_campaign(tmp, factors, fusion=True):
        seen["campaign"], seen["fusion"] = factors, fusion
        return {"campaign_wall_growth_exponent": 0.8}

    def fake_recording(tmp, base, factors):
        seen["recording"], seen["base_s"] = factors, base
        return {"recording_time_growth_exponent": 1.0}

    monkeypatch.setattr(scale, "campaign_scale", fake_campaign)
    monkeypatch.setattr(scale, "recording_scale", fake_recording)
    monkeypatch.setattr(scale, "child_usage", lambda code: (0.01, 10.0, 0.01, ""))
    figures = scale.run(quick=quick)
    assert seen == {"campaign": campaign, "fusion": not quick, "recording": (1, 10, 60), "base_s": base_s}
    assert figures["linear_or_better"] is True and "process_start_s (baseline)" in figures


def test_timeline_figures_name_the_chain_and_the_gaps():
    line = {"wall_s": 10.0, "work_s": 9.0, "cpu_s": 8.0, "critical_path_s": 7.0, "floor_s": 7.0,
            "critical_path_cpu_s": 6.0, "floor_cpu_s": 6.0,
            "utilisation": 0.45, "seconds_with_n_running": {"0": 3.0}, "idle_gap_s": 3.0,
            "first_stage_start_s": 0.0, "last_stage_end_s": 9.0, "worker_processes": 2, "bookkeeping_s": 0.5,
            "critical_path": [["r/a", 4.0], ["r/c", 3.0]],
            "idle_gaps": [{"worker": 1, "from_s": 4.0, "seconds": 2.0, "after": "r/a", "before": "r/c"}]}
    out = timeline_figures(line)
    assert out["critical_path"] == "r/a 4 -> r/c 3"
    assert out["longest_idle_gaps"] == ["2 s from 4 s before r/c"]
    assert out["bookkeeping_s"] == 0.5
    assert timeline_figures(None) == {}


def test_a_benchmark_child_that_fails_is_an_error_not_a_figure():
    from fusionctl.bench._measure import child_usage

    wall, rss_mb, cpu_s, out = child_usage("import sys; print(sys.argv[1:])", ("campaign", "x"))
    assert out.strip() == "['campaign', 'x']"
    assert wall > 0 and rss_mb > 1 and cpu_s > 0
    with pytest.raises(RuntimeError, match=r"exit 3\).*boom"):
        child_usage("import sys; sys.stderr.write('boom'); sys.exit(3)")


def test_best_of_takes_each_minimum_and_returns_the_last_result(monkeypatch):
    from fusionctl.bench import _measure

    # three calls on fake clocks: wall 5, 2, 4 s and CPU 1, 3, 2 s (each minimum from another call)
    wall = iter([0.0, 5.0, 10.0, 12.0, 20.0, 24.0])
    cpu = iter([0.0, 1.0, 1.0, 4.0, 4.0, 6.0])
    monkeypatch.setattr(_measure.time, "perf_counter", lambda: next(wall))
    monkeypatch.setattr(_measure.time, "process_time", lambda: next(cpu))
    results = iter(["a", "b", "c"])
    assert _measure.best_of(lambda: next(results), 3) == (2.0, 1.0, "c")
