"""The one run context every stage starts from: run.toml, the robot, its tool and calibration.

``resolve_robot(info, robot=..., calibration=...)`` is the only place a run's robot model,
tool and calibration are loaded. Its error policy (fusionctl.errors' conventions):

- every problem with the robot, the tool or the calibration is a ConfigError (exit 2): an
  unknown model name, a missing or malformed file, and a calibration for another robot than
  the run's (accepted: the run's robot name, also with the ``+cal`` suffix of a calibrated
  model). A value that comes from run.toml is reported at run.toml's line and key
  (``run_toml_errors``); an error inside a file it names keeps naming that file.
- missing or unreadable data (a run not ingested, a column absent) is a DataError (exit 1).

``run_inputs(run_dir)`` is the run's context (``RunInputs``: run.toml, robot model and the
aligned streams present); ``load_inputs(run_dir)`` adds what evaluation and calibration read
(``TrackedRun``: the aligned robot and tracker tables, and, for scoring only, the truth).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from fusionctl.config import key_line
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.core.robot import Calibration, RobotSpec, Tool
from fusionctl.errors import ConfigError, EvaluationError
from fusionctl.io.parquet import read_table
from fusionctl.io.schemas import column_family
from fusionctl.robots import load_calibration, load_robot, load_tool
from fusionctl.rundir import RunDir, RunInfo, read_run_toml

NO_CALIBRATION = "none"   # --calibration none: the nominal model even if run.toml names a file

# Robot stream columns (schemas/robot.toml).
Q = column_family("robot", "actual_q_{i}")
QD = column_family("robot", "actual_qd_{i}")
TCP_POSE = column_family("robot", "actual_TCP_pose_{i}")
TARGET_Q = column_family("robot", "target_q_{i}")
TARGET_QD = column_family("robot", "target_qd_{i}")
TARGET_TCP = column_family("robot", "target_TCP_pose_{i}")[:3]    # the position part
XYZ = column_family("tracker", "{i}")                              # x, y, z (tracker, estimates)


# --- columns ----------------------------------------------------------------------------------

def column_array(df: pl.DataFrame, cols: Sequence[str], file: Path) -> np.ndarray:
    """The columns ``cols`` of ``df`` as a float (N, len(cols)) array, null as NaN.
    EvaluationError (exit 1) naming ``file`` and the first missing column."""
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise EvaluationError(f"has no column '{missing[0]}'", file=file, column=missing[0])
    return np.column_stack([df[c].cast(pl.Float64).fill_null(float("nan")).to_numpy() for c in cols])


def has_columns(df: pl.DataFrame, cols: Sequence[str]) -> bool:
    """Whether ``df`` has every column of ``cols``, none of them all null."""
    return all(c in df.columns for c in cols) and all(df[c].null_count() < df.height for c in cols)


# --- the robot ------------------------------------------------------------------------------------

@contextlib.contextmanager
def run_toml_errors(info: RunInfo, key: str) -> Iterator[None]:
    """Re-raise a ConfigError about run.toml's value of ``key`` (an unknown robot or tool name,
    a file that does not exist) naming run.toml, the line and the key. Errors inside a file
    the value names (a bad robot model) keep naming that file."""
    try:
        yield
    except ConfigError as exc:
        value = info.raw.get(key)
        names_value = isinstance(value, str) and exc.file in (str(Path(value)), str((info.root / value).resolve()))
        if exc.file is None:
            message = exc.message
        elif names_value and not Path(exc.file).exists():
            message = f"{exc.message}: '{value}'"          # e.g. "file not found: 'cal.toml'"
        else:
            raise
        file = info.root / "run.toml"
        raise ConfigError(message, file=file, key=key, line=key_line(toml_text(file), "", key)) from None


def toml_text(path: Path) -> str:
    """The text of a TOML file already parsed (for line numbers in errors); "" when unreadable."""
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return ""


@dataclass(frozen=True)
class RobotModel:
    """A run's robot: nominal model, tool, calibration (None: nominal) and the file it came from."""

    spec: RobotSpec
    tool: Tool
    calibration: Calibration | None
    calibration_file: Path | None

    def kinematics(self) -> RobotKinematics:
        """A new kinematic model (calibrated when there is a calibration) of the tool."""
        return RobotKinematics(self.spec, self.calibration, self.tool)


def calibration_file(info: RunInfo, calibration: str | Path | None) -> Path | None:
    """The calibration file to use: ``calibration`` when given (``"none"``: no file, the
    nominal model), else run.toml's."""
    if calibration is None:
        return info.calibration
    return None if str(calibration) == NO_CALIBRATION else Path(calibration)


def load_calibration_for(path: Path, spec: RobotSpec) -> Calibration:
    """The calibration file ``path``; ConfigError (exit 2) when it is for another robot than ``spec``."""
    cal = load_calibration(path)
    if cal.robot not in (spec.name, spec.name.removesuffix("+cal")):
        raise ConfigError(f"calibration is for robot '{cal.robot}', not '{spec.name}'",
                          file=path, key="robot")
    return cal


