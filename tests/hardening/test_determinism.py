"""Same inputs and configs give byte-identical outputs across processes, thread counts, folders,
``--jobs`` and the stage-by-stage CLI vs the campaign runner.

The reference is the golden campaign (conftest.py ``golden_campaign``), processed in-process
by the CLI. Its raw runs are copied and processed again in separate ``fusionctl``
processes with other thread counts and at other depths of the file system, and by
``run_campaign`` with ``--jobs 2``. Every Parquet file, timing.json,
metrics.json and registration.json must be byte-identical to the reference. (Dask vs local
with the real stages and SIGKILL + resume are in tests/stages/test_campaign_e2e.py; the
simulator's own ``--jobs``/``--only`` identity is in tests/stages/test_simulate.py.)

One documented tolerance: another OpenBLAS thread count changes the summation order of the
clock fit's long dot products, hence the last bits of the aligned streams of a run
(``test_another_blas_thread_count_changes_only_the_last_bits`` says by how much).

What is not byte-identical, on purpose: report/recording.rrd (the rerun SDK stamps each
recording with a random id and the wall-clock time) and campaign-summary.json (elapsed
times). The run report's index.html names the run's absolute folder.
"""

from __future__ import annotations

import io
import json
import math
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from tests.support.golden import CALIBRATION_RUN, ESTIMATORS, PIPELINE, RUNS, SCORED_RUN, VIEW_OPTIONS
from tests.support.processes import CLI, child_env

from fusionctl.campaign import run_campaign
from fusionctl.io.parquet import read_metadata

def copy_raw_runs(src_root: Path, dest_root: Path, *, campaign_json: bool = True) -> Path:
    """The golden runs as recorded: run.toml, raw/ and truth.parquet, nothing derived; and the
    campaign root's campaign.json (it makes the runs one campaign, whose calibration run
    registers the scored run)."""
    dest_root.mkdir(parents=True, exist_ok=True)
    if campaign_json:
        shutil.copy2(src_root / "campaign.json", dest_root / "campaign.json")
    for name in RUNS:
        dest = dest_root / name
        dest.mkdir(parents=True)
        shutil.copy2(src_root / name / "run.toml", dest / "run.toml")
        shutil.copytree(src_root / name / "truth", dest / "truth")
        shutil.copytree(src_root / name / "raw", dest / "raw")
    return dest_root


def derived_files(root: Path) -> dict[str, bytes]:
    """Every Parquet and JSON output of the stages ingest, run and evaluate under ``root``."""
    out = {}
    for name in RUNS:
        run = root / name
        files = [run / "timing.json", *sorted((run / "streams").glob("*.parquet")),
                 *sorted((run / "aligned").glob("*.parquet"))]
        if name == SCORED_RUN:
            files += [*(run / "estimates" / f"{e}.parquet" for e in ESTIMATORS),
                      *(run / "evaluation" / f for f in ("metrics.json", "registration.json", "reference.parquet"))]
        out.update({f.relative_to(root).as_posix(): f.read_bytes() for f in files})
    return out


def _differences(want: dict[str, bytes], got: dict[str, bytes]) -> list[str]:
    diff = [f"missing {k}" for k in sorted(want.keys() - got.keys())]
    diff += [f"extra {k}" for k in sorted(got.keys() - want.keys())]
    diff += [f"differs {k}" for k in sorted(want.keys() & got.keys()) if want[k] != got[k]]
    return diff


@pytest.fixture(scope="module")
def reference(golden_campaign) -> dict[str, bytes]:
    files = derived_files(golden_campaign)
    # per run: timing.json, 4 streams, 4 aligned streams + 3 resampled views; then estimates and evaluation
    assert len(files) == 2 * (1 + 4 + 7) + len(ESTIMATORS) + 3
    return files


