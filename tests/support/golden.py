"""The golden campaign: build it, summarise its outputs as reviewable JSON, compare summaries.

Used by tests/stages/test_golden.py (the comparisons), tests/hardening/test_determinism.py and
tests/hardening/test_safety.py (which reuse the built campaign). tests/golden/README.md documents
the policy; in short:

- A summary records, per Parquet file, the schema, row count, metadata, per-column
  statistics (nulls, NaNs, min, max, mean) and two SHA-256 digests: of the file's bytes
  and of its content (column names, types, null masks and values).
- On the platform the goldens were recorded on (``platform_fingerprint``: library
  versions, CPU, BLAS core type), every computation is deterministic, so everything is
  compared exactly, digests included.
- On another platform floating-point results may differ in the last bits (other SIMD
  paths in numba/OpenBLAS/Eigen, other library versions): digests are not compared and
  numbers are compared with the relative tolerance of their stage (``TOLERANCES``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import re
import sys
import tomllib
from html.parser import HTMLParser
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.io.parquet import read_metadata
from fusionctl.rundir import RunDir
from tests.support import GOLDEN_DIR

GOLDEN = GOLDEN_DIR
PIPELINE = GOLDEN / "campaign.toml"
CALIBRATION_RUN = "calibration_f100_r01"
SCORED_RUN = "triangle_f150_r01"
RUNS = (CALIBRATION_RUN, SCORED_RUN)
ESTIMATORS = ("rpd", "fk", "complementary", "ekf")       # nominal model, scored by evaluate
CALIBRATED = ("ekf-elastic",)    # with the calibration fitted on the calibration run (see build_campaign)
CALIBRATION_FILE = "calibration.toml"

# Cross-platform tolerances (rtol, atol) per summary; see tests/golden/README.md for why.
# atol is a floor: a number in a list (a column's [min, max, mean], a matrix, a vector) may
# move by rtol times the largest magnitude in its list, so last-bit noise near zero passes.
TOLERANCES: dict[str, tuple[float, float]] = {
    "raw": (1e-9, 0.0),          # simulator output, parsed back: FP noise of the simulation only
    "streams": (1e-9, 0.0),      # decimal text -> float64 is exact; the text carries the simulator's noise
    "aligned": (1e-6, 1e-9),     # clock fit (cross-correlation + least squares), resampling
    "estimates": (1e-6, 1e-12),  # filters: FP noise amplified by gating and iterations
    "evaluation": (1e-6, 1e-12),  # registration fit and statistics of ~1e-5 m errors (atol 1 pm)
    # nonlinear least squares of DH deltas, compliance and registration from 12 standstills, and
    # the estimates of CALIBRATED estimators, which inherit it (tests/golden/README.md)
    "calibration": (1e-3, 1e-12),
    "report": (0.0, 0.0),        # structure only: strings and counts
}

# Digests, and the sizes of the raw text files (their float digits): compared only on the
# recording platform. Any other string that is a hex digest is skipped too, wherever it sits
# (the source_sha256 maps in the Parquet metadata, say).
DIGEST_KEYS = ("file_sha256", "content_sha256", "sha256", "bytes")
_HEX_DIGEST = re.compile(r"[0-9a-f]{32,}")

# Fitted quantities that state their own 1-sigma uncertainty beside them: across platforms
# they may move by SIGMA_FRACTION of it (README: a last-bit change of the inputs moves a
# least-squares fit by about (input change / residual) sigma, here below 1e-5 sigma).
SIGMA_OF = {"offset_s": "offset_sigma_s", "drift_ppm": "drift_sigma_ppm", "offset_dev_s": "sigma_s"}
SIGMA_FRACTION = 1e-3

# Noise floors of scalar results by unit suffix (README: what 1 ns of time-stamp rounding and
# the registration's last bits move them by, times a margin).
UNIT_FLOORS = (("_m_s", 1e-6), ("_percent", 1e-3), ("_m", 1e-9), ("_s", 1e-9), ("_rad", 1e-9))

_PACKAGES = ("numpy", "scipy", "polars", "pyarrow", "pin", "numba", "llvmlite")   # what the numbers depend on


# --------------------------------------------------------------------------- platform

def platform_fingerprint() -> dict[str, str]:
    """What the bit-exact goldens depend on besides fusionctl's own code."""
    fp = {"python": f"{sys.version_info.major}.{sys.version_info.minor}", "machine": platform.machine(),
          "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE", "")}
    # switches of the numeric path on the same CPU (.ci/run compares the goldens under them too)
    for var in ("NUMBA_CPU_NAME", "NPY_DISABLE_CPU_FEATURES"):
        if os.environ.get(var):
            fp[var.lower()] = os.environ[var]
    try:
        import llvmlite.binding as llvm
        fp["cpu"] = llvm.get_host_cpu_name()   # numba compiles for this CPU's instruction set
    except Exception:  # noqa: BLE001 - llvmlite missing or broken: the CPU is then unknown
        fp["cpu"] = platform.processor() or "unknown"
    for pkg in _PACKAGES:
        try:
            fp[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            fp[pkg] = "not installed"
    return fp


def fingerprint_differences(recorded: dict[str, str]) -> list[str]:
    here = platform_fingerprint()
    return [f"{k}: recorded {recorded.get(k)!r}, here {here.get(k)!r}"
            for k in sorted(set(here) | set(recorded)) if here.get(k) != recorded.get(k)]


# --------------------------------------------------------------------------- building

def invoke(*args: Any):
    """Run the CLI in-process; returns the click Result (exceptions are not swallowed)."""
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


# The views the golden runs are ingested with (ingest writes none by default): what the goldens
# of aligned/ and the determinism tests check about resampling.
VIEW_OPTIONS = ("--view", "100", "--view", "490", "--view", "500")


def build_campaign(root: Path) -> dict[str, Any]:
    """Simulate the golden pipeline into ``root`` and process it stage by stage with the CLI.

    Returns {step: (exit_code, stderr)} so a test can show which stage failed.
    """
    steps: dict[str, tuple[int, str]] = {}
    scored = root / SCORED_RUN

    def step(name: str, *args: Any) -> None:
        res = invoke(*args)
        steps[name] = (res.exit_code, res.stderr)
        if res.exit_code != 0:
            raise RuntimeError(f"golden campaign: `fusionctl {' '.join(map(str, args))}` exited "
                               f"{res.exit_code}: {res.stderr.strip()}")

    step("simulate", "simulate", PIPELINE, "--out", root, "--jobs", "2")
    step("ingest", "ingest", *(root / r for r in RUNS), *VIEW_OPTIONS)
    step("calibrate", "calibrate", root / CALIBRATION_RUN, "--out", root / CALIBRATION_FILE)
    step("run", "run", scored, *(a for e in ESTIMATORS for a in ("-e", e)))
    step("evaluate", "evaluate", scored)
    # after evaluate, so that the evaluation (and the determinism tests' byte comparison of
    # it in other processes) keeps to the nominal estimators; its estimate is golden too
    step("run-calibrated", "run", scored, *(a for e in CALIBRATED for a in ("-e", e)),
         "--calibration", root / CALIBRATION_FILE)
    step("report", "report", scored)
    step("report-campaign", "report", root, "--runs", "none")
    return steps


# --------------------------------------------------------------------------- summaries

def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _series_bytes(s: pl.Series) -> bytes:
    nulls = s.is_null().to_numpy()
    if s.dtype == pl.String:
        vals = "\x00".join("" if v is None else v for v in s.to_list()).encode()
    elif s.dtype.is_numeric() or s.dtype == pl.Boolean:
        filled = s.fill_null(0) if s.null_count() else s
        vals = np.ascontiguousarray(filled.to_numpy()).tobytes()
    else:
        vals = repr(s.to_list()).encode()
    return np.packbits(nulls).tobytes() + vals


def content_sha256(df: pl.DataFrame) -> str:
    """A digest of the table's content that does not depend on the Parquet writer."""
    h = hashlib.sha256()
    for name in df.columns:
        s = df[name]
        h.update(f"{name}\x00{s.dtype}\x00{len(s)}\x00".encode())
        h.update(_series_bytes(s))
    return h.hexdigest()


def _num(v: float) -> float | int | None:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return None
    return v


def column_stats(s: pl.Series) -> list[Any]:
    """[dtype, nulls, nans, min, max, mean] of a column (min/max/mean over finite values)."""
    dtype = str(s.dtype)
    nulls = s.null_count()
    if s.dtype == pl.Boolean:
        return [dtype, nulls, 0, None, None, int(s.sum() or 0)]
    if s.dtype == pl.String:
        return [dtype, nulls, 0, s.drop_nulls().min(), s.drop_nulls().max(), s.n_unique()]
    if not s.dtype.is_numeric():
        return [dtype, nulls, 0, None, None, None]
    v = s.drop_nulls().to_numpy()
    if s.dtype.is_float():
        nans = int(np.isnan(v).sum())
        v = v[np.isfinite(v)]
    else:
        nans = 0
    if len(v) == 0:
        return [dtype, nulls, nans, None, None, None]
    lo, hi = v.min(), v.max()
    lo, hi = (float(lo), float(hi)) if s.dtype.is_float() else (int(lo), int(hi))
    return [dtype, nulls, nans, lo, hi, _num(float(np.mean(v, dtype=np.float64)))]


def table_summary(path: Path, *, drop_meta: tuple[str, ...] = ()) -> dict[str, Any]:
    """Schema, rows, metadata, per-column statistics and digests of one Parquet file."""
    df = pl.read_parquet(path)
    meta = read_metadata(path)
    for key in drop_meta:
        meta.pop(key, None)
    return {
        "rows": df.height,
        "file_sha256": sha256_file(path),
        "content_sha256": content_sha256(df),
        "columns": {c: column_stats(df[c]) for c in df.columns},
        "metadata": meta,
    }


def raw_summary(run: Path) -> dict[str, Any]:
    """Each raw file's size, line count and SHA-256, and truth.parquet's summary."""
    files = {}
    for f in sorted((run / "raw").iterdir()):
        data = f.read_bytes()
        files[f.name] = {"bytes": len(data), "lines": data.count(b"\n"), "sha256": hashlib.sha256(data).hexdigest()}
    return {"files": files, "truth.parquet": table_summary(RunDir(run).truth)}


def stage_summary(run: Path, folder: str) -> dict[str, Any]:
    return {p.name: table_summary(p) for p in sorted((run / folder).glob("*.parquet"))}


def json_file(path: Path) -> Any:
    return json.loads(path.read_text())


class _Structure(HTMLParser):
    """Collects what a reader of the report sees as its structure, not its numbers or pixels."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.title = ""
        self.sections: list[dict[str, Any]] = []
        self.nav: list[str] = []
        self.images = 0
        self.scripts = 0
        self._stack: list[str] = []
        self._text: list[str] | None = None
        self._table: dict[str, Any] | None = None
        self._in_thead = False
        self._in_nav = False
        self._tables_outside: list[dict[str, Any]] = []

    # tags whose text we collect
    _TEXT_TAGS = ("title", "h2", "h3", "th")

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self._stack.append(tag)
        if tag == "section":
            self.sections.append({"id": a.get("id"), "h2": "", "h3": [], "tables": [], "images": 0})
        elif tag == "nav":
            self._in_nav = True
        elif tag == "a" and self._in_nav and a.get("href", "").startswith("#"):
            self.nav.append(a["href"])
        elif tag == "img":
            self.images += 1
            if self.sections:
                self.sections[-1]["images"] += 1
        elif tag == "script":
            self.scripts += 1
        elif tag == "table":
            self._table = {"class": a.get("class", ""), "headers": [], "rows": 0}
        elif tag == "thead":
            self._in_thead = True
        elif tag == "tr" and self._table is not None and not self._in_thead:
            self._table["rows"] += 1
        if tag in self._TEXT_TAGS:
            self._text = []

    def handle_endtag(self, tag):
        while self._stack and self._stack.pop() != tag:
            pass
        if tag in self._TEXT_TAGS and self._text is not None:
            text = " ".join("".join(self._text).split())
            self._text = None
            if tag == "title":
                self.title = text
            elif tag == "h2" and self.sections:
                self.sections[-1]["h2"] = text
            elif tag == "h3" and self.sections:
                self.sections[-1]["h3"].append(text)
            elif tag == "th" and self._table is not None and self._in_thead:
                self._table["headers"].append(text)
        elif tag == "thead":
            self._in_thead = False
        elif tag == "nav":
            self._in_nav = False
        elif tag == "table" and self._table is not None:
            (self.sections[-1]["tables"] if self.sections else self._tables_outside).append(self._table)
            self._table = None

    def handle_data(self, data):
        if self._text is not None:
            self._text.append(data)


def html_structure(path: Path) -> dict[str, Any]:
    p = _Structure()
    p.feed(path.read_text(encoding="utf-8"))
    return {"title": p.title, "nav": p.nav, "sections": p.sections, "other_tables": p._tables_outside,
            "images": p.images, "scripts": p.scripts}


def report_summary(run: Path) -> dict[str, Any]:
    rep = run / "report"
    return {
        "files": sorted(p.relative_to(rep).as_posix() for p in rep.rglob("*") if p.is_file()),
        "index.html": html_structure(rep / "index.html"),
    }


def summaries(root: Path) -> dict[str, Any]:
    """Every golden summary of the built campaign, by golden file name (relative to tests/golden)."""
    out: dict[str, Any] = {}
    for name in RUNS:
        run = root / name
        out[f"{name}/raw.json"] = raw_summary(run)
        out[f"{name}/streams.json"] = stage_summary(run, "streams")
        out[f"{name}/aligned.json"] = {"timing.json": json_file(run / "timing.json"),
                                       **stage_summary(run, "aligned")}
    with open(root / CALIBRATION_FILE, "rb") as fh:
        out["calibration.json"] = tomllib.load(fh)
    run = root / SCORED_RUN
    out[f"{SCORED_RUN}/estimates.json"] = stage_summary(run, "estimates")
    out[f"{SCORED_RUN}/evaluation.json"] = {
        "metrics.json": json_file(run / "evaluation" / "metrics.json"),
        "registration.json": json_file(run / "evaluation" / "registration.json"),
        "reference.parquet": table_summary(run / "evaluation" / "reference.parquet"),
    }
    out[f"{SCORED_RUN}/report.json"] = report_summary(run)
    out["campaign-report.json"] = {
        "files": sorted(p.relative_to(root / "report").as_posix() for p in (root / "report").rglob("*")
                        if p.is_file()),
        "index.html": html_structure(root / "report" / "index.html")}
    return out


def tolerance_of(golden_name: str, entry: str) -> tuple[float, float]:
    """(rtol, atol) of one top-level entry of a golden file: a calibrated estimator's estimate
    inherits the calibration's tolerance, everything else its file's stage's."""
    if golden_name.endswith("estimates.json") and entry.removesuffix(".parquet") in CALIBRATED:
        return TOLERANCES["calibration"]
    return TOLERANCES[stage_of(golden_name)]


def stage_of(golden_name: str) -> str:
    """The TOLERANCES key of a golden file name."""
    stem = Path(golden_name).stem
    return {"campaign-report": "report"}.get(stem, stem)


# --------------------------------------------------------------------------- JSON text

def dumps(obj: Any, indent: int = 0) -> str:
    """JSON with one line per column/list of scalars, so that a review diff shows one change a line."""
    pad = "  " * indent
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f'{pad}  {json.dumps(k, ensure_ascii=False)}: {dumps(v, indent + 1)}' for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(obj, list):
        flat = json.dumps(obj, allow_nan=False, ensure_ascii=False)
        if not any(isinstance(v, dict) for v in obj) and (
                not any(isinstance(v, list) for v in obj) or len(flat) <= 120):
            return flat
        items = [f"{pad}  {dumps(v, indent + 1)}" for v in obj]
        return "[\n" + ",\n".join(items) + "\n" + pad + "]"
    return json.dumps(obj, allow_nan=False, ensure_ascii=False)


def write_golden(name: str, doc: Any) -> Path:
    path = GOLDEN / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dumps(doc) + "\n", encoding="utf-8")
    return path