def resolve_robot(info: RunInfo, *, robot: str | Path | None = None,
                  calibration: str | Path | None = None) -> RobotModel:
    """The robot of a run: the model of run.toml (or ``robot``), its tool and calibration
    (``calibration`` overrides run.toml's; ``"none"``: the nominal model). ConfigError (exit 2)
    for any problem with them (see the module docstring)."""
    if robot is not None:
        spec = load_robot(robot)
    else:
        with run_toml_errors(info, "robot"):
            spec = load_robot(info.model_ref(info.robot))
    with run_toml_errors(info, "tool"):
        tool = load_tool(info.model_ref(info.tool))
    cal_file = calibration_file(info, calibration)
    if cal_file is None:
        cal = None
    elif calibration is None:
        with run_toml_errors(info, "calibration"):
            cal = load_calibration_for(cal_file, spec)
    else:
        cal = load_calibration_for(cal_file, spec)
    return RobotModel(spec=spec, tool=tool, calibration=cal, calibration_file=cal_file)


# --- the run context ------------------------------------------------------------------------------

@dataclass(frozen=True)
class RunInputs:
    """One run's context: its folder, run.toml, the aligned streams present and its robot
    model (``model``: resolved on first use, so that a stage needing no robot, such as noise,
    does not fail on one; ``robot``/``calibration`` are the overrides it is resolved with)."""

    rd: RunDir
    info: RunInfo
    streams: tuple[str, ...]      # names of aligned/<name>.parquet, sorted
    robot: str | Path | None = None
    calibration: str | Path | None = None

    @property
    def name(self) -> str:
        return self.info.name

    def has_stream(self, name: str) -> bool:
        return name in self.streams

    @functools.cached_property
    def model(self) -> RobotModel:
        """The run's robot (``resolve_robot``); ConfigError (exit 2) for any problem with it."""
        return resolve_robot(self.info, robot=self.robot, calibration=self.calibration)


def aligned_streams(rd: RunDir) -> tuple[str, ...]:
    """Names of the aligned streams of a run (none when it is not ingested)."""
    if not rd.aligned.is_dir():
        return ()
    return tuple(sorted(p.stem for p in rd.aligned.glob("*.parquet") if not p.name.startswith(".")))


def run_inputs(run_dir: str | Path, *, robot: str | Path | None = None, calibration: str | Path | None = None,
               info: RunInfo | None = None) -> RunInputs:
    """The context of the run at ``run_dir`` (``info``: its run.toml when already read).
    ConfigError (exit 2) when run.toml is missing or wrong."""
    rd = RunDir(run_dir)
    return RunInputs(rd=rd, info=info or read_run_toml(rd.root), streams=aligned_streams(rd), robot=robot,
                     calibration=calibration)


# --- what evaluation and calibration read ------------------------------------------------------------

@dataclass
class TrackedRun:
    """A run with the tracker: the aligned robot and tracker streams (reference clock), and
    for scoring only the simulator's truth (``truth``, ``truth_meta``)."""

    run: RunInputs
    robot: pl.DataFrame
    tracker_t: np.ndarray          # (N,) ns
    tracker_xyz: np.ndarray        # (N, 3) m, tracker frame; NaN for a dropout
    tracker_id: np.ndarray | None  # point ids of a point export
    truth: pl.DataFrame | None = None
    truth_meta: dict[str, Any] = field(default_factory=dict)
    _kin: RobotKinematics | None = None

    rd = property(lambda self: self.run.rd)
    info = property(lambda self: self.run.info)
    name = property(lambda self: self.run.name)
    spec = property(lambda self: self.run.model.spec)
    tool = property(lambda self: self.run.model.tool)
    calibration = property(lambda self: self.run.model.calibration)
    calibration_file = property(lambda self: self.run.model.calibration_file)

    @property
    def kinematics(self) -> RobotKinematics:
        if self._kin is None:
            self._kin = self.run.model.kinematics()
        return self._kin

    @property
    def robot_t(self) -> np.ndarray:
        return self.robot["t_ns"].cast(pl.Int64).to_numpy()


def load_inputs(run_dir: str | Path, *, calibration: str | Path | None = None, truth: bool = False) -> TrackedRun:
    """Read run.toml, aligned/robot and aligned/tracker (and, for scoring, the truth when the run
    has one; only scoring passes ``truth=True``: calibration and registration never do).
    EvaluationError (exit 1) when the run is not ingested."""
    rd = RunDir(run_dir)
    info = read_run_toml(rd.root)
    robot_file = rd.aligned_stream("robot")
    tracker_file = rd.aligned_stream("tracker")
    for f in (robot_file, tracker_file):
        if not f.is_file():
            raise EvaluationError(f"run not ingested (no aligned {f.stem} stream): run "
                                  f"`fusionctl ingest {rd.root}` first", file=f)
    robot, _ = read_table(robot_file)
    tracker, _ = read_table(tracker_file)
    if "t_ns" not in robot.columns or "t_ns" not in tracker.columns:
        raise EvaluationError("has no t_ns column", file=robot_file if "t_ns" not in robot.columns else tracker_file)
    xyz = column_array(tracker, XYZ, tracker_file)
    ids = tracker["point_id"].to_numpy() if "point_id" in tracker.columns else None
    context = RunInputs(rd=rd, info=info, streams=aligned_streams(rd), calibration=calibration)
    _ = context.model       # the robot resolves (or fails) here, before any table is used
    inputs = TrackedRun(run=context, robot=robot, tracker_t=tracker["t_ns"].cast(pl.Int64).to_numpy(),
                        tracker_xyz=xyz, tracker_id=ids)
    if truth and rd.truth.is_file():
        inputs.truth, meta = read_table(rd.truth)
        inputs.truth_meta = meta.get("truth", {}) if isinstance(meta.get("truth"), dict) else {}
    return inputs
