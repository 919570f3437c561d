"""The real stages under the campaign: Dask LocalCluster = local executor, SIGKILL + resume = uninterrupted.

One small simulated campaign (two triangle repetitions, each registered on the other,
three estimators) is processed once locally; the same root is then processed again on
a Dask cluster and by a `fusionctl campaign` process killed mid-way and resumed. Each
time the scored outputs must be byte-identical to the first run's. (The calibration
stage and the calibration-run registration are exercised by tests/cli/test_demo.py.)
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from tests.support.processes import CLI, child_env

from fusionctl.campaign import run_campaign

pytestmark = pytest.mark.slow          # the real stages end to end

PIPELINE = """\
name = "e2e"
robot = "ur5e"

[simulate]
seed = 5
[[simulate.runs]]
path = "triangle"
feed_mm_s = 150.0
repetitions = 2

[registration]
mode = "leave-one-out"

[report]
runs = false
campaign = false

[[estimators]]
name = "rpd"
[[estimators]]
name = "fk"
[[estimators]]
name = "complementary"
config = { crossover_hz_optical = 1.0 }
"""


def scored_outputs(root: Path) -> dict[str, bytes]:
    files = []
    for run in sorted(root.glob("triangle_*")):
        files += sorted((run / "estimates").glob("*.parquet"))
        files += [run / "evaluation" / "metrics.json", run / "evaluation" / "registration.json"]
    return {f.relative_to(root).as_posix(): f.read_bytes() for f in files}


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    base = tmp_path_factory.mktemp("e2e")
    pipeline = base / "e2e.toml"
    pipeline.write_text(PIPELINE)
    root = base / "root"
    summary = run_campaign(pipeline, root, jobs=2)
    assert summary.ok, summary.failed
    outputs = scored_outputs(root)
    assert len(outputs) == 2 * (3 + 2)
    return pipeline, root, outputs


def test_metrics_hold_every_estimator_registered_on_the_other_repetition(campaign):
    import json

    _, root, _ = campaign
    m = json.loads((root / "triangle_f150_r01" / "evaluation" / "metrics.json").read_text())
    assert sorted(m["estimators"]) == ["complementary", "fk", "rpd"]
    assert m["registration"]["mode"] == "leave-one-out"
    assert m["registration"]["fitted_on"] == ["triangle_f150_r02"]
    est = __import__("polars").read_parquet(root / "triangle_f150_r01" / "estimates" / "complementary.parquet")
    meta = __import__("fusionctl.io.parquet", fromlist=["read_metadata"]).read_metadata(
        root / "triangle_f150_r01" / "estimates" / "complementary.parquet")
    # The pipeline's config reached the plugin.
    assert meta["estimator"]["config"]["crossover_hz_optical"] == 1.0 and len(est) > 100


def test_dask_local_cluster_gives_byte_identical_results(campaign):
    distributed = pytest.importorskip("distributed")
    pipeline, root, want = campaign
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        s = run_campaign(pipeline, root, executor="dask", scheduler=cluster.scheduler_address, force=True)
    assert s.ok, s.failed
    assert s.skipped_stages == 2 and s.computed_stages == 2 * (1 + 3 + 1)   # all but the simulations
    assert scored_outputs(root) == want


def test_sigkill_mid_campaign_then_resume_gives_byte_identical_results(campaign):
    pipeline, root, want = campaign
    start = time.time()
    cmd = [*CLI, "campaign", str(pipeline), "--root", str(root), "--force", "--jobs", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=child_env())

    def fresh_manifests() -> int:
        return sum(1 for m in root.glob("*/.fusionctl/*.json")
                   if m.name != "digests.json" and m.stat().st_mtime > start)

    deadline = time.monotonic() + 120
    while fresh_manifests() < 4 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the campaign finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    resumed = run_campaign(pipeline, root, jobs=2)
    assert resumed.ok, resumed.failed
    assert resumed.skipped_stages >= 4 + 2           # finished before the kill (+ the simulations)
    assert resumed.computed_stages >= 1              # and the rest was completed now
    assert scored_outputs(root) == want
