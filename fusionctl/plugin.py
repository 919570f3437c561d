"""The public, typed plugin surface of fusionctl (plugin API version 2).

An estimator plugin imports from this module only. It subclasses :class:`Estimator`
with its config dataclass as type parameter, sets ``name`` (its entry-point name),
``version``, ``requires`` (the aligned streams it reads) and ``Config`` (a frozen
dataclass, every field from :func:`param`), and implements ``run(ctx) -> Estimate``::

    @dataclass(frozen=True)
    class MyConfig:
        gain: float = param(1.0, unit="1", doc="what it does")

    class MyEstimator(Estimator[MyConfig]):
        name = "mine"
        version = "1.0"
        requires = ("robot",)
        Config = MyConfig

        def run(self, ctx: RunContext[MyConfig]) -> Estimate:
            t_ns = ctx.aligned.t_ns("robot")
            ...

and registers it in its packaging metadata::

    [project.entry-points."fusionctl.estimators"]
    mine = "my_package.module:MyEstimator"

:class:`RunContext` is the one argument of ``run``: new fields are added to it, never new
arguments, so a plugin written for API 2 keeps working. The names in ``__all__`` are the
stable surface (docs/plugins.md documents each); everything else in fusionctl may change.
The maths (kinematics, orientation, the EKF back-end, the complementary filter, the
elastic-joint model) is imported on first use, so that listing plugins stays fast.
"""

from __future__ import annotations

import importlib
import json
import re
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Generic, TypeVar

import numpy as np
import polars as pl

from fusionctl.core.kinematics import RobotKinematics
from fusionctl.config import setting
from fusionctl.io.formats import Format
from fusionctl.io.schemas import column_family
from fusionctl.io.stream import Stream
from fusionctl.core.robot import N_JOINTS, Calibration, RobotSpec, Tool
from fusionctl.errors import ConfigError, DataError, EstimatorError, nearest
from fusionctl.rundir import RunInfo

if TYPE_CHECKING:   # the lazily imported maths, for type checkers (see __getattr__)
    from fusionctl.core import elastic
    from fusionctl.core.filters.complementary import (
        cartesian_complementary, replace_measured_components, white_noise_std,
    )
    from fusionctl.core.filters.ekf import (
        EKFResult, EKFSettings, FilterDivergence, Measurements, run_ekf, tcp_from_result,
    )
    from fusionctl.core.kinematics import GRAVITY
    from fusionctl.core.orientation import quaternions_from_matrices, quaternions_from_rotvecs

API_VERSION = 2
"""The plugin API this fusionctl provides; a plugin declares the one it is written for as
``api_version`` (inherited from :class:`Estimator`)."""

RESERVED_COLUMNS = ("t_ns", "x", "y", "z", "cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz",
                    *(f"q_{i}" for i in range(N_JOINTS)), "qw", "qx", "qy", "qz")
QUATERNION_COLUMNS = ("qw", "qx", "qy", "qz")
# The robot stream's joint and TCP columns (schemas/robot.toml), in joint order.
Q_COLUMNS = column_family("robot", "actual_q_{i}")               # encoder angles, rad
QD_COLUMNS = column_family("robot", "actual_qd_{i}")             # encoder rates, rad/s
TARGET_Q_COLUMNS = column_family("robot", "target_q_{i}")        # commanded angles, rad
TCP_POSE_COLUMNS = column_family("robot", "actual_TCP_pose_{i}") # controller's TCP: x y z (m), rotation vector (rad)
_COV_INDEX = (("cov_xx", 0, 0), ("cov_xy", 0, 1), ("cov_xz", 0, 2),
              ("cov_yy", 1, 1), ("cov_yz", 1, 2), ("cov_zz", 2, 2))
_DIAG_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