# --------------------------------------------------------------------------- comparison

def compare(expected: Any, actual: Any, *, exact: bool, rtol: float, atol: float, path: str = "") -> list[str]:
    """Differences between two summaries, one line each (empty: they agree).

    ``exact``: everything must be equal (digests included). Otherwise digests are not
    compared, and numbers must agree to ``rtol`` and the larger of ``atol``, the noise floor
    of their unit (``UNIT_FLOORS``), rtol times the largest magnitude of the list they sit in,
    and a fraction of their own stated sigma (``SIGMA_OF``); strings, booleans, keys, lengths,
    null and NaN counts must still be equal.
    """
    return sorted(_compare(expected, actual, exact=exact, rtol=rtol, atol=atol, path=path)) \
        if isinstance(expected, dict) else _compare(expected, actual, exact=exact, rtol=rtol, atol=atol, path=path)


def _is_column_stats(v: Any) -> bool:
    """[dtype, nulls, nans, min, max, mean] as ``column_stats`` writes it."""
    return (isinstance(v, list) and len(v) == 6 and isinstance(v[0], str)
            and all(isinstance(n, int) and not isinstance(n, bool) for n in v[1:3]))


def _magnitude(values: Any) -> float:
    """The largest finite magnitude among the numbers of a (nested) list."""
    if isinstance(values, list):
        return max((_magnitude(v) for v in values), default=0.0)
    if isinstance(values, (int, float)) and not isinstance(values, bool) and math.isfinite(values):
        return abs(float(values))
    return 0.0


