"""Static pose tables: the IPA reader, the generic pose CSV, the pose-table run's ingest.

Real values from tests/fixtures/real/ipa-ur10 (a CB-series UR10 under a Leica tracker
with a T-Mac). The nominal-FK figures are derived here with an independent plain-numpy
DH product and an alternating Kabsch / probe-offset fit, from a plain-Python parse of
the CSV: nothing of fusionctl's kinematics or registration is used for the expectation.
"""

from __future__ import annotations

import csv

import numpy as np
import polars as pl
import pytest
from tests.support.poses import SERIES, pose_run
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from fusionctl.cli import cli
from fusionctl.errors import ConfigError, DataError
from fusionctl.io import detect, poses, schemas

UR10_A = [0.0, -0.612, -0.5723, 0.0, 0.0, 0.0]
UR10_D = [0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922]
UR10_ALPHA = [np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0]
JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
          "wrist_3_joint"]


def plain_parse(path):
    """Joint angles (rad), points (m) and Euler angles (deg) by the csv module alone."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter=";"))
    num = lambda r, k: float(r[k].replace(",", "."))
    q = np.array([[num(r, k) for k in JOINTS] for r in rows])
    y = np.array([[num(r, f"measurement_{k}") for k in "xyz"] for r in rows]) / 1000.0
    e = np.array([[num(r, f"measurement_r{k}") for k in "xyz"] for r in rows])
    return q, y, e


def flange_poses(q):
    T = np.tile(np.eye(4), (len(q), 1, 1))
    for i in range(6):
        ct, st = np.cos(q[:, i]), np.sin(q[:, i])
        ca, sa = np.cos(UR10_ALPHA[i]), np.sin(UR10_ALPHA[i])
        L = np.zeros_like(T)
        L[:, 0, 0], L[:, 0, 1], L[:, 0, 2], L[:, 0, 3] = ct, -st * ca, st * sa, UR10_A[i] * ct
        L[:, 1, 0], L[:, 1, 1], L[:, 1, 2], L[:, 1, 3] = st, ct * ca, -ct * sa, UR10_A[i] * st
        L[:, 2, 1], L[:, 2, 2], L[:, 2, 3], L[:, 3, 3] = sa, ca, UR10_D[i], 1.0
        T = T @ L
    return T


def nominal_rms_mm(q, y, iterations=400, *, with_rotation=False):
    """RMS of nominal FK from the tracker after the best rigid registration + probe offset
    (and, ``with_rotation``, the registration's rotation R_tracker_base)."""
    T = flange_poses(q)
    Rf, pf = T[:, :3, :3], T[:, :3, 3]
    s = np.array([0.0, 0.0, 0.1])
    for _ in range(iterations):
        P = pf + Rf @ s
        mp, my = P.mean(0), y.mean(0)
        U, _, Vt = np.linalg.svd((P - mp).T @ (y - my))
        R = Vt.T @ np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))]) @ U.T
        t = my - R @ mp
        s = np.linalg.lstsq(Rf.reshape(-1, 3), ((y - t) @ R - pf).ravel(), rcond=None)[0]
    r = np.linalg.norm((pf + Rf @ s) @ R.T + t - y, axis=1)
    rms = float(np.sqrt(np.mean(r ** 2)) * 1e3)
    return (rms, s, R) if with_rotation else (rms, s)


@pytest.mark.parametrize("series,rows,rms_mm", [("A", 11911, 0.84), ("B", 1495, 1.08)])
def test_ipa_tables_real_values(series, rows, rms_mm):
    st = poses.read(SERIES[series], format="ipa-poses")
    df = st.table
    schemas.validate(df, "poses")
    assert df.height == rows and st.report["rows"] == rows
    q, y, euler = plain_parse(SERIES[series])
    assert np.array_equal(df.select([f"q_{i}" for i in range(6)]).to_numpy(), q)
    assert np.allclose(df.select("x", "y", "z").to_numpy(), y, atol=1e-12)
    R_plain = Rotation.from_euler("XYZ", euler, degrees=True)
    assert (poses.rotations(df).inv() * R_plain).magnitude().max() < 1e-9
    assert df["line"][0] == 2 and df["line"][-1] == rows + 1
    rms, s = nominal_rms_mm(q, y)
    assert rms == pytest.approx(rms_mm, abs=0.01)
    assert s[2] == pytest.approx(0.093, abs=0.002)        # the T-Mac sits ~93 mm out along flange z