def param(default: Any, *, unit: str = "", doc: str = "", gt: float | None = None, ge: float | None = None,
          lt: float | None = None, le: float | None = None, choices: tuple[Any, ...] | None = None) -> Any:
    """A config field with a default, a unit and a one-line doc (shown by ``fusionctl plugins``),
    and optional constraints that the config loader checks, naming the key: bounds ``gt``,
    ``ge``, ``lt``, ``le`` of a number and ``choices`` (fusionctl.config.setting)."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("config defaults must be immutable: use a tuple")
    return setting(default, unit=unit, doc=doc, gt=gt, ge=ge, lt=lt, le=le, choices=choices)


# --- what an estimator sees ---------------------------------------------------------------

_VIEW_NAME = re.compile(r"^resampled_(?P<rate>[0-9][0-9.e+-]*)hz$")


def view_name(rate_hz: float) -> str:
    """``resampled_<rate>hz``, the rate in Hz as the shortest decimal that reads back as the same
    float, without a trailing ``.0`` (resampled_100hz, resampled_62.5hz)."""
    text = repr(float(rate_hz))
    return f"resampled_{text[:-2] if text.endswith('.0') else text}hz"


def view_rate(name: str) -> float | None:
    """The rate (Hz) of the view ``name`` when ``name`` is a view's name as :func:`view_name`
    spells it and the rate is a positive finite number; None otherwise."""
    m = _VIEW_NAME.match(name)
    if m is None:
        return None
    try:
        rate = float(m.group("rate"))
    except ValueError:
        return None
    return rate if np.isfinite(rate) and rate > 0 and view_name(rate) == name else None


@dataclass(frozen=True)
class AlignedRun:
    """One ingested run as an estimator sees it.

    ``streams`` maps a stream name (``robot``, ``imu``, ``optical``, ``tracker``) to the
    table of ``aligned/<name>.parquet``: every sample, ``t_ns`` (int64 ns) on the reference
    (robot controller) clock, columns as in docs/architecture.md. The resampled views
    ``resampled_<rate>hz`` (:meth:`view`) are made on request: the stage's loader resamples
    the aligned streams at any rate asked for and caches the table in aligned/. The stage
    loads tables lazily, on first access; tests may pass a plain dict (holding the views
    they use).
    """

    name: str
    root: Path
    info: RunInfo | None
    streams: Mapping[str, pl.DataFrame]
    timing: Mapping[str, Any] = field(default_factory=dict)

    def has(self, name: str) -> bool:
        """The run has stream ``name``, or can make the view ``name`` (``resampled_<rate>hz``)."""
        return name in self.streams

    def view(self, rate_hz: float) -> pl.DataFrame:
        """The aligned streams resampled on a uniform grid of ``rate_hz`` Hz over the robot
        stream's span (``aligned/resampled_<rate>hz.parquet``, schema ``resampled``: ``t_ns``,
        ``<stream>.<column>`` null inside gaps, ``<stream>.gap``), made on first use and
        cached. EstimatorError for a rate that is not a positive number of Hz or a run
        that cannot make the view."""
        if isinstance(rate_hz, bool) or not isinstance(rate_hz, (int, float)) or not np.isfinite(rate_hz) \
                or rate_hz <= 0:
            raise EstimatorError(f"a view's rate must be a positive number of Hz, got {rate_hz!r}",
                                 file=Path(self.root) / "aligned")
        return self.stream(view_name(rate_hz))

    def stream(self, name: str) -> pl.DataFrame:
        """The aligned table ``name``; EstimatorError naming the stream when the run lacks it."""
        if name not in self.streams:
            have = sorted(self.streams)
            hint = nearest(name, have)
            tip = f" Did you mean '{hint}'?" if hint else ""
            raise EstimatorError(f"run '{self.name}' has no aligned stream '{name}' "
                                 f"(has: {', '.join(have) or 'none'}).{tip}",
                                 file=Path(self.root) / "aligned" / f"{name}.parquet")
        return self.streams[name]

    def t_ns(self, name: str) -> np.ndarray:
        """The ``t_ns`` column of stream ``name`` as int64 nanoseconds (reference clock)."""
        df = self.stream(name)
        if "t_ns" not in df.columns:
            raise EstimatorError(f"stream '{name}' has no t_ns column", file=self._file(name))
        t = df["t_ns"]
        if t.null_count():
            raise EstimatorError(f"stream '{name}' has null timestamps", file=self._file(name), column="t_ns")
        return t.cast(pl.Int64).to_numpy()

    def columns(self, name: str, columns: Iterable[str]) -> np.ndarray:
        """Columns of stream ``name`` as a float64 array (N, k).

        A missing column is named (with the nearest existing one); a null or NaN value is
        reported with the stream, column and reference time of its first occurrence.
        """
        df = self.stream(name)
        columns = list(columns)
        for c in columns:
            if c not in df.columns:
                hint = nearest(c, df.columns)
                tip = f" Did you mean '{hint}'?" if hint else ""
                raise EstimatorError(f"stream '{name}' has no column '{c}'.{tip}", file=self._file(name))
        out = np.empty((df.height, len(columns)))
        for j, c in enumerate(columns):
            col = df[c]
            if col.null_count():
                self._bad_value(name, c, int(col.is_null().arg_max()), "null")
            try:
                out[:, j] = col.cast(pl.Float64).to_numpy()
            except pl.exceptions.PolarsError:
                raise EstimatorError(f"stream '{name}' column '{c}' is not numeric ({col.dtype})",
                                     file=self._file(name)) from None
            bad = ~np.isfinite(out[:, j])
            if bad.any():
                self._bad_value(name, c, int(np.argmax(bad)), "NaN" if np.isnan(out[bad, j][0]) else "infinite")
        return out

    def _file(self, name: str) -> Path:
        return Path(self.root) / "aligned" / f"{name}.parquet"

    def seconds_since_start(self, t_ns: int | None, stream: str) -> float | None:
        """``t_ns`` (reference clock) as seconds since the run's start (the robot stream's first
        sample, else ``stream``'s), as the reports give times; None for None."""
        if t_ns is None:
            return None
        first = self.streams["robot" if "robot" in self.streams else stream]["t_ns"]
        return (int(t_ns) - int(first.min())) * 1e-9 if len(first) else None

    def _bad_value(self, name: str, column: str, row: int, what: str) -> None:
        df = self.streams[name]
        t = df["t_ns"][row] if "t_ns" in df.columns else None
        raise EstimatorError(f"{what} value in input stream '{name}' (row {row}; t = seconds since the run's start)",
                             file=self._file(name), column=column, time_s=self.seconds_since_start(t, name))


