"""UR RTDE CSV reader: the real official-client file, the ur_rtde dialect, recipe subsets."""

from __future__ import annotations

import hashlib

import numpy as np
import polars as pl
import pytest

from fusionctl.core.kinematics import RobotKinematics
from fusionctl.errors import DataError
from fusionctl.io import rtde
from fusionctl.io.parquet import read_metadata
from fusionctl.robots import load_robot

Q = [f"actual_q_{i}" for i in range(6)]


@pytest.fixture
def real_rtde(real_dir):
    return real_dir / "rtde" / "ur10_ursim_125hz_official_client.csv"


def _ingest(path, tmp_path, name="robot.parquet"):
    st = rtde.read(path)
    out = tmp_path / name
    st.write(out, lambda: {"ingest": st.report})
    return st, pl.read_parquet(out), out


def _plain_parse(path):
    """An independent parse: split each line on spaces, Python float() every cell."""
    lines = path.read_bytes().decode().split("\r\r\n")
    names = lines[0].split(" ")
    rows = [[float(v) for v in ln.split(" ")] for ln in lines[1:] if ln]
    return names, np.array(rows)


def test_real_official_client_file(real_rtde, tmp_path):
    st, df, out = _ingest(real_rtde, tmp_path)
    assert df.shape == (100, 118)
    assert df.columns[0] == "t_ns" and "timestamp" not in df.columns
    assert df["t_ns"][0] == 71_832_000_000 and df["t_ns"][-1] == 72_624_000_000
    assert np.all(np.diff(df["t_ns"].to_numpy()) == 8_000_000)          # 125 Hz exactly
    assert df.columns[-1] == "runtime_state" and df["runtime_state"].to_list() == [1] * 100
    assert df.schema["robot_mode"] == pl.Int64 and df["robot_mode"][0] == 7
    assert df.schema["joint_mode_0"] == pl.Int64 and df["joint_mode_0"][0] == 253
    # every numeric value is exactly what Python's float() makes of the text
    names, ref = _plain_parse(real_rtde)
    for j, name in enumerate(names[1:], start=1):
        assert np.array_equal(df[name].cast(pl.Float64).to_numpy(), ref[:, j]), name
    assert df["actual_q_0"][0] == -1.6007002035724085
    assert df["target_current_0"][0] == 3.567566321163677e-17
    assert st.report["rate_hz"] == 125.0 and st.report["dialect"] == "ur-client"
    assert st.report["duplicates_dropped"] == 0 and st.report["gaps"] == 0
    meta = read_metadata(out)
    assert meta["schema"] == "robot" and meta["units"]["actual_TCP_pose_3"] == "rad"
    assert meta["units"]["actual_q_0"] == "rad" and meta["units"]["t_ns"] == "ns"
    assert meta["ingest"]["rows"] == 100


def test_real_file_survives_as_geometry(real_rtde, tmp_path):
    """FK of the ingested actual_q with the UR10 nominal DH reproduces the controller's TCP."""
    _, df, _ = _ingest(real_rtde, tmp_path)
    kin = RobotKinematics(load_robot("ur10"))
    p = kin.positions(df.select(Q).to_numpy(), "flange")
    rpd = df.select([f"actual_TCP_pose_{i}" for i in range(3)]).to_numpy()
    assert np.abs(p - rpd).max() < 1e-9


def test_same_input_same_bytes(real_rtde, tmp_path):
    _, _, a = _ingest(real_rtde, tmp_path, "a.parquet")
    _, _, b = _ingest(real_rtde, tmp_path, "b.parquet")
    assert hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(b.read_bytes()).digest()


def _ur_rtde_file(path, t, extra_rows=()):
    """The SDU ur_rtde writer's dialect: commas, 6 fixed decimals, \\n."""
    head = "timestamp," + ",".join(Q) + ",actual_qd_0,robot_mode\n"
    lines = []
    for k, tk in enumerate(t):
        q = [0.1 * k, -1.5, 1.2, -0.3, 1.57, 0.0]
        lines.append(",".join(f"{v:.6f}" for v in [tk, *q, 0.25]) + ",7")
    for i in extra_rows:               # the timer thread wrote sample i twice
        lines.insert(i + 1, lines[i])
    path.write_text(head + "\n".join(lines) + "\n")


