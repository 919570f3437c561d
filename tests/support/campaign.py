"""Fake stages for the campaign machinery tests: small deterministic files, every call logged.

Each fake writes outputs that are a pure function of its inputs (so reruns and other
executors can be compared byte for byte) and appends ``<stage> <id>`` to the file named
by $FUSIONCTL_TEST_LOG, which counts (re)computations across worker processes. A stage
fails when its run holds a file ``fail-<stage>`` (or ``fail-estimate-<label>``) or when
its config asks to. $FUSIONCTL_TEST_SLEEP makes every stage sleep (seconds), for the
kill test; $FUSIONCTL_TEST_BUSY makes every stage burn a fixed amount of CPU.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

from fusionctl.campaign.tasks import StageFunctions
from fusionctl.config import load_toml
from fusionctl.errors import DataError, EstimatorError
from fusionctl.io.atomic import atomic_dir, write_text
from fusionctl.rundir import write_run_toml


def _log(stage: str, ident: str) -> None:
    path = os.environ.get("FUSIONCTL_TEST_LOG")
    if path:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, f"{stage} {ident}\n".encode())
        finally:
            os.close(fd)
    delay = float(os.environ.get("FUSIONCTL_TEST_SLEEP", "0") or 0)
    if delay:
        time.sleep(delay)
    if os.environ.get("FUSIONCTL_TEST_BUSY"):   # CPU-bound stages, for scaling experiments
        acc = 0
        for i in range(1_500_000):
            acc = (acc * 31 + i) % 1_000_003


def _sha(*parts: bytes | str) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode() if isinstance(p, str) else p)
        h.update(b"\0")
    return h.hexdigest()


def _maybe_fail(run_dir: Path, stage: str) -> None:
    if (run_dir / f"fail-{stage}").exists():
        raise DataError(f"injected failure of {stage}", file=run_dir / f"fail-{stage}", line=1)


def run_names(spec: dict) -> list[str]:
    names = []
    for entry in spec.get("runs", []):
        for rep in range(1, int(entry.get("repetitions", 1)) + 1):
            names.append(f"{entry['path']}_f{int(entry['feed_mm_s'])}_r{rep:02d}")
    return names


def simulate_runs(pipeline_file: str | Path, out_dir: str | Path) -> list[Path]:
    """Every run of a pipeline's [simulate] table, the fake way (a test's input recordings)."""
    doc = load_toml(pipeline_file)
    return [Path(fake_simulate(doc=doc, pipeline_file=str(pipeline_file), root=str(out_dir), run=n)["dir"])
            for n in run_names(doc["simulate"])]


def fake_simulate(*, doc: dict, pipeline_file: str, root: str, run: str) -> dict:
    spec = doc["simulate"]
    seed = int(spec.get("seed", 0))
    _log("simulate", run)
    path, feed, _ = run.split("_")
    with atomic_dir(Path(root) / run) as tmp:
        write_run_toml(tmp, {"path": path, "feed_mm_s": float(feed[1:]), "repetition": int(run[-2:]),
                             "robot": "ur5e", "seed": seed, "simulated": True,
                             "devices": {"robot": {"file": "raw/rtde.csv", "format": "rtde"}}})
        (tmp / "raw").mkdir()
        (tmp / "raw" / "rtde.csv").write_text(f"timestamp actual_q_0\n{seed} {_sha(run, str(seed))}\n")
        (tmp / "truth").mkdir()
        (tmp / "truth" / "truth.parquet").write_text(_sha("truth", run, str(seed)))
    return {"dir": str(Path(root) / run)}


def fake_ingest(*, run_dir: str, formats=None, rates=None) -> dict:
    rd = Path(run_dir)
    _log("ingest", rd.name)
    _maybe_fail(rd, "ingest")
    raw = (rd / "raw" / "rtde.csv").read_bytes()
    digest = _sha(raw, json.dumps(rates))
    write_text(rd / "streams" / "robot.txt", digest + "\n")
    write_text(rd / "aligned" / "robot.txt", _sha(digest, "aligned") + "\n")
    write_text(rd / "timing.json", json.dumps({"reference": "robot", "digest": digest}) + "\n")
    return {}


def fake_calibrate(*, run_dirs, out, robot=None, options=None) -> dict:
    _log("calibrate", ",".join(Path(d).name for d in run_dirs))
    for d in run_dirs:
        _maybe_fail(Path(d), "calibrate")
    parts = [(Path(d) / "aligned" / "robot.txt").read_text() for d in run_dirs]
    write_text(out, f'robot = "{robot or "ur5e"}"\ndigest = "{_sha(*parts, json.dumps(options))}"\n')
    return {"file": out}


def fake_estimate(*, run_dir, name, label, values=None, calibration=None, robot=None) -> dict:
    rd = Path(run_dir)
    _log("estimate", f"{rd.name}/{label}")
    _maybe_fail(rd, f"estimate-{label}")
    values = values or {}
    if values.get("fail"):
        raise EstimatorError("covariance not positive definite at t=1.230000 s", plugin=name)
    aligned = (rd / "aligned" / "robot.txt").read_text()
    cal = Path(calibration).read_text() if calibration not in (None, "none") else str(calibration)
    doc = {"name": name, "label": label, "values": values, "robot": robot,
           "x": _sha(aligned, json.dumps(values, sort_keys=True), cal)}
    write_text(rd / "estimates" / f"{label}.parquet", json.dumps(doc, sort_keys=True) + "\n")
    return {"file": str(rd / "estimates" / f"{label}.parquet")}


def fake_registration(*, run_dirs, out, source="rpd", calibration=None) -> dict:
    _log("registration", ",".join(Path(d).name for d in run_dirs))
    parts = [(Path(d) / "aligned" / "robot.txt").read_text() for d in run_dirs]
    write_text(out, json.dumps({"T": _sha(*parts, source)}) + "\n")
    return {"file": out}


def fake_evaluate(*, run_dir, mode, source="rpd", registration=None, estimators=None, siblings=None,
                  calibration=None) -> dict:
    rd = Path(run_dir)
    _log("evaluate", rd.name)
    _maybe_fail(rd, "evaluate")
    reg = Path(registration).read_text() if registration else _sha(*(str(s) for s in siblings or ()))
    est = {}
    for label in estimators:
        est[label] = _sha((rd / "estimates" / f"{label}.parquet").read_bytes(), reg)
    write_text(rd / "evaluation" / "registration.json", json.dumps({"mode": mode, "reg": reg}) + "\n")
    write_text(rd / "evaluation" / "metrics.json", json.dumps({"estimators": est}, sort_keys=True) + "\n")
    return {}


def fake_report_run(*, run_dir, recording=False, self_contained=False) -> dict:
    rd = Path(run_dir)
    _log("report", rd.name)
    metrics = (rd / "evaluation" / "metrics.json").read_text()
    write_text(rd / "report" / "index.html", f"<pre>{metrics}</pre>\n")
    return {"file": str(rd / "report" / "index.html")}


def fake_report_campaign(*, root, self_contained=False) -> dict:
    _log("campaign-report", Path(root).name)
    summary = json.loads((Path(root) / "campaign-summary.json").read_text())
    lines = [f"{name}: {r['status']}" for name, r in sorted(summary["runs"].items())]
    write_text(Path(root) / "report" / "index.html", "<pre>" + "\n".join(lines) + "</pre>\n")
    return {"file": str(Path(root) / "report" / "index.html")}


def fake_stages() -> StageFunctions:
    return StageFunctions(simulate=fake_simulate, ingest=fake_ingest, calibrate=fake_calibrate,
                          estimate=fake_estimate, registration=fake_registration, evaluate=fake_evaluate,
                          report_run=fake_report_run, report_campaign=fake_report_campaign)


PIPELINE = """\
name = "fake"
description = "campaign machinery test"
robot = "ur5e"
calibration = "fit"

[simulate]
seed = 7
[[simulate.runs]]
path = "calibration"
feed_mm_s = 100.0
repetitions = 1
[[simulate.runs]]
path = "triangle"
feed_mm_s = 150.0
repetitions = {reps}

[[estimators]]
name = "rpd"

[[estimators]]
name = "fk"
label = "fk-nominal"
calibration = "none"

[[estimators]]
name = "fk"
label = "fk-calibrated"

[[estimators]]
name = "ekf"
label = "ekf-q1"
config = {{ q = {q1} }}

[[estimators]]
name = "ekf"
label = "ekf-q2"
config = {{ q = 2.0 }}
"""


def write_pipeline(folder: Path, *, reps: int = 2, q1: float = 1.0, extra: str = "") -> Path:
    path = folder / "fake.toml"
    path.write_text(PIPELINE.format(reps=reps, q1=q1) + extra)
    return path


def read_log(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def snapshot(root: Path) -> dict[str, bytes]:
    """Every output file under ``root`` (state folders and the timed summary left out)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and ".fusionctl" not in rel and rel != "campaign-summary.json":
            out[rel] = p.read_bytes()
    return out