@dataclass(frozen=True)
class RobotContext:
    """The robot an estimator works with.

    ``spec`` is the nominal model named by run.toml (or ``--robot``), ``calibration`` the
    DH deltas applied (None for the nominal model), ``tool`` the sensing unit, and
    ``kinematics`` the Pinocchio model of ``spec`` with ``calibration`` applied and the
    tool frames (flange, tool, imu, os1, os2, smr). ``RobotKinematics`` is not
    thread-safe: an estimator that runs threads builds its own with :meth:`new_kinematics`.
    """

    spec: RobotSpec
    calibration: Calibration | None
    tool: Tool
    kinematics: RobotKinematics
    calibration_file: Path | None = None

    @classmethod
    def build(cls, spec: RobotSpec, tool: Tool, calibration: Calibration | None = None, *,
              calibration_file: Path | None = None) -> RobotContext:
        return cls(spec=spec, calibration=calibration, tool=tool,
                   kinematics=RobotKinematics(spec, calibration, tool), calibration_file=calibration_file)

    @property
    def workspace_m(self) -> float:
        """The radius about the base (m) a TCP estimate must lie within: ``WORKSPACE_REACHES``
        times the arm's reach (the sum of its DH |a| and |d| plus the tool's offset)."""
        return workspace_radius_m(self.spec, self.tool)

    def new_kinematics(self, *, calibrated: bool = True) -> RobotKinematics:
        """A fresh model (own Pinocchio data); ``calibrated=False`` gives the nominal one."""
        return RobotKinematics(self.spec, self.calibration if calibrated else None, self.tool)


# A TCP estimate this many arm reaches from the base is no position of the tool but a numeric
# failure (a diverged filter, a unit error); scoring it gives overflows and null metrics.
WORKSPACE_REACHES = 3.0
DEFAULT_WORKSPACE_M = 10.0     # without a robot: beyond the reach of any arm of the lab