def test_ur_rtde_dialect_duplicates_and_skips(tmp_path):
    t = list(1000.0 + 0.002 * np.arange(50))
    del t[20:23]                                     # three samples skipped
    f = tmp_path / "ur_rtde.csv"
    _ur_rtde_file(f, t, extra_rows=(5, 30))          # two written twice
    st, df, _ = _ingest(f, tmp_path)
    assert st.report["dialect"] == "ur_rtde"
    assert st.report["rows_read"] == 49 and st.report["rows"] == 47
    assert st.report["duplicates_dropped"] == 2
    assert st.report["duplicate_lines"] == [8, 33]   # lines of the repeated copies (header is line 1)
    assert st.report["gaps"] == 1 and st.report["samples_missing"] == 3
    assert st.report["rate_hz"] == 500.0
    assert df.height == 47 and np.all(np.diff(df["t_ns"].to_numpy()) > 0)
    assert df["t_ns"][0] == 1_000_000_000_000
    assert df["actual_q_0"][6] == pytest.approx(0.6)   # rows after the dropped copy are in place
    assert df.schema["robot_mode"] == pl.Int64


def test_minimal_recipe_and_unknown_fields(tmp_path):
    f = tmp_path / "r.csv"
    rows = [f"{10 + 0.002 * k!r} " + " ".join(repr(0.01 * k + j) for j in range(6)) + f" {0.5 * k!r}"
            for k in range(20)]
    f.write_bytes(("timestamp " + " ".join(Q) + " payload_future_field\r\r\n"
                   + "\r\r\n".join(rows) + "\r\r\n").encode())
    _, df, out = _ingest(f, tmp_path)
    assert df.columns == ["t_ns", *Q, "payload_future_field"]
    assert df.schema["payload_future_field"] == pl.Float64
    assert df["payload_future_field"][3] == 1.5
    assert "payload_future_field" not in read_metadata(out)["units"]      # unit unknown: not invented


def test_fractional_value_in_an_integer_field(tmp_path):
    f = tmp_path / "r.csv"
    rows = [f"{10 + 0.002 * k!r} " + " ".join("0.5" for _ in range(6)) + (" 7" if k != 3 else " 7.5")
            for k in range(6)]
    f.write_bytes(("timestamp " + " ".join(Q) + " robot_mode\r\r\n" + "\r\r\n".join(rows) + "\r\r\n").encode())
    with pytest.raises(DataError) as exc:
        _ingest(f, tmp_path)
    assert exc.value.line == 5 and exc.value.column == "robot_mode"
    assert "not an integer: '7.5'" in exc.value.message


def test_blank_line_in_the_middle(tmp_path):
    f = tmp_path / "r.csv"
    rows = [f"{10 + 0.002 * k!r} " + " ".join("0.5" for _ in range(6)) for k in range(6)]
    rows.insert(3, "")
    f.write_bytes(("timestamp " + " ".join(Q) + "\r\r\n" + "\r\r\n".join(rows) + "\r\r\n").encode())
    with pytest.raises(DataError) as exc:
        _ingest(f, tmp_path)
    assert exc.value.line == 5 and "empty line" in exc.value.message


def _small(path, times, q3="0.5"):
    rows = [f"{t!r} " + " ".join("0.5" for _ in range(3)) + f" {q3 if k == 4 else '0.5'} 0.5 0.5"
            for k, t in enumerate(times)]
    path.write_bytes(("timestamp " + " ".join(Q) + "\r\r\n" + "\r\r\n".join(rows) + "\r\r\n").encode())
    return path


def test_infinite_joint_angle(tmp_path):
    f = _small(tmp_path / "r.csv", [10 + 0.002 * k for k in range(8)], q3="inf")
    with pytest.raises(DataError) as exc:
        _ingest(f, tmp_path)
    assert exc.value.line == 6 and exc.value.column == "actual_q_3" and "infinite value (inf)" in exc.value.message