def test_series_a_times_and_series_b_lost_stamps():
    a = poses.read(SERIES["A"], format="ipa-poses").table
    assert a["t_ns"][0] == 1594744744 * 10**9               # 2020-07-14 16:39:04 as written
    assert a["temperature"].min() == pytest.approx(22.93, abs=1e-3)
    b = poses.read(SERIES["B"], format="ipa-poses")
    assert b.table["t_ns"].null_count() == 1495
    assert "scientific notation" in b.report["warning"] and "'2,02011E+13'" in b.report["warning"]
    assert b.table["std_x"][0] == pytest.approx(0.031674e-3)


def test_detects_the_ipa_layout():
    assert detect.detect(SERIES["A"]) == "ipa-poses"
    assert detect.detect(SERIES["B"]) == "ipa-poses"


def _ipa_lines(n=12):
    return SERIES["B"].read_text().splitlines()[: n + 1]


def test_bad_cell_names_line_and_column(tmp_path):
    lines = _ipa_lines()
    cells = lines[5].split(";")
    cells[9] = "1,2,3"                                      # elbow_joint
    lines[5] = ";".join(cells)
    p = tmp_path / "p.csv"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as exc:
        poses.read(p, format="ipa-poses")
    assert exc.value.line == 6 and exc.value.column == "elbow_joint" and str(p) in str(exc.value)


def test_short_line_and_missing_column(tmp_path):
    lines = _ipa_lines()
    lines[3] = lines[3].rsplit(";", 1)[0]
    p = tmp_path / "p.csv"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match="has 25 fields, the header has 26") as exc:
        poses.read(p, format="ipa-poses")
    assert exc.value.line == 4
    lines = _ipa_lines()
    lines[0] = lines[0].replace("measurement_y", "measurement_yy")
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match="no column 'measurement_y'") as exc:
        poses.read(p, format="ipa-poses")
    assert exc.value.line == 1 and exc.value.column == "measurement_y"


def test_header_only_and_degrees_as_radians(tmp_path):
    p = tmp_path / "p.csv"
    p.write_text(_ipa_lines()[0] + "\n")
    with pytest.raises(DataError, match="no poses"):
        poses.read(p, format="ipa-poses")
    lines = _ipa_lines()
    cells = lines[2].split(";")
    cells[8] = "-90,0"                                      # shoulder_lift_joint in degrees
    lines[2] = ";".join(cells)
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match="degrees declared as rad") as exc:
        poses.read(p, format="ipa-poses")
    assert exc.value.line == 3 and exc.value.column == "shoulder_lift_joint"


def _generic_csv(path, n=40):
    """Series B's first rows rewritten as a plain comma CSV: joints in degrees, points in m."""
    q, y, e = plain_parse(SERIES["B"])
    with open(path, "w") as fh:
        fh.write("j1,j2,j3,j4,j5,j6,X,Y,Z,a,b,c,T\n")
        fh.writelines(",".join(repr(float(v)) for v in [*np.degrees(q[k]), *y[k], *e[k], 21.5]) + "\n" for k in range(n))
    return q[:n], y[:n], e[:n]


GENERIC = {"joint_columns": ["j1", "j2", "j3", "j4", "j5", "j6"], "joint_unit": "deg",
           "position_columns": ["X", "Y", "Z"], "position_unit": "m", "rotation_columns": ["a", "b", "c"],
           "temperature_column": "T"}