def workspace_radius_m(spec: RobotSpec, tool: Tool | None = None) -> float:
    """``WORKSPACE_REACHES`` x (sum of the DH |a| and |d| + the tool's TCP offset), in m."""
    a, d, _, _ = spec.dh.as_arrays()
    reach = float(np.abs(a).sum() + np.abs(d).sum())
    if tool is not None:
        reach += float(np.linalg.norm(np.asarray(tool.T_flange_tool)[:3, 3]))
    return WORKSPACE_REACHES * reach


# --- what an estimator returns ------------------------------------------------------------

@dataclass
class Estimate:
    """An estimated TCP trajectory.

    t_ns        (N,) int64, strictly increasing, reference clock [ns]
    xyz         (N, 3) TCP position in base [m]
    cov         (N, 3, 3) position covariance [m^2], or None
    q           (N, 6) joint angles [rad], or None
    diagnostics name -> (N,) float, NaN at rows without a value (e.g. ``nis_optical``)
    info        JSON-serialisable summary (outliers gated per sensor, events, back-end, ...)
    quat        (N, 4) TCP orientation in base, unit quaternion scalar first (qw, qx, qy, qz),
                or None (columns ``qw, qx, qy, qz``; fusionctl.core.orientation builds it)
    """

    t_ns: np.ndarray
    xyz: np.ndarray
    cov: np.ndarray | None = None
    q: np.ndarray | None = None
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    quat: np.ndarray | None = None

    def validate(self, plugin: str, *, workspace_m: float | None = None, start_ns: int | None = None) -> None:
        """Check shapes, finiteness, time order and that every position lies within
        ``workspace_m`` of the base (default ``DEFAULT_WORKSPACE_M``; the run stage passes
        ``RobotContext.workspace_m``); normalise dtypes in place.

        Raises EstimatorError naming ``plugin`` and the first offending row's time; a position
        out of the workspace is named by its time in seconds since ``start_ns`` (the run's
        start; default the estimate's first sample).
        """
        def fail(msg: str, row: int | None = None) -> None:
            t = None
            if row is not None and self.t_ns.ndim == 1 and 0 <= row < self.t_ns.shape[0]:
                t = float(self.t_ns[row] - self.t_ns[0]) * 1e-9     # seconds since the estimate's start
            raise EstimatorError(f"returned a malformed estimate: {msg}", plugin=plugin, time_s=t)

        t = np.asarray(self.t_ns)
        if t.ndim != 1 or t.shape[0] == 0:
            fail(f"t_ns must be a non-empty 1-D array, got shape {t.shape}")
        if not np.issubdtype(t.dtype, np.integer):
            fail(f"t_ns must be integer nanoseconds, got dtype {t.dtype}")
        self.t_ns = t.astype(np.int64, copy=False)
        n = self.t_ns.shape[0]
        step = np.diff(self.t_ns)
        if (step <= 0).any():
            k = int(np.argmax(step <= 0)) + 1
            fail(f"t_ns is not strictly increasing at row {k}", k)
        self.xyz = self._float(self.xyz, (n, 3), "xyz", fail)
        limit = DEFAULT_WORKSPACE_M if workspace_m is None else float(workspace_m)
        radius = np.hypot(np.hypot(self.xyz[:, 0], self.xyz[:, 1]), self.xyz[:, 2])   # no overflow
        far = ~(radius <= limit)
        if far.any():
            k = int(np.argmax(far))
            since = (int(self.t_ns[k]) - int(self.t_ns[0] if start_ns is None else start_ns)) * 1e-9
            raise EstimatorError(
                f"returned a position {radius[k]:.3g} m from the robot's base at {since:.3f} s after the "
                f"run's start (row {k}), outside the plausible workspace of {limit:.2f} m "
                f"({WORKSPACE_REACHES:g} robot reaches); the estimate is not scored", plugin=plugin)
        if self.cov is not None:
            self.cov = self._float(self.cov, (n, 3, 3), "cov", fail)
            asym = np.abs(self.cov - np.swapaxes(self.cov, 1, 2)).max(axis=(1, 2))
            scale = np.abs(self.cov).max(axis=(1, 2)) + 1e-30
            if (asym > 1e-9 * scale).any():
                k = int(np.argmax(asym > 1e-9 * scale))
                fail(f"cov is not symmetric at row {k}", k)
            diag = np.diagonal(self.cov, axis1=1, axis2=2)
            if (diag < 0).any():
                k = int(np.argmax((diag < 0).any(axis=1)))
                fail(f"cov has a negative variance at row {k}", k)
        if self.q is not None:
            self.q = self._float(self.q, (n, N_JOINTS), "q", fail)
        if self.quat is not None:
            self.quat = self._float(self.quat, (n, 4), "quat", fail)
            norm_error = np.abs(np.linalg.norm(self.quat, axis=1) - 1.0)
            if (norm_error > 1e-6).any():
                k = int(np.argmax(norm_error > 1e-6))
                fail(f"quat is not a unit quaternion at row {k}", k)
        if not isinstance(self.diagnostics, dict):
            fail("diagnostics must be a dict of name -> (N,) array")
        for name, values in list(self.diagnostics.items()):
            if not isinstance(name, str) or not _DIAG_NAME.match(name) or name in RESERVED_COLUMNS:
                fail(f"diagnostic name {name!r} must be lower_snake_case and not one of {', '.join(RESERVED_COLUMNS)}")
            arr = np.asarray(values, dtype=float) if np.asarray(values).dtype != object else None
            if arr is None or arr.shape != (n,):
                fail(f"diagnostic '{name}' must have shape ({n},), got {np.shape(values)}")
            if np.isinf(arr).any():
                k = int(np.argmax(np.isinf(arr)))
                fail(f"diagnostic '{name}' is infinite at row {k}", k)
            self.diagnostics[name] = arr
        if not isinstance(self.info, dict):
            fail("info must be a dict")
        try:
            self.info = json.loads(json.dumps(self.info, default=_json_default, allow_nan=False))
        except (TypeError, ValueError) as exc:
            fail(f"info is not JSON-serialisable ({exc})")

    @staticmethod
    def _float(value: Any, shape: tuple[int, ...], name: str, fail) -> np.ndarray:
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            fail(f"{name} is not numeric")
        if arr.shape != shape:
            fail(f"{name} must have shape {shape}, got {arr.shape}")
        bad = ~np.isfinite(arr)
        if bad.any():
            k = int(np.argmax(bad.reshape(shape[0], -1).any(axis=1)))
            fail(f"{name} is not finite (NaN or inf) at row {k}", k)
        return arr

    def to_frame(self) -> pl.DataFrame:
        """The table of ``estimates/<name>.parquet`` (diagnostics: NaN -> null). Call validate first."""
        cols: dict[str, Any] = {"t_ns": pl.Series("t_ns", self.t_ns, dtype=pl.Int64)}
        for j, axis in enumerate("xyz"):
            cols[axis] = self.xyz[:, j]
        if self.cov is not None:
            for name, i, j in _COV_INDEX:
                cols[name] = self.cov[:, i, j]
        if self.q is not None:
            for j in range(N_JOINTS):
                cols[f"q_{j}"] = self.q[:, j]
        if self.quat is not None:
            for j, name in enumerate(QUATERNION_COLUMNS):
                cols[name] = self.quat[:, j]
        for name in sorted(self.diagnostics):
            cols[name] = pl.Series(name, self.diagnostics[name], dtype=pl.Float64, nan_to_null=True)
        return pl.DataFrame(cols)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")