def test_the_robot_schemas_value_rules_are_the_ones_the_reader_enforces():
    """The stream's schema check reads no column again (sink_table values_checked): the
    reader's own check must cover every finite and monotonic rule of schemas/robot.toml."""
    spec = rtde.schemas.get("robot")
    assert {c.name for c in spec.columns if c.finite} == set(rtde.REQUIRED[1:])     # check_finite
    assert {c.name: c.monotonic for c in spec.columns if c.monotonic} == {"t_ns": "strict"}


@pytest.mark.parametrize("q3", ["nan", "-inf"])
def test_a_non_finite_joint_angle_names_its_line(tmp_path, q3):
    f = _small(tmp_path / "r.csv", [10 + 0.002 * k for k in range(12)], q3=q3)
    with pytest.raises(DataError) as exc:
        _ingest(f, tmp_path)
    assert exc.value.line == 6 and exc.value.column == "actual_q_3"
    assert not list(tmp_path.glob("*.parquet")) and not list(tmp_path.glob(".tmp-*"))


def test_timestamps_in_ms_are_refused(tmp_path):
    f = _small(tmp_path / "r.csv", [71832.0 + 2.0 * k for k in range(8)])
    with pytest.raises(DataError) as exc:
        _ingest(f, tmp_path)
    assert exc.value.column == "timestamp" and "0.5 Hz" in exc.value.message and "ms" in exc.value.message
    assert not (tmp_path / "robot.parquet").exists()


def test_not_an_rtde_file(tmp_path):
    f = tmp_path / "x.csv"
    f.write_text("time,q0\n1,2\n")
    with pytest.raises(DataError) as exc:
        rtde.read(f)
    assert exc.value.line == 1 and "expected 'timestamp'" in exc.value.message


def _with_qd(path, qd2):
    """Ten rows of a recipe with actual_qd_0..5 beside actual_q; ``qd2`` the cells of actual_qd_2."""
    names = ["timestamp", *Q, *(f"actual_qd_{i}" for i in range(6))]
    rows = [" ".join([repr(10 + 0.002 * k), *["0.5"] * 6, "0.1", "0.1", qd2[k], "0.1", "0.1", "0.1"])
            for k in range(len(qd2))]
    path.write_bytes((" ".join(names) + "\r\r\n" + "\r\r\n".join(rows) + "\r\r\n").encode())
    return path


def test_nan_in_an_optional_column_is_kept_and_a_large_value_beside_it_refused(tmp_path):
    # a NaN can leave a row group's min/max statistics useless: the bounds check must still see
    # the value beyond actual_qd's bound (100 rad/s) two rows after it
    cells = ["0.1"] * 10
    cells[3] = "nan"
    _, df, _ = _ingest(_with_qd(tmp_path / "ok.csv", cells), tmp_path)
    assert df["actual_qd_2"].is_nan().to_list() == [k == 3 for k in range(10)]
    cells[5] = "250.0"
    with pytest.raises(DataError) as exc:
        _ingest(_with_qd(tmp_path / "bad.csv", cells), tmp_path, name="bad.parquet")
    assert exc.value.line == 7 and exc.value.column == "actual_qd_2" and "beyond +/-100" in exc.value.message
    assert not (tmp_path / "bad.parquet").exists()


def test_stream_is_lz4_with_the_values_of_a_plain_parse(real_rtde, tmp_path):
    """The streamed robot log is written with STREAM_COMPRESSION (lz4: the cheapest codec that
    keeps the disk goal, docs/ingest.md) and holds the very values a zstd write of the same
    parse holds."""
    import pyarrow.parquet as pq

    assert rtde.STREAM_COMPRESSION == ("lz4", None)
    _, df, out = _ingest(real_rtde, tmp_path)
    md = pq.read_metadata(out)
    codecs = {md.row_group(g).column(j).compression for g in range(md.num_row_groups)
              for j in range(md.num_columns)}
    assert codecs == {"LZ4"}
    ref = tmp_path / "zstd.parquet"
    rtde._typed(real_rtde, rtde.read_header(real_rtde)).sink_parquet(ref, compression="zstd", compression_level=3)
    assert df.equals(pl.read_parquet(ref))
    names, plain = _plain_parse(real_rtde)
    assert np.array_equal(df["t_ns"].to_numpy(), np.round(plain[:, 0] * 1e9).astype(np.int64))