def test_generic_pose_csv_mapping(tmp_path):
    q, y, e = _generic_csv(tmp_path / "g.csv")
    st = poses.read(tmp_path / "g.csv", GENERIC, format="pose-csv")
    df = st.table
    schemas.validate(df, "poses")
    assert df.height == 40 and "t_ns" not in df.columns
    assert np.allclose(df.select([f"q_{i}" for i in range(6)]).to_numpy(), q, atol=1e-12)
    assert np.allclose(df.select("x", "y", "z").to_numpy(), y, atol=1e-12)
    assert (poses.rotations(df).inv() * Rotation.from_euler("XYZ", e, degrees=True)).magnitude().max() < 1e-9
    assert df["temperature"].unique().to_list() == [21.5]


def test_generic_pose_csv_needs_a_position_unit(tmp_path):
    _generic_csv(tmp_path / "g.csv")
    opts = {k: v for k, v in GENERIC.items() if k != "position_unit"}
    with pytest.raises(ConfigError, match="unit of the positions must be stated") as exc:
        poses.read(tmp_path / "g.csv", opts, format="pose-csv")
    assert exc.value.key == "position_unit"


def test_ingest_pose_run_cli(tmp_path):
    run = pose_run(tmp_path, "B")
    res = CliRunner().invoke(cli, ["ingest", str(run)])
    assert res.exit_code == 0, res.output
    assert "1495 rows" in res.stdout and "scientific notation" in res.stderr
    df = pl.read_parquet(run / "streams" / "poses.parquet")
    assert df.height == 1495 and not (run / "aligned").exists() and not (run / "timing.json").exists()


def test_ingest_generic_run_names_run_toml_key(tmp_path):
    run = tmp_path / "g"
    (run / "raw").mkdir(parents=True)
    _generic_csv(run / "raw" / "g.csv")
    opts = "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in GENERIC.items()
                   if k not in ("position_unit", "joint_unit"))
    (run / "run.toml").write_text('path = "static"\nrobot = "ur10"\ntool = "tmac"\n\n[devices.poses]\n'
                                  f'file = "raw/g.csv"\nformat = "pose-csv"\n\n[devices.poses.options]\n{opts}'
                                  'joint_unit = "degrees"\n')
    res = CliRunner().invoke(cli, ["ingest", str(run)])
    assert res.exit_code == 2
    assert "run.toml" in res.stderr and "devices.poses.options.joint_unit" in res.stderr
    (run / "run.toml").write_text((run / "run.toml").read_text().replace('"degrees"', '"deg"'))
    res = CliRunner().invoke(cli, ["ingest", str(run)])
    assert res.exit_code == 2 and "devices.poses.options.position_unit" in res.stderr
    assert not (run / "streams").exists()
    (run / "run.toml").write_text((run / "run.toml").read_text() + 'position_unit = "m"\n')
    res = CliRunner().invoke(cli, ["ingest", str(run)])
    assert res.exit_code == 0, res.output
    assert pl.read_parquet(run / "streams" / "poses.parquet").height == 40


def test_pose_run_refuses_other_devices(tmp_path):
    run = pose_run(tmp_path, "B", options='\n[devices.robot]\nfile = "raw/poses.csv"\n')
    res = CliRunner().invoke(cli, ["ingest", str(run)])
    assert res.exit_code == 2 and "devices.robot" in res.stderr


def test_align_refuses_a_pose_run(tmp_path):
    run = pose_run(tmp_path, "B")
    res = CliRunner().invoke(cli, ["align", str(run)])
    assert res.exit_code == 2 and "no clocks to align" in res.stderr


def test_non_text_byte_past_the_head_names_its_line(tmp_path):
    lines = SERIES["A"].read_text().splitlines()[:1001]          # ~200 KB, beyond the 64 KiB head
    data = ("\n".join(lines) + "\n").encode()
    cut = data.index(b"\n", 150_000) + 1
    p = tmp_path / "p.csv"
    p.write_bytes(data[:cut] + b"\xff" + data[cut:])
    with pytest.raises(DataError, match="not a text file") as exc:
        poses.read(p, format="ipa-poses")
    assert exc.value.line == data[:cut].count(b"\n") + 1
