"""The campaign machinery on fake stages: caching, selective recomputation, failures, executors, resume.

The fakes (tests/support/campaign.py) write small deterministic files and log every call,
so "what was recomputed" is counted, not assumed.
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from click.testing import CliRunner

import tests.support.campaign as h
from tests.support.processes import child_env
from fusionctl.campaign import run_campaign
from fusionctl.campaign.cache import manifest_path
from fusionctl.cli._progress import CampaignBar, CampaignLog, Eta, campaign_progress
from fusionctl.progress import ProgressEvent
from fusionctl.campaign.root import CampaignBusyError, lock_root
from fusionctl.cli import cli
from fusionctl.errors import OutputExistsError
from fusionctl.campaign.pipeline import load_pipeline

TESTS = Path(__file__).parents[1]
N_RUN_STAGES = 1 + 1 + 5 + 1 + 1      # simulate, ingest, 5 estimators, evaluate, report per scored run
CAMPAIGN_STAGES = 2                   # calibrate (its registration maps the tracker), campaign-report


@pytest.fixture
def log(tmp_path, monkeypatch) -> Path:
    path = tmp_path / "calls.log"
    monkeypatch.setenv("FUSIONCTL_TEST_LOG", str(path))
    return path


def campaign(tmp_path: Path, root: str = "root", *, reps: int = 2, q1: float = 1.0, extra: str = "", **kw):
    pipe = load_pipeline(h.write_pipeline(tmp_path, reps=reps, q1=q1, extra=extra), check_estimators=False)
    kw.setdefault("jobs", 2)
    return run_campaign(pipe, tmp_path / root, stages=h.fake_stages(), **kw)


def statuses(summary, run: str) -> dict[str, str]:
    return {k: v["status"] for k, v in summary.runs[run]["stages"].items()}


def total_stages(reps: int) -> int:
    return CAMPAIGN_STAGES + 2 + reps * N_RUN_STAGES   # + the calibration run's simulate and ingest


def test_first_run_computes_everything_second_skips_everything(tmp_path, log):
    first = campaign(tmp_path)
    assert first.ok, first.failed
    assert first.computed_stages == total_stages(2) and first.skipped_stages == 0
    calls = h.read_log(log)
    assert len(calls) == total_stages(2) and len(set(calls)) == len(calls)  # each stage exactly once
    before = h.snapshot(tmp_path / "root")
    second = campaign(tmp_path)
    assert second.computed_stages == 0 and second.skipped_stages == total_stages(2)
    assert h.read_log(log) == calls                                          # nothing ran
    assert h.snapshot(tmp_path / "root") == before
    summary = json.loads((tmp_path / "root" / "campaign-summary.json").read_text())
    assert summary["runs"]["triangle_f150_r01"]["status"] == "ok"
    assert summary["runs"]["calibration_f100_r01"]["reference"] is True
    assert summary["skipped_stages"] == total_stages(2) and summary["failed"] == []


def test_changing_one_estimator_recomputes_only_what_depends_on_it(tmp_path, log):
    campaign(tmp_path)
    before = h.snapshot(tmp_path / "root")
    n = len(h.read_log(log))
    s = campaign(tmp_path, q1=1.5)
    new_calls = h.read_log(log)[n:]
    expected = {f"estimate triangle_f150_r0{i}/ekf-q1" for i in (1, 2)} | \
        {f"evaluate triangle_f150_r0{i}" for i in (1, 2)} | \
        {f"report triangle_f150_r0{i}" for i in (1, 2)} | {"campaign-report root"}
    assert set(new_calls) == expected and len(new_calls) == len(expected)
    assert s.computed_stages == len(expected)
    st = statuses(s, "triangle_f150_r01")
    assert st["estimate-ekf-q1"] == "computed" and st["estimate-ekf-q2"] == "skipped"
    assert st["ingest"] == "skipped" and st["estimate-rpd"] == "skipped"
    after = h.snapshot(tmp_path / "root")
    changed = {k for k in after if after[k] != before.get(k)}
    assert "triangle_f150_r01/estimates/ekf-q1.parquet" in changed
    assert "triangle_f150_r01/estimates/ekf-q2.parquet" not in changed
    assert "triangle_f150_r01/evaluation/metrics.json" in changed


def test_edited_code_recomputes_edited_plugin_recomputes_its_estimates(tmp_path, log, monkeypatch):
    """The keys carry fusionctl's source digest and each plugin module's SHA-256: a changed
    checkout recomputes everything, a changed estimator module only what depends on it."""
    from fusionctl.campaign import cache, plugins

    campaign(tmp_path)
    n = len(h.read_log(log))
    real = plugins.plugin_identity

    def edited(name):
        ident = dict(real(name))
        if name == "ekf":
            ident["source_sha256"] = "0" * 64          # as if fusionctl_estimators/ekf.py was edited
        return ident

    monkeypatch.setattr("fusionctl.campaign.plan.plugin_identity", edited)
    s = campaign(tmp_path)
    new_calls = h.read_log(log)[n:]
    assert {c.split()[0] for c in new_calls} == {"estimate", "evaluate", "report", "campaign-report"}
    assert all("/ekf-" in c for c in new_calls if c.startswith("estimate"))
    assert statuses(s, "triangle_f150_r01")["estimate-rpd"] == "skipped"
    monkeypatch.setattr(cache, "code_version", lambda: "0.1.0+edited")
    s = campaign(tmp_path)
    assert s.computed_stages == total_stages(2) and s.skipped_stages == 0


def test_source_digest_follows_every_stage_file_but_not_the_cli(tmp_path):
    from fusionctl.campaign.cache import source_digest

    pkg = tmp_path / "pkg"
    (pkg / "core").mkdir(parents=True)
    (pkg / "cli").mkdir()
    (pkg / "core" / "maths.py").write_text("X = 1\n")
    (pkg / "cli" / "main.py").write_text("print()\n")
    (tmp_path / "templates").mkdir()
    (tmp_path / "templates" / "run.html.j2").write_text("{{ x }}\n")
    (pkg / "templates").symlink_to(tmp_path / "templates")      # linked in, as schemas/ and reports/
    first = source_digest(pkg)
    (pkg / "cli" / "main.py").write_text("print('changed')\n")
    assert source_digest(pkg) == first
    (tmp_path / "templates" / "run.html.j2").write_text("{{ y }}\n")
    second = source_digest(pkg)
    assert second != first
    (pkg / "core" / "maths.py").write_text("X = 2\n")
    assert source_digest(pkg) not in (first, second)


def test_plugin_identity_hashes_the_entry_point_module():
    import hashlib

    import fusionctl_estimators.fk as fk_module
    from fusionctl.campaign.plugins import plugin_identity

    ident = plugin_identity("fk")
    assert ident["entry_point"] == "fusionctl_estimators.fk:FKEstimator"
    assert ident["source_sha256"] == hashlib.sha256(Path(fk_module.__file__).read_bytes()).hexdigest()


def test_force_recomputes_every_stage_but_the_simulation(tmp_path, log):
    campaign(tmp_path)
    before = h.snapshot(tmp_path / "root")
    s = campaign(tmp_path, force=True)
    assert s.computed_stages == total_stages(2) - 3 and s.skipped_stages == 3
    assert statuses(s, "triangle_f150_r01")["simulate"] == "skipped"
    assert statuses(s, "triangle_f150_r01")["ingest"] == "computed"
    assert h.snapshot(tmp_path / "root") == before          # deterministic stages, same bytes


def test_lost_or_unrecorded_outputs_are_recomputed(tmp_path, log):
    campaign(tmp_path)
    root = tmp_path / "root"
    run = root / "triangle_f150_r01"
    before = h.snapshot(root)
    n = len(h.read_log(log))
    (run / "estimates" / "rpd.parquet").unlink()               # an output lost
    manifest_path(run, "report").unlink()                      # a stage killed before its manifest
    (run / "estimates" / ".tmp-ekf-q1.parquet.x1y2").write_text("half")   # an interrupted write
    s = campaign(tmp_path)
    assert sorted(h.read_log(log)[n:]) == ["estimate triangle_f150_r01/rpd", "report triangle_f150_r01"]
    assert s.computed_stages == 2                              # same bytes again: nothing downstream reran
    assert h.snapshot(root) == before
    # An output changed behind the campaign's back is not taken for the stage's own.
    (run / "evaluation" / "metrics.json").write_text("{}")
    s = campaign(tmp_path)
    assert statuses(s, "triangle_f150_r01")["evaluate"] == "computed"
    assert h.snapshot(root) == before


def test_a_failing_run_or_estimator_never_stops_the_others(tmp_path, log):
    campaign(tmp_path, reps=3)
    root = tmp_path / "root"
    (root / "triangle_f150_r02" / "fail-ingest").write_text("")
    s = campaign(tmp_path, reps=3, force=True,
                 extra="\n[[estimators]]\nname = \"ekf\"\nlabel = \"ekf-bad\"\nconfig = { fail = true }\n")
    assert not s.ok
    failed = {(f["run"], f["stage"]): f["error"] for f in s.failed}
    assert "injected failure of ingest" in failed[("triangle_f150_r02", "ingest")]
    assert "fail-ingest, line 1" in failed[("triangle_f150_r02", "ingest")]
    for r in ("triangle_f150_r01", "triangle_f150_r03"):
        assert "covariance not positive definite" in failed[(r, "estimate-ekf-bad")]
        st = statuses(s, r)
        assert st["evaluate"] == "computed" and st["report"] == "computed"
        metrics = json.loads((root / r / "evaluation" / "metrics.json").read_text())
        assert sorted(metrics["estimators"]) == ["ekf-q1", "ekf-q2", "fk-calibrated", "fk-nominal", "rpd"]
        assert not (root / r / "estimates" / "ekf-bad.parquet").exists()
    assert len(s.failed) == 3                                  # every failure listed, each once
    st = statuses(s, "triangle_f150_r02")
    assert st["ingest"] == "failed" and st["estimate-rpd"] == "blocked" and st["evaluate"] == "blocked"
    assert s.runs["triangle_f150_r02"]["status"] == "failed"
    assert s.runs["triangle_f150_r01"]["status"] == "partial"   # scored, but one of its estimators failed
    assert "estimate-ekf-bad: " in s.runs["triangle_f150_r01"]["error"]
    assert s.campaign["campaign-report"]["status"] == "computed"
    page = (root / "report" / "index.html").read_text()
    assert "triangle_f150_r02: failed" in page and "triangle_f150_r01: partial" in page


def test_a_stage_that_fails_before_writing_leaves_no_stale_output(tmp_path, log):
    campaign(tmp_path)
    root = tmp_path / "root"
    assert (root / "triangle_f150_r01" / "estimates" / "ekf-q1.parquet").exists()
    pipe_text = h.PIPELINE.format(reps=2, q1=1.0).replace("config = { q = 1.0 }", "config = { q = 1.0, fail = true }")
    (tmp_path / "fake.toml").write_text(pipe_text)
    s = run_campaign(load_pipeline(tmp_path / "fake.toml", check_estimators=False), root,
                     stages=h.fake_stages(), jobs=1)
    assert statuses(s, "triangle_f150_r01")["estimate-ekf-q1"] == "failed"
    # The old estimate of that label is gone, so the evaluation cannot score it silently.
    assert not (root / "triangle_f150_r01" / "estimates" / "ekf-q1.parquet").exists()
    assert not manifest_path(root / "triangle_f150_r01", "estimate-ekf-q1").exists()
    metrics = json.loads((root / "triangle_f150_r01" / "evaluation" / "metrics.json").read_text())
    assert "ekf-q1" not in metrics["estimators"] and "ekf-q2" in metrics["estimators"]


def test_removed_estimator_outputs_are_pruned(tmp_path, log):
    campaign(tmp_path)
    root = tmp_path / "root"
    text = h.PIPELINE.format(reps=2, q1=1.0)
    text = text.replace('[[estimators]]\nname = "ekf"\nlabel = "ekf-q2"\nconfig = { q = 2.0 }\n', "")
    (tmp_path / "fake.toml").write_text(text)
    s = run_campaign(load_pipeline(tmp_path / "fake.toml", check_estimators=False), root,
                     stages=h.fake_stages(), jobs=1)
    assert s.ok
    assert not (root / "triangle_f150_r01" / "estimates" / "ekf-q2.parquet").exists()
    metrics = json.loads((root / "triangle_f150_r01" / "evaluation" / "metrics.json").read_text())
    assert "ekf-q2" not in metrics["estimators"]


def test_jobs_1_and_jobs_2_give_the_same_bytes(tmp_path, log):
    a = campaign(tmp_path, "one", jobs=1)
    b = campaign(tmp_path, "two", jobs=2)
    assert a.ok and b.ok
    assert h.snapshot(tmp_path / "one") == h.snapshot(tmp_path / "two")


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_results_as_local(tmp_path, log):
    distributed = pytest.importorskip("distributed")
    local = campaign(tmp_path, "local", jobs=2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        dask = campaign(tmp_path, "dask", executor="dask", scheduler=cluster.scheduler_address)
        assert dask.ok and dask.executor == "dask"
        assert dask.computed_stages == local.computed_stages
        assert h.snapshot(tmp_path / "dask") == h.snapshot(tmp_path / "local")
        again = campaign(tmp_path, "dask", executor="dask", scheduler=cluster.scheduler_address)
        assert again.computed_stages == 0


DRIVER = """\
import sys
sys.path.insert(0, {repo!r})
import tests.support.campaign as h
from fusionctl.campaign import run_campaign
from fusionctl.campaign.pipeline import load_pipeline
if __name__ == "__main__":
    pipe = load_pipeline({pipeline!r}, check_estimators=False)
    s = run_campaign(pipe, {root!r}, jobs=2, stages=h.fake_stages())
    sys.exit(0 if s.ok else 1)