# --- what run() gets -----------------------------------------------------------------------

ConfigT = TypeVar("ConfigT")


def _print_warning(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class RunContext(Generic[ConfigT]):
    """The one argument of ``Estimator.run``: everything a plugin gets for one run.

    ``aligned`` is the run's aligned streams, ``robot`` the robot model and tool,
    ``config`` the typed config (an instance of the plugin's ``Config``), ``plugin`` the
    estimator's name, ``start_ns`` the run's start (first robot sample, int64 ns on the
    reference clock; None when the run has no robot stream). Fields are only ever added,
    with defaults, so that plugins written for API 2 keep working.
    """

    aligned: AlignedRun
    robot: RobotContext
    config: ConfigT
    plugin: str = ""
    start_ns: int | None = None
    warning_sink: Callable[[str], None] = field(default=_print_warning, repr=False, compare=False)

    @property
    def run_name(self) -> str:
        """The run's name (its folder's name)."""
        return self.aligned.name

    def warn(self, message: str) -> None:
        """Tell the user something about this run without failing it (a line on stderr)."""
        self.warning_sink(f"warning: {self.run_name}: estimator '{self.plugin}': {message}")

    def seconds(self, t_ns: int) -> float | None:
        """``t_ns`` (reference clock) as seconds since the run's start; None without a start."""
        return None if self.start_ns is None else (int(t_ns) - self.start_ns) * 1e-9


# --- the base class plugins subclass ---------------------------------------------------------

class Estimator(Generic[ConfigT]):
    """Base class of API-2 estimator plugins, generic in their config dataclass.

    Subclasses set ``name`` (the entry-point name), ``version``, ``requires`` (aligned
    streams read; the stage checks they exist before calling ``run``), ``summary``
    (optional; else the docstring's first paragraph) and ``Config``, and implement
    ``run(ctx)``. ``run`` is called on a fresh instance per run and must not write files.
    """

    api_version: ClassVar[int] = API_VERSION
    name: ClassVar[str] = ""
    version: ClassVar[str] = "0"
    requires: ClassVar[tuple[str, ...]] = ()
    summary: ClassVar[str] = ""

    @dataclass(frozen=True)
    class Config:
        """No options."""

    def run(self, ctx: RunContext[ConfigT]) -> Estimate:
        """The estimate of ``ctx.aligned`` (positions in base, m; times on the reference clock, ns)."""
        raise NotImplementedError(f"estimator '{self.name}' does not implement run(ctx)")

    run.not_implemented = True    # type: ignore[attr-defined]  # what the registry checks


# --- the maths a plugin uses, imported on first use -------------------------------------------

# Importing these takes about a second (scipy.signal, numba): ``fusionctl plugins`` and the
# campaign's planning import this module without needing them.
_LAZY = {
    "GRAVITY": "fusionctl.core.kinematics",
    "quaternions_from_matrices": "fusionctl.core.orientation",
    "quaternions_from_rotvecs": "fusionctl.core.orientation",
    "EKFSettings": "fusionctl.core.filters.ekf",
    "EKFResult": "fusionctl.core.filters.ekf",
    "Measurements": "fusionctl.core.filters.ekf",
    "FilterDivergence": "fusionctl.core.filters.ekf",
    "run_ekf": "fusionctl.core.filters.ekf",
    "tcp_from_result": "fusionctl.core.filters.ekf",
    "cartesian_complementary": "fusionctl.core.filters.complementary",
    "replace_measured_components": "fusionctl.core.filters.complementary",
    "white_noise_std": "fusionctl.core.filters.complementary",
}
_LAZY_MODULES = {"elastic": "fusionctl.core.elastic"}


def __getattr__(name: str) -> Any:
    if name in _LAZY_MODULES:
        value = importlib.import_module(_LAZY_MODULES[name])
    elif name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
    else:
        raise AttributeError(f"module 'fusionctl.plugin' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY) | set(_LAZY_MODULES))


__all__ = [
    # the contract
    "API_VERSION", "Estimator", "RunContext", "param",
    # what run() reads and returns
    "AlignedRun", "RobotContext", "Estimate", "QUATERNION_COLUMNS", "RESERVED_COLUMNS",
    "Q_COLUMNS", "QD_COLUMNS", "TARGET_Q_COLUMNS", "TCP_POSE_COLUMNS",
    "workspace_radius_m", "WORKSPACE_REACHES", "DEFAULT_WORKSPACE_M",
    # the errors a plugin raises
    "ConfigError", "EstimatorError",
    # the robot model
    "RobotKinematics", "RobotSpec", "Tool", "Calibration", "N_JOINTS", "GRAVITY",
    # orientation
    "quaternions_from_matrices", "quaternions_from_rotvecs",
    # the EKF back-end
    "EKFSettings", "EKFResult", "Measurements", "FilterDivergence", "run_ekf", "tcp_from_result",
    # the complementary filter
    "cartesian_complementary", "replace_measured_components", "white_noise_std",
    # the elastic-joint model (module: elastic.link_angles, elastic.deflected_angles, ...)
    "elastic",
    # a raw-format plugin (entry-point group fusionctl.formats)
    "Format", "Stream", "setting", "DataError",
]