def _chain(root: Path, env: dict[str, str]) -> subprocess.Popen:
    """ingest, run and evaluate the copy ``root`` in three `fusionctl` processes, one after the other."""
    run = root / SCORED_RUN
    steps = [["ingest", str(root / CALIBRATION_RUN), str(run), *VIEW_OPTIONS],
             ["run", str(run), *(a for e in ESTIMATORS for a in ("-e", e))],
             ["evaluate", str(run)]]
    script = "; ".join(f"subprocess.run({CLI + s!r}, check=True)" for s in steps)
    return subprocess.Popen([sys.executable, "-c", f"import subprocess; {script}"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def separate_processes(golden_campaign, tmp_path_factory) -> dict[str, Path]:
    """Copies of the golden runs processed by `fusionctl` processes, two chains at once:
    "threads": 1 polars and numba thread (the reference used the default, one per core), at
    another depth of the file system; "blas": 1 OpenBLAS thread (the reference: one per core)."""
    base = tmp_path_factory.mktemp("processes")
    roots = {"threads": copy_raw_runs(golden_campaign, base / "a" / "b" / "c"),
             "blas": copy_raw_runs(golden_campaign, base / "blas")}
    env = {"threads": child_env(POLARS_MAX_THREADS="1", NUMBA_NUM_THREADS="1"),
           "blas": child_env(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")}
    procs = {k: _chain(root, env[k]) for k, root in roots.items()}
    for k, p in procs.items():
        _, err = p.communicate(timeout=900)
        assert p.returncode == 0, f"chain '{k}' failed: {err}"
    return roots


def test_other_processes_thread_counts_and_folders_give_byte_identical_outputs(reference, separate_processes):
    assert _differences(reference, derived_files(separate_processes["threads"])) == []


def test_outputs_hold_no_absolute_path(separate_processes):
    """A copied run gives the same bytes, so no output may name the folder it was made in."""
    for root in separate_processes.values():
        for rel, data in derived_files(root).items():
            assert str(root).encode() not in data, rel


# Another OpenBLAS thread count sums long dot products (the clock fit's Gauss-Newton normal
# equations, J.T @ J over thousands of samples) in another order. Documented tolerance:
# aligned t_ns within 1 ns (a rounding that flips), other values within 1e-8 + 1e-6 |v| (SI
# units), numbers in metadata and JSON within rtol 1e-6. Measured: drift_ppm differs at 1e-9
# relative, one optical t_ns by 1 ns, resampled optical distances by 9e-12 m.
BLAS_RTOL, BLAS_ATOL = 1e-6, 1e-8


def _close_json(a, b, where: str) -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [f"{where}: keys {sorted(a.keys() ^ b.keys())}"]
        return [d for k in a for d in _close_json(a[k], b[k], f"{where}.{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{where}: lengths {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _close_json(x, y, f"{where}[{i}]")]
    if isinstance(a, float) and isinstance(b, (int, float)) and not isinstance(b, bool):
        return [] if math.isclose(a, b, rel_tol=BLAS_RTOL, abs_tol=1e-12) else [f"{where}: {a!r} != {b!r}"]
    return [] if a == b else [f"{where}: {a!r} != {b!r}"]


def _close_parquet(pa: bytes, pb: bytes, where: str) -> list[str]:
    a, b = pl.read_parquet(io.BytesIO(pa)), pl.read_parquet(io.BytesIO(pb))
    if a.schema != b.schema or a.height != b.height:
        return [f"{where}: schema or rows differ"]
    out = []
    for c in a.columns:
        x, y = a[c], b[c]
        if not x.is_null().equals(y.is_null()):
            out.append(f"{where}:{c}: nulls differ")
            continue
        if x.dtype.is_float():
            xv, yv = x.drop_nulls().to_numpy(), y.drop_nulls().to_numpy()
            if not np.allclose(xv, yv, rtol=BLAS_RTOL, atol=BLAS_ATOL, equal_nan=True):
                out.append(f"{where}:{c}: max |diff| {np.nanmax(np.abs(xv - yv)):.3g}")
        elif x.dtype.is_integer() and c in ("t_ns", "t_device_ns"):
            if np.max(np.abs(x.drop_nulls().to_numpy() - y.drop_nulls().to_numpy()), initial=0) > 1:
                out.append(f"{where}:{c}: times differ by more than 1 ns")
        elif not x.equals(y):
            out.append(f"{where}:{c}: values differ")
    ma, mb = (read_metadata(io.BytesIO(p)) for p in (pa, pb))
    for key in ("source_sha256",):     # digests of inputs that may differ in the last bits themselves
        ma.pop(key, None), mb.pop(key, None)
    return out + _close_json(ma, mb, f"{where}:metadata")


def test_another_blas_thread_count_changes_only_the_last_bits(reference, separate_processes):
    got = derived_files(separate_processes["blas"])
    assert sorted(got) == sorted(reference)
    problems = []
    for rel in sorted(reference):
        if reference[rel] == got[rel]:
            continue
        if rel.startswith(tuple(f"{r}/streams/" for r in RUNS)):
            problems.append(f"{rel}: parsing must not depend on BLAS")   # no floating-point reduction there
        elif rel.endswith(".parquet"):
            problems += _close_parquet(reference[rel], got[rel], rel)
        else:
            problems += _close_json(json.loads(reference[rel]), json.loads(got[rel]), rel)
    assert problems == []


@pytest.fixture(scope="module")
def campaigns(golden_campaign, tmp_path_factory) -> dict[int, Path]:
    """The golden runs processed by run_campaign ([runs] folders) in 2 worker processes.

    --jobs 1 is not run again here: its one worker has the environment of the CLI, which is
    the reference; what --jobs changes (workers sharing the cores) is what --jobs 2 tests.
    """
    out = {}
    for jobs in (2,):
        # no campaign.json: run_campaign owns a root only when it is new or its own
        root = copy_raw_runs(golden_campaign, tmp_path_factory.mktemp(f"jobs{jobs}") / "root", campaign_json=False)
        pipeline = root / "pipeline.toml"
        pipeline.write_text(textwrap.dedent(f"""\
            name = "determinism"
            robot = "ur5e"
            [runs]
            folders = {list(RUNS)!r}
            [ingest]
            rates = [100.0, 490.0, 500.0]
            [registration]
            mode = "calibration-run"
            [report]
            runs = false
            campaign = false
            """).replace("'", '"') + "".join(f'[[estimators]]\nname = "{e}"\n' for e in ESTIMATORS))
        summary = run_campaign(pipeline, root, jobs=jobs)
        assert summary.ok, summary.failed
        out[jobs] = root
    return out


def _without_provenance(files: dict[str, bytes]) -> tuple[dict[str, bytes], list[dict]]:
    """The files with the registration's ``provenance`` taken out of the two evaluation JSONs
    (byte-for-byte re-serialised as written), and the provenances taken out."""
    out, taken = dict(files), []
    for rel in (f"{SCORED_RUN}/evaluation/metrics.json", f"{SCORED_RUN}/evaluation/registration.json"):
        doc = json.loads(files[rel])
        holder = doc["registration"] if rel.endswith("metrics.json") else doc
        taken.append(holder.pop("provenance"))
        out[rel] = json.dumps(doc, sort_keys=True).encode()
    return out, taken


def test_campaign_with_jobs_2_equals_the_stage_by_stage_cli(reference, campaigns):
    """Byte-identical but for where the registration is said to come from: the campaign fits it
    once and hands every run its file, the CLI fits it from the run's calibration run."""
    want, ref_provenance = _without_provenance(reference)
    assert ref_provenance[0]["kind"] == "campaign-calibration-run"
    for jobs, root in campaigns.items():
        got, provenance = _without_provenance(derived_files(root))
        assert _differences(want, got) == [], f"--jobs {jobs}"
        assert provenance[0] == provenance[1] == {"kind": "file", "path": "../registration.json"}


def test_simulate_in_another_process_with_other_threads_is_byte_identical(golden_campaign, tmp_path):
    out = tmp_path / "sim"
    res = subprocess.run(CLI + ["simulate", str(PIPELINE), "--out", str(out), "--jobs", "1"], env=child_env(POLARS_MAX_THREADS="1"),
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    for name in RUNS:
        for rel in ("run.toml", "truth/truth.parquet", "truth/simulation.toml", *(f"raw/{p.name}" for p in (golden_campaign / name / "raw").iterdir())):
            assert (out / name / rel).read_bytes() == (golden_campaign / name / rel).read_bytes(), f"{name}/{rel}"
    assert (out / "campaign.json").read_bytes() == (golden_campaign / "campaign.json").read_bytes()