"""


@pytest.mark.slow
def test_sigkill_at_any_moment_then_resume_equals_an_uninterrupted_run(tmp_path, log, monkeypatch):
    reference = campaign(tmp_path, "reference", reps=3)
    assert reference.ok
    want = h.snapshot(tmp_path / "reference")
    pipeline = h.write_pipeline(tmp_path, reps=3)
    for kill_after in (4, 11):       # early (ingest/calibrate) and mid-way (estimators)
        root = tmp_path / f"killed{kill_after}"
        klog = tmp_path / f"kill{kill_after}.log"
        script = tmp_path / "driver.py"
        script.write_text(DRIVER.format(repo=str(TESTS.parent), pipeline=str(pipeline), root=str(root)))
        env = child_env(FUSIONCTL_TEST_LOG=str(klog), FUSIONCTL_TEST_SLEEP="0.15")
        proc = subprocess.Popen([sys.executable, str(script)], env=env)
        deadline = time.monotonic() + 60
        while len(h.read_log(klog)) < kill_after and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, "the campaign finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        time.sleep(0.5)
        n_at_kill = len(h.read_log(klog))
        time.sleep(0.5)
        assert len(h.read_log(klog)) == n_at_kill, "workers kept running after the campaign was killed"
        monkeypatch.setenv("FUSIONCTL_TEST_LOG", str(klog))
        resumed = run_campaign(load_pipeline(pipeline, check_estimators=False), root, stages=h.fake_stages(),
                               jobs=2)
        assert resumed.ok, resumed.failed
        assert resumed.skipped_stages >= 1                        # work finished before the kill was kept
        assert h.snapshot(root) == want


def test_root_must_be_new_or_this_campaigns(tmp_path, log):
    foreign = tmp_path / "root"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("precious")
    with pytest.raises(OutputExistsError, match="not a fusionctl campaign root"):
        campaign(tmp_path)
    assert (foreign / "thesis.tex").read_text() == "precious" and not (foreign / ".fusionctl").exists()
    campaign(tmp_path, "mine")
    other = h.PIPELINE.format(reps=2, q1=1.0).replace('name = "fake"', 'name = "other"')
    (tmp_path / "other.toml").write_text(other)
    with pytest.raises(OutputExistsError, match="holds the campaign of pipeline 'fake'"):
        run_campaign(load_pipeline(tmp_path / "other.toml", check_estimators=False), tmp_path / "mine",
                     stages=h.fake_stages())


def test_one_campaign_at_a_time_per_root(tmp_path, log):
    root = tmp_path / "root"
    with lock_root(root):
        with pytest.raises(CampaignBusyError, match="another fusionctl campaign is running"):
            campaign(tmp_path)


def test_existing_runs_by_glob_with_leave_one_out(tmp_path, log):
    recordings = tmp_path / "recordings"
    (tmp_path / "sim.toml").write_text('[simulate]\nseed = 3\n[[simulate.runs]]\npath = "circle"\n'
                                       'feed_mm_s = 150.0\nrepetitions = 3\n')
    h.simulate_runs(tmp_path / "sim.toml", recordings)
    (tmp_path / "lab.toml").write_text(
        'name = "lab"\n[runs]\nglob = "recordings/circle_*"\n[registration]\nmode = "leave-one-out"\n'
        '[[estimators]]\nname = "rpd"\n')
    pipe = load_pipeline(tmp_path / "lab.toml", check_estimators=False)
    before = (h.snapshot(recordings), sorted(recordings.rglob("*")))
    s = run_campaign(pipe, tmp_path / "out", stages=h.fake_stages(), jobs=1)
    assert s.ok, s.failed
    assert sorted(s.runs) == ["circle_f150_r01", "circle_f150_r02", "circle_f150_r03"]
    # The recordings lie outside --root: processed as copies in the root, left as they were.
    assert (h.snapshot(recordings), sorted(recordings.rglob("*"))) == before
    out = tmp_path / "out"
    reg1 = json.loads((out / "circle_f150_r01" / "evaluation" / "registration.json").read_text())
    reg2 = json.loads((out / "circle_f150_r02" / "evaluation" / "registration.json").read_text())
    # Each run's registration comes from the other repetitions, so no two are the same.
    assert reg1["mode"] == "leave-one-out" and reg1["reg"] != reg2["reg"]
    assert (tmp_path / "out" / "report" / "index.html").is_file()
    # The recordings' own folder may be the root when it holds nothing but the runs and the pipeline.
    (recordings / "lab.toml").write_text((tmp_path / "lab.toml").read_text().replace("recordings/", ""))
    s = run_campaign(load_pipeline(recordings / "lab.toml", check_estimators=False), recordings,
                     stages=h.fake_stages(), jobs=1)
    assert s.ok and (recordings / "report" / "index.html").is_file()


def test_cli_json_summary_and_exit_status(tmp_path, log, monkeypatch):
    monkeypatch.setattr("fusionctl.campaign.runner.default_stages", h.fake_stages)
    pipeline = h.write_pipeline(tmp_path)
    runner = CliRunner()
    # The shipped plugins do not know the fakes' config keys: check names only.
    monkeypatch.setattr("fusionctl.campaign.pipeline._check_estimators", lambda pipe, text: None)
    res = runner.invoke(cli, ["campaign", str(pipeline), "--root", str(tmp_path / "root"), "--json", "-j", "1"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["computed_stages"] == total_stages(2) and doc["skipped_stages"] == 0 and doc["failed"] == []
    assert doc["runs"]["triangle_f150_r01"]["stages"]["simulate"]["status"] == "computed"
    assert doc["runs"]["triangle_f150_r02"]["status"] == "ok" and doc["elapsed_s"] > 0
    assert "\r" not in res.stderr                     # no progress bar when stderr is not a terminal
    (tmp_path / "root" / "triangle_f150_r01" / "fail-evaluate").write_text("")
    res = runner.invoke(cli, ["campaign", str(pipeline), "--root", str(tmp_path / "root"), "--force"])
    assert res.exit_code == 1
    assert "failed: triangle_f150_r01, evaluate: " in res.stderr and "injected failure" in res.stderr
    assert "1 failed" in res.stdout and "Traceback" not in res.stderr
    res = runner.invoke(cli, ["--debug", "campaign", str(pipeline), "--root", str(tmp_path / "root")])
    assert res.exit_code == 1
    assert "--- triangle_f150_r01/evaluate" in res.stderr and "Traceback" in res.stderr


def test_cli_option_errors_exit_2(tmp_path):
    pipeline = h.write_pipeline(tmp_path)
    runner = CliRunner()
    res = runner.invoke(cli, ["campaign", str(pipeline), "--root", str(tmp_path / "r"), "--executor", "slurm"])
    assert res.exit_code == 2 and "slurm" in res.output
    res = runner.invoke(cli, ["campaign", "demo", "--root", str(tmp_path / "r"), "--scheduler", "tcp://x:1"])
    assert res.exit_code == 2 and "--scheduler is only used with --executor dask" in res.stderr
    res = runner.invoke(cli, ["campaign", "demo", "--root", str(tmp_path / "r"), "--executor", "dask"])
    assert res.exit_code == 2 and "needs --scheduler" in res.stderr
    res = runner.invoke(cli, ["campaign", "demo", "--root", str(tmp_path / "r"), "--jobs", "0"])
    assert res.exit_code == 2
    assert not (tmp_path / "r").exists()


def test_progress_line_counts_runs_stages_and_eta(tmp_path, log):
    out = io.StringIO()
    progress = CampaignBar(out, min_interval_s=0.0)
    s = campaign(tmp_path, progress=progress)
    progress.close()
    assert s.ok
    text = out.getvalue()
    last = text.rstrip("\n").split("\r")[-1].replace("\x1b[K", "")
    assert "runs 3/3" in last and f"stages {total_stages(2)}/{total_stages(2)}" in last
    assert "ETA" in text and "running" in text
    counts = Counter(part.split("|")[0].strip() for part in text.split("\r") if part)
    assert set(counts) == {"fake"}


def test_a_new_repetition_is_simulated_and_processed_alone(tmp_path, log):
    campaign(tmp_path, reps=2)
    n = len(h.read_log(log))
    s = campaign(tmp_path, reps=3)
    assert s.ok
    new_calls = h.read_log(log)[n:]
    r3 = [c for c in new_calls if "triangle_f150_r03" in c]
    assert len(r3) == N_RUN_STAGES and set(new_calls) - set(r3) == {"campaign-report root"}
    # A different seed changes every simulated run, hence everything downstream.
    text = h.PIPELINE.format(reps=3, q1=1.0).replace("seed = 7", "seed = 8")
    (tmp_path / "fake.toml").write_text(text)
    s = run_campaign(load_pipeline(tmp_path / "fake.toml", check_estimators=False), tmp_path / "root",
                     stages=h.fake_stages(), jobs=2)
    assert s.computed_stages == total_stages(3) and s.skipped_stages == 0


def test_progress_names_the_running_stages_and_holds_the_eta_until_stable():
    out = io.StringIO()
    p = CampaignBar(out, min_interval_s=0.0)
    for k in range(10):
        p(ProgressEvent("ingest", "state", item=f"r{k}", status="pending"))
    p(ProgressEvent("campaign", "start", total=10, message="demo"))
    p(ProgressEvent("ingest", "state", item="r0", status="running"))
    p(ProgressEvent("ingest", "state", item="r1", status="running"))
    line = p.line()
    assert line.startswith("demo | [....................] | runs 0/10 | stages 0/10")
    assert "2 running: ingest r0, ingest r1" in line and "ETA" not in line
    p(ProgressEvent("ingest", "state", item="r0", status="computed", seconds=1.0))
    assert "runs 1/10 | stages 1/10" in p.line()
    assert "ETA" not in p.line()                  # one finished stage is no basis for an ETA
    eta = Eta(alpha=0.5, min_stages=3)
    eta.observe(10.0, (2, 0, 10))
    assert eta.remaining(10.0) is None
    eta.observe(30.0, (3, 0, 10))                 # 10 s per stage, 7 left: 70 s
    assert eta.remaining(30.0) == pytest.approx(70.0) and eta.remaining(40.0) == pytest.approx(60.0)
    eta.observe(31.0, (4, 0, 10))                 # raw 31/4*6 = 46.5; smoothed with 69 left: 57.75
    assert eta.remaining(31.0) == pytest.approx(0.5 * 46.5 + 0.5 * 69.0)


def test_piped_progress_prints_one_line_per_finished_stage(tmp_path, log):
    out = io.StringIO()
    s = campaign(tmp_path, progress=CampaignLog(out))
    assert s.ok
    lines = out.getvalue().splitlines()
    assert len(lines) == total_stages(2) and "\r" not in out.getvalue()
    status, stage, run, seconds, unit = lines[0].split()
    assert status == "computed" and stage == "simulate" and unit == "s" and float(seconds) >= 0
    assert {ln.split()[2] for ln in lines} >= {"triangle_f150_r01", "campaign"}
    assert campaign_progress().__class__ is CampaignLog          # pytest's stderr is not a terminal


def test_campaign_sends_progress_events_only(tmp_path, log, capsys):
    events: list[ProgressEvent] = []
    s = campaign(tmp_path, progress=events.append)
    assert s.ok and all(isinstance(e, ProgressEvent) for e in events)
    n = total_stages(2)
    pending = [e for e in events if e.kind == "state" and e.status == "pending"]
    assert len(pending) == n and events[:n] == pending               # every planned stage, first
    assert events[n] == ProgressEvent("campaign", "start", total=n, message="fake")
    finished = [e for e in events if e.kind == "state" and e.status in ("computed", "skipped")]
    assert len(finished) == n and {e.item for e in finished} >= {"triangle_f150_r01", ""}
    assert ("", "campaign-report") in {(e.item, e.stage) for e in finished}
    assert capsys.readouterr().err == ""                             # nothing drawn without a drawer
