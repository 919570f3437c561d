"""What a report shows, as plain data: filled by ``run_loader`` and ``campaign_loader``,
drawn by ``run_figures``, ``campaign_figures``, ``recording`` and ``render``. Positions in
base (m), times in seconds since the run's time origin ``t0_ns`` on the reference clock."""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# Fixed colours for the sources everyone knows. A variant of a built-in estimator
# ("fk-nominal", "ekf_rts") gets a shade of its family's hue; any other name a colour of
# the palette. Within one page, names are given their shade/colour in sorted order of the
# names on that page (``palette_for``), so two estimators never share a colour; the
# campaign report and its run reports, which show the same estimators, agree.
_FIXED = {
    "tracker": "#111111", "truth": "#8c8c8c", "command": "#b8b8b8",
    "rpd": "#1f77b4", "fk": "#ff7f0e", "ekf": "#d62728", "complementary": "#2ca02c",
}
_FAMILY_SHADES = {
    "rpd": ("#0b4f86", "#5fa2dd", "#08306b", "#9ecae1"),
    "fk": ("#c75a00", "#ffae5c", "#8c3d00", "#fdd0a2"),
    "ekf": ("#9a1518", "#f0686a", "#67000d", "#fcaeae"),
    "complementary": ("#1a7a1a", "#74c476", "#00441b", "#b5e3b0"),
}
_PALETTE = ("#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#393b79", "#637939",
            "#843c39", "#7b4173", "#3182bd", "#e6550d", "#31a354", "#756bb1", "#636363")
_ORDER = ("rpd", "fk", "complementary", "ekf")
_PAGE_NAMES: contextvars.ContextVar[tuple[str, ...]] = contextvars.ContextVar("fusionctl_report_names",
                                                                              default=())


def estimator_family(name: str) -> str | None:
    """The built-in estimator a variant name belongs to ("fk-nominal" -> "fk"), else None."""
    for sep in ("-", "_", "+", "."):
        base = name.split(sep, 1)[0]
        if base != name and base in _FAMILY_SHADES:
            return base
    return None


def colour(name: str) -> str:
    """The colour of a source in every figure, table swatch and the recording."""
    if name in _FIXED:
        return _FIXED[name]
    names = _PAGE_NAMES.get()
    fam = estimator_family(name)
    if fam is not None:
        members = sorted(n for n in set(names) | {name} if estimator_family(n) == fam)
        return _FAMILY_SHADES[fam][members.index(name) % len(_FAMILY_SHADES[fam])]
    others = sorted(n for n in set(names) | {name} if n not in _FIXED and estimator_family(n) is None)
    if names:
        return _PALETTE[others.index(name) % len(_PALETTE)]
    return _PALETTE[int(hashlib.sha1(name.encode()).hexdigest(), 16) % len(_PALETTE)]


@contextlib.contextmanager
def palette_for(names):
    """Within this block, ``colour`` keeps the given names apart (one page's estimators)."""
    token = _PAGE_NAMES.set(tuple(sorted(set(names))))
    try:
        yield
    finally:
        _PAGE_NAMES.reset(token)


def estimator_order(names) -> list[str]:
    """Estimator names in report order: rpd, fk, complementary, ekf (each followed by its
    variants, e.g. fk-nominal), then the rest sorted."""
    names = list(dict.fromkeys(names))

    def key(n: str):
        fam = n if n in _ORDER else estimator_family(n)
        return (_ORDER.index(fam) if fam in _ORDER else len(_ORDER), fam or n, n != fam, n)

    return sorted(names, key=key)


@dataclass
class Trace:
    """A TCP path in base: the tracker (mapped to the TCP), the truth, the command or an estimate."""

    name: str
    label: str
    kind: str                       # "tracker" | "truth" | "command" | "estimate"
    t: np.ndarray                   # (N,) s since t0
    xyz: np.ndarray                 # (N, 3) m, NaN where unknown (tracker dropouts)

    @property
    def colour(self) -> str:
        return colour(self.name)


@dataclass
class EstimatorInfo:
    """One estimates/<name>.parquet: its metadata and what it carries."""

    name: str
    label: str
    file: Path
    meta: dict[str, Any]
    n_rows: int
    span_s: float
    rate_hz: float | None
    has_cov: bool
    nis_columns: list[str]


@dataclass
class ErrorSeries:
    """Estimate minus reference at the reference's samples (s since t0, m)."""

    t: np.ndarray
    e: np.ndarray
    sigma: np.ndarray | None = None   # (M, 3) position std of the estimate at those times (m)


@dataclass
class StreamPanel:
    """A sensor signal group for the streams figure and the recording."""

    key: str                         # e.g. "imu"
    title: str
    unit: str
    t: np.ndarray                    # s since t0
    columns: dict[str, np.ndarray]   # label -> values in ``unit``
    clock: str                       # "reference" or "device"


@dataclass
class RunData:
    """Everything one run report shows, read from a run directory."""

    root: Path
    name: str
    run_toml: dict[str, Any]
    metrics: dict[str, Any]
    t0_ns: int
    registration: dict[str, Any] | None = None
    timing: dict[str, Any] | None = None
    truth_meta: dict[str, Any] | None = None
    traces: dict[str, Trace] = field(default_factory=dict)
    estimators: dict[str, EstimatorInfo] = field(default_factory=dict)
    errors: dict[str, dict[str, ErrorSeries]] = field(default_factory=dict)  # ref -> name -> series
    nis: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)
    streams: list[StreamPanel] = field(default_factory=list)
    chain: tuple[np.ndarray, np.ndarray] | None = None     # (t, (N, F, 3) m) frame origins, base..tool
    chain_frames: tuple[str, ...] = ()
    waypoints: np.ndarray | None = None                     # (K, 3) m, row k-1 = waypoint Wk
    waypoints_source: str = ""
    standstill: list[tuple[float, float]] = field(default_factory=list)  # intervals, s
    sources: list[tuple[str, str, str]] = field(default_factory=list)    # (stream, file, sha256)
    stage_versions: dict[str, str] = field(default_factory=dict)          # file -> fusionctl version
    missing: list[str] = field(default_factory=list)                       # what the report lacks, plainly
    warnings: list[str] = field(default_factory=list)

    def estimate_traces(self) -> list[Trace]:
        return [self.traces[n] for n in estimator_order(self.estimators) if n in self.traces]


SCORED = ("ok", "partial")   # campaign run statuses whose metrics are in the campaign's tables


@dataclass
class CampaignRun:
    """One run of a campaign as the campaign report lists it."""

    name: str
    dir: Path | None
    path: str = ""
    feed_mm_s: float | None = None
    repetition: int | None = None
    status: str = "ok"          # ok | partial (scored, a stage failed) | failed | not evaluated | reference
    error: str = ""
    metrics: dict[str, Any] | None = None
    report: Path | None = None  # the run's index.html when it exists


@dataclass
class CampaignData:
    """Every run of a campaign folder (``campaign_loader.load_campaign``)."""

    root: Path
    name: str
    runs: list[CampaignRun] = field(default_factory=list)
    spec: dict[str, Any] = field(default_factory=dict)
    # campaign-summary.json "failed": {"stage", "run" (None: a campaign stage), "error"} each
    failed_stages: list[dict[str, Any]] = field(default_factory=list)

    @property
    def scored(self) -> list[CampaignRun]:
        """The runs in the campaign's tables: evaluated, whether or not some stage of theirs failed."""
        return [r for r in self.runs if r.status in SCORED and r.metrics is not None]
