"""Scale: how time and memory grow with a campaign's runs and with a recording's length.

Figures (measured in this run, in a temporary folder, each point in a fresh process):
  campaign_<k>x          a simulated campaign of k times the base runs (triangle at 150 mm/s,
                         repetitions; rpd, fk, complementary, ekf; self registration), run
                         with --jobs 2 from nothing: wall s, summed stage s, per-run stage s,
                         peak RSS of the campaign process and of the largest worker (MB)
  recording_<k>x         `ingest_run` of a recording k times the base length (the ingest
                         benchmark's generated 500 Hz RTDE + IMU + optical + tracker run):
                         wall s, peak RSS MB, beside a bare polars.read_csv of its RTDE file
                         (the baseline: what reading it alone costs) in the same run
  *_growth_exponent      log(cost ratio) / log(size ratio) between the two largest points:
                         1 = linear, below 1 = better (fixed costs), above 1 = worse
  linear_or_better       every growth exponent of time and memory at most 1.1 (linear, with
                         a tenth for noise)
Full: campaign 1x/4x/16x of 1 run, recordings 1x/10x/60x of 6 s. ``quick`` (a smoke run
for 2 busy cores): campaign 1x/2x/4x with rpd and fk only, recordings 1x/10x/60x of 2 s.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

from fusionctl.bench._measure import child_usage
from fusionctl.bench.ingest import write_recording

PIPELINE = """name = "scale"
description = "bench scale: triangle at 150 mm/s, {reps} repetition(s)"
robot = "ur5e"
tool = "sensing-unit"

[simulate]
seed = 7

[[simulate.runs]]
path = "triangle"
feed_mm_s = 150.0
repetitions = {reps}

[registration]
mode = "self"
source = "rpd"

[[estimators]]
name = "rpd"

[[estimators]]
name = "fk"

{more}"""
FUSION_ESTIMATORS = """
[[estimators]]
name = "complementary"

[[estimators]]
name = "ekf"
"""

_CAMPAIGN_CHILD = """
import json, resource, time
from fusionctl.campaign.runner import run_campaign
t0 = time.perf_counter()
s = run_campaign({pipe!r}, {root!r}, jobs=2)
wall = time.perf_counter() - t0
print(json.dumps({{"wall_s": wall, "stage_s": sum(s.stage_seconds().values()), "runs": len(s.runs),
                  "failed": len(s.failed),
                  "parent_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "worker_peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}}))
"""


CAMPAIGN_FACTORS = (1, 4, 16)          # times the base campaign's runs
QUICK_CAMPAIGN_FACTORS = (1, 2, 4)
RECORDING_FACTORS = (1, 10, 60)        # times the base recording's length
RECORDING_BASE_S = {False: 6.0, True: 2.0}   # by quick
LINEAR_TOLERANCE = 1.1


def _exponent(sizes: list[float], costs: list[float]) -> float | None:
    """Growth exponent between the two largest points (1 = linear)."""
    (s0, c0), (s1, c1) = list(zip(sizes, costs))[-2:]
    if c0 <= 0 or c1 <= 0 or s1 == s0:
        return None
    return round(math.log(c1 / c0) / math.log(s1 / s0), 2)


def campaign_scale(tmp: Path, factors: tuple[int, ...], fusion: bool = True) -> dict:
    out: dict = {}
    walls, stages, rss = [], [], []
    for k in factors:
        pipe = tmp / f"scale{k}.toml"
        pipe.write_text(PIPELINE.format(reps=k, more=FUSION_ESTIMATORS if fusion else ""), encoding="utf-8")
        # wait4's peak RSS is the largest of the campaign process and its reaped workers
        _, tree_rss, _, text = child_usage(_CAMPAIGN_CHILD.format(pipe=str(pipe), root=str(tmp / f"campaign{k}")))
        doc = json.loads(text.strip().splitlines()[-1])
        walls.append(doc["wall_s"])
        stages.append(doc["stage_s"])
        rss.append(tree_rss)
        out[f"campaign_{k}x"] = {"runs": doc["runs"], "failed_stages": doc["failed"],
                                 "wall_s": round(doc["wall_s"], 1), "stage_s": round(doc["stage_s"], 1),
                                 "stage_s_per_run": round(doc["stage_s"] / max(doc["runs"], 1), 2),
                                 "parent_peak_rss_mb": round(doc["parent_peak_rss_mb"]),
                                 "worker_peak_rss_mb": round(doc["worker_peak_rss_mb"])}
    out["campaign_wall_growth_exponent"] = _exponent(list(factors), walls)
    out["campaign_stage_time_growth_exponent"] = _exponent(list(factors), stages)
    out["campaign_peak_rss_growth_exponent"] = _exponent(list(factors), rss)
    return out


def recording_scale(tmp: Path, base_s: float, factors: tuple[int, ...]) -> dict:
    out: dict = {}
    walls, rss, bare = [], [], []
    for k in factors:
        run = write_recording(tmp / f"rec{k}", base_s * k)
        rtde_file = run / "raw" / "rtde.csv"
        wall, peak, _, _ = child_usage(f"from fusionctl.stages.ingest import ingest_run; ingest_run({str(run)!r})")
        bare_wall, bare_rss, _, _ = child_usage(f"import polars as pl; pl.read_csv({str(rtde_file)!r}, separator=' ')")
        walls.append(wall)
        rss.append(peak)
        bare.append(bare_wall)
        out[f"recording_{k}x"] = {"duration_s": base_s * k, "rtde_mb": round(rtde_file.stat().st_size / 1e6, 1),
                                  "ingest_s": round(wall, 2), "peak_rss_mb": round(peak),
                                  "bare_read_s (baseline)": round(bare_wall, 2),
                                  "bare_read_peak_rss_mb (baseline)": round(bare_rss),
                                  "ingest_vs_bare_read": round(wall / bare_wall, 1) if bare_wall > 0 else None}
    out["recording_time_growth_exponent"] = _exponent(list(factors), walls)
    out["recording_bare_read_growth_exponent (baseline)"] = _exponent(list(factors), bare)
    out["recording_peak_rss_growth_exponent"] = _exponent(list(factors), rss)
    return out


def linear_or_better(figures: dict) -> bool | None:
    """True when every time and memory growth exponent in ``figures`` is at most
    ``LINEAR_TOLERANCE`` (None: none could be computed); the baselines' exponents do not count."""
    exps = [v for k, v in figures.items() if k.endswith("_growth_exponent") and v is not None]
    return all(v <= LINEAR_TOLERANCE for v in exps) if exps else None


def run(quick: bool = False) -> dict:
    with tempfile.TemporaryDirectory(prefix="fusionctl-bench-scale-") as tmp:
        tmp = Path(tmp)
        figures = campaign_scale(tmp, QUICK_CAMPAIGN_FACTORS if quick else CAMPAIGN_FACTORS, fusion=not quick)
        figures.update(recording_scale(tmp, RECORDING_BASE_S[quick], RECORDING_FACTORS))
        figures["process_start_s (baseline)"] = round(child_usage("pass")[0], 3)
        figures["linear_or_better"] = linear_or_better(figures)
        return figures
