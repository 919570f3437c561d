"""Trajectory export: an estimate, the tracker reference or the truth as TUM, KITTI, CSV or Parquet.

Every format carries time in seconds on the reference (robot controller) clock, the TCP
position in base [m] and its orientation as a unit quaternion (TUM's ``qx qy qz qw``
order in .tum, ``qw, qx, qy, qz`` columns in CSV/Parquet, a 3x4 pose matrix in KITTI,
whose stamps go to a ``.times.txt`` beside it). A trajectory without an orientation (the
tracker measures a point, an estimator may give only xyz) gets the identity.

fusionctl scores an estimate by interpolating it linearly to the tracker's time stamps
(``fusionctl.core.metrics.associate``); evo associates by nearest stamp instead. With
``at_reference_times`` the estimate is exported already interpolated to the reference's
stamps and the reference to the same rows, so ``evo_ape`` associates every row with
itself and reproduces metrics.json's 3-D RMSE (:func:`evo_command`).
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
from scipy.spatial.transform import Rotation

from fusionctl.core import metrics
from fusionctl.core.orientation import quaternions_from_matrices
from fusionctl.errors import ConfigError, EvaluationError, unknown_choice
from fusionctl.estimators import QUATERNION_COLUMNS
from fusionctl.io.atomic import write_text
from fusionctl.io.parquet import read_table, write_table
from fusionctl.io.schemas import column_family
from fusionctl.rundir import RunDir

FORMATS = ("tum", "kitti", "csv", "parquet")
REFERENCES = ("tracker", "truth")
XYZ = column_family("estimate", "{i}")            # x, y, z (estimates and evaluation/reference.parquet)
TRUE_TCP = column_family("truth", "tcp_{i}")
SUFFIX = {"tum": ".tum", "kitti": ".kitti", "csv": ".csv", "parquet": ".parquet"}


@dataclass
class Trajectory:
    """Poses on the reference clock: t_ns (N,) int64, xyz (N, 3) m, quat (N, 4) wxyz."""

    t_ns: np.ndarray
    xyz: np.ndarray
    quat: np.ndarray

    def rows(self, keep: np.ndarray) -> "Trajectory":
        return Trajectory(self.t_ns[keep], self.xyz[keep], self.quat[keep])


def _identity(n: int) -> np.ndarray:
    q = np.zeros((n, 4))
    q[:, 0] = 1.0
    return q


def load_estimate(run_dir: str | Path, name: str) -> Trajectory:
    """estimates/<name>.parquet as a Trajectory (identity orientation when it has none)."""
    rd = RunDir(run_dir)
    f = rd.estimate(name)
    if not f.is_file():
        have = sorted(p.stem for p in rd.estimates.glob("*.parquet")) if rd.estimates.is_dir() else []
        raise unknown_choice("estimate", name, have) if have else EvaluationError(
            f"run has no estimates (run `fusionctl run {run_dir}` first)", file=f)
    df, _ = read_table(f, schema="estimate")
    xyz = df.select(*XYZ).to_numpy().astype(float)
    quat = (df.select(*QUATERNION_COLUMNS).to_numpy().astype(float)
            if all(c in df.columns for c in QUATERNION_COLUMNS) else _identity(df.height))
    return Trajectory(df["t_ns"].cast(pl.Int64).to_numpy(), xyz, quat)


def load_reference(run_dir: str | Path, reference: str = "tracker") -> Trajectory:
    """The tracker's TCP in base as evaluate mapped it (evaluation/reference.parquet, rows it
    could map), or the simulation's truth (truth.parquet; for scoring only)."""
    if reference not in REFERENCES:
        raise unknown_choice("reference", reference, REFERENCES)
    rd = RunDir(run_dir)
    if reference == "tracker":
        f = rd.evaluation / "reference.parquet"
        if not f.is_file():
            raise EvaluationError(f"no tracker reference yet: run `fusionctl evaluate {run_dir}` first", file=f)
        df, _ = read_table(f)
        df = df.drop_nulls(list(XYZ))
        return Trajectory(df["t_ns"].cast(pl.Int64).to_numpy(), df.select(*XYZ).to_numpy().astype(float),
                          _identity(df.height))
    f = rd.truth
    if not f.is_file():
        raise EvaluationError("--reference truth needs truth.parquet (simulated runs only)", file=f)
    df, _ = read_table(f)
    return Trajectory(df["t_ns"].cast(pl.Int64).to_numpy(),
                      df.select(*TRUE_TCP).to_numpy().astype(float), _identity(df.height))