def _unit_floor(key: str) -> float:
    return next((floor for suffix, floor in UNIT_FLOORS if key.endswith(suffix)), 0.0)


def _compare(expected: Any, actual: Any, *, exact: bool, rtol: float, atol: float, path: str) -> list[str]:
    where = path or "<top>"
    if isinstance(expected, dict) and isinstance(actual, dict):
        out = []
        for k in expected.keys() - actual.keys():
            out.append(f"{where}: key '{k}' missing")
        for k in actual.keys() - expected.keys():
            out.append(f"{where}: unexpected key '{k}'")
        for k in expected.keys() & actual.keys():
            if not exact and k in DIGEST_KEYS:
                continue
            floor = atol
            if not exact:
                floor = max(atol, _unit_floor(k))
                sigma = expected.get(SIGMA_OF.get(k, ""))
                if isinstance(sigma, (int, float)) and math.isfinite(sigma):
                    floor = max(floor, SIGMA_FRACTION * abs(sigma))
            out += _compare(expected[k], actual[k], exact=exact, rtol=rtol, atol=floor,
                            path=f"{path}.{k}" if path else k)
        return out
    if isinstance(expected, list) and isinstance(actual, list):
        if len(expected) != len(actual):
            return [f"{where}: {len(actual)} items, golden has {len(expected)}"]
        if not exact and _is_column_stats(expected):
            head = [] if expected[:3] == actual[:3] else [f"{where}: {actual[:3]!r}, golden {expected[:3]!r}"]
            floor = max(atol, rtol * _magnitude(expected[3:5]))
            return head + [d for i in (3, 4, 5) for d in _compare(expected[i], actual[i], exact=False, rtol=rtol,
                                                                  atol=floor, path=f"{path}[{i}]")]
        if not exact:
            atol = max(atol, rtol * _magnitude(expected))
        out = []
        for i, (e, a) in enumerate(zip(expected, actual)):
            out += _compare(e, a, exact=exact, rtol=rtol, atol=atol, path=f"{path}[{i}]")
        return out
    numbers = (int, float)
    if (isinstance(expected, numbers) and isinstance(actual, numbers)
            and not isinstance(expected, bool) and not isinstance(actual, bool)):
        if exact:
            ok = expected == actual and type(expected) is type(actual)
        else:
            ok = math.isclose(expected, actual, rel_tol=rtol, abs_tol=atol)
        return [] if ok else [f"{where}: {actual!r}, golden {expected!r}"]
    if (not exact and isinstance(expected, str) and isinstance(actual, str)
            and _HEX_DIGEST.fullmatch(expected) and _HEX_DIGEST.fullmatch(actual)):
        return []
    if expected != actual or type(expected) is not type(actual):
        return [f"{where}: {actual!r}, golden {expected!r}"]
    return []


def normalise(doc: Any) -> Any:
    """The summary as it reads back from its JSON text (tuples become lists, NaN and inf strings)."""
    return json.loads(json.dumps(_finite(doc), allow_nan=False))


def _finite(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return repr(obj)         # 'nan', 'inf', '-inf': JSON has no such numbers
    return obj