def at_times(traj: Trajectory, reference: Trajectory) -> tuple[Trajectory, Trajectory]:
    """``traj`` interpolated to the reference's stamps exactly as evaluate scores it (linear in
    position, slerp in orientation), and the reference rows it covers: identical stamps."""
    idx, xyz, _ = metrics.associate(reference.t_ns, reference.xyz, traj.t_ns, traj.xyz)
    if len(idx) < 2:
        raise EvaluationError("the estimate does not overlap the reference")
    R = Rotation.from_quat(traj.quat[:, [1, 2, 3, 0]]).as_matrix()
    R_at, _ = metrics.interpolate_rotations(traj.t_ns, R, reference.t_ns[idx])
    return Trajectory(reference.t_ns[idx], xyz, quaternions_from_matrices(R_at)), reference.rows(idx)


def _seconds(t_ns: np.ndarray) -> list[str]:
    # Exact decimal seconds from integer ns (no float rounding in the file).
    return [f"{t // 1_000_000_000}.{t % 1_000_000_000:09d}" if t >= 0 else f"{t * 1e-9:.9f}"
            for t in (int(v) for v in t_ns)]


def write_trajectory(traj: Trajectory, out: str | Path, fmt: str) -> list[Path]:
    """Write ``traj`` as ``fmt``; returns the files written (KITTI: the poses and the times)."""
    if fmt not in FORMATS:
        raise unknown_choice("format", fmt, FORMATS)
    out = Path(out)
    secs = _seconds(traj.t_ns)
    x, q = traj.xyz, traj.quat
    if fmt == "tum":
        lines = [f"{s} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {r[1]:.12f} {r[2]:.12f} {r[3]:.12f} {r[0]:.12f}"
                 for s, p, r in zip(secs, x, q)]
        write_text(out, "# timestamp tx ty tz qx qy qz qw (s, m; reference clock, robot base)\n"
                   + "\n".join(lines) + "\n")
        return [out]
    if fmt == "kitti":
        R = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
        T = np.concatenate([R, x[:, :, None]], axis=2).reshape(-1, 12)
        write_text(out, "\n".join(" ".join(f"{v:.12e}" for v in row) for row in T) + "\n")
        times = out.with_suffix(".times.txt")
        write_text(times, "\n".join(secs) + "\n")
        return [out, times]
    if fmt == "csv":
        lines = ["t_s,x,y,z,qw,qx,qy,qz"] + [
            f"{s},{p[0]:.9f},{p[1]:.9f},{p[2]:.9f},{r[0]:.12f},{r[1]:.12f},{r[2]:.12f},{r[3]:.12f}"
            for s, p, r in zip(secs, x, q)]
        write_text(out, "\n".join(lines) + "\n")
        return [out]
    df = pl.DataFrame({"t_ns": pl.Series(traj.t_ns, dtype=pl.Int64), "t_s": traj.t_ns * 1e-9,
                       "x": x[:, 0], "y": x[:, 1], "z": x[:, 2],
                       **{c: q[:, j] for j, c in enumerate(QUATERNION_COLUMNS)}})
    write_table(df, out, metadata={"export": {"clock": "reference", "frame": "base", "units": "s, m"}})
    return [out]


def export(run_dir: str | Path, estimator: str | None, fmt: str, out_dir: str | Path, *,
           reference: str = "tracker", at_reference_times: bool = False,
           with_reference: bool = False) -> dict[str, list[Path]]:
    """Export estimate ``estimator`` (and/or the reference) of ``run_dir`` into ``out_dir``.

    Files are named ``<estimator>.<ext>`` and ``reference-<tracker|truth>.<ext>``. With
    ``at_reference_times`` both go out on the reference's stamps (the rows evaluate scores).
    Returns {"estimate": [...], "reference": [...]} (the files written per trajectory).
    """
    if fmt not in FORMATS:
        raise unknown_choice("format", fmt, FORMATS)
    if estimator is None and not with_reference:
        raise ConfigError("nothing to export: name an estimate with -e NAME or ask for --reference-only")
    out_dir = Path(out_dir)
    written: dict[str, list[Path]] = {}
    ref = load_reference(run_dir, reference) if (with_reference or at_reference_times) else None
    est = load_estimate(run_dir, estimator) if estimator is not None else None
    if est is not None and at_reference_times:
        est, ref = at_times(est, ref)
    if est is not None:
        written["estimate"] = write_trajectory(est, out_dir / f"{estimator}{SUFFIX[fmt]}", fmt)
    if ref is not None and (with_reference or at_reference_times):
        written["reference"] = write_trajectory(ref, out_dir / f"reference-{reference}{SUFFIX[fmt]}", fmt)
    return written


def evo_command(reference_file: Path, estimate_file: Path) -> str:
    """The evo_ape call that scores a TUM pair written with ``at_reference_times`` as fusionctl does:
    translation error, no alignment, every stamp associated with its twin."""
    return shlex.join(["evo_ape", "tum", str(reference_file), str(estimate_file),
                       "--pose_relation", "trans_part", "--t_max_diff", "1e-6"])
