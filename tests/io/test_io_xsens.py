"""Xsens MT Manager export reader: the three real exports, wraps, delimiters, units."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from fusionctl.errors import DataError
from fusionctl.io import xsens

MT4_HEAD = ("// Start Time: Unknown\n// Update Rate: 100.0Hz\n// Filter Profile: general (39.1)\n"
            "// Firmware Version: 1.8.2\n")


def test_mt46_export(real_dir):
    st = xsens.read(real_dir / "xsens" / "MT46_01-000_00B42D4D.txt")
    df = st.table
    assert df["packet_counter"].to_list() == [4097, 4098, 4099, 4100, 4101]     # "04097": zero-padded
    assert df["acc_x"].to_list() == [9.645108, 9.622599, 9.647392, 9.630348, 9.630374]
    assert df["gyr_z"][2] == -0.000289
    assert df.select("quat_w", "quat_x", "quat_y", "quat_z").row(0) == (0.414280, -0.578860, -0.508282, -0.484709)
    # no SampleTimeFine exported: time = PacketCounter / 100 Hz (rate from the header)
    assert df["t_ns"].to_list() == [40_970_000_000 + 10_000_000 * k for k in range(5)]
    rep = st.report
    assert rep["rate_hz"] == 100.0 and rep["rate_source"] == "header"
    assert rep["time_base"] == "PacketCounter / rate" and rep["device_id"] == "00B42D4D"
    assert rep["columns_not_exported"] == ["SampleTimeFine"]
    assert rep["columns_dropped"] == ["Day", "Month", "Second", "Year"]
    assert "sample_time_fine" not in df.columns


def test_mt2022_export_without_rate(real_dir):
    st = xsens.read(real_dir / "xsens" / "MT2022_ACC_GYRO_ROT_MAT_COMMA_00B42D4B.txt")
    df = st.table
    assert df["packet_counter"].to_list() == list(range(51400, 51405))
    assert df["acc_x"][0] == 0.074225 and df["acc_z"][4] == 9.956912
    assert df["mat_11"][0] == -0.440001 and df["mat_21"][0] == -0.897938 and df["mat_33"][0] == 0.999947
    rep = st.report
    assert rep["style"] == "mt2022" and rep["device_id"] == "00B42D4B" and rep["delimiter"] == ","
    # SampleTimeFine is NaN throughout and the header has no rate: 100 Hz assumed, and said so
    assert rep["rate_source"] == "assumed" and rep["rate_hz"] == 100.0
    assert "assumed 100 Hz" in rep["warning"]
    assert df["t_ns"][1] - df["t_ns"][0] == 10_000_000
    st = xsens.read(real_dir / "xsens" / "MT2022_ACC_GYRO_ROT_MAT_COMMA_00B42D4B.txt", {"rate_hz": 60.0})
    assert st.report["rate_source"] == "option" and "warning" not in st.report
    assert st.table["t_ns"][0] == round(51400 * 1e9 / 60)


def test_40hz_export_gaps(real_dir):
    path = real_dir / "xsens" / "MT_012005D6-000_sit_to_stand-000_00B421ED.txt"
    st = xsens.read(path)
    # independent count of the missing PacketCounter values
    counters = [int(ln.split("\t")[0]) for ln in path.read_text().splitlines()[6:]]
    missing = sorted(set(range(counters[0], counters[-1] + 1)) - set(counters))
    assert missing[:2] == [35169, 35176]
    rep = st.report
    assert rep["packets_missing"] == len(missing) == 68
    assert rep["missing_packets"] == missing[:20]
    assert rep["gaps"] == sum(1 for a, b in zip(counters, counters[1:]) if b - a > 1)
    assert rep["rate_hz"] == 40.0 and rep["rows"] == len(counters) == 1459
    df = st.table
    assert "acc_x" not in df.columns and df["mat_11"][0] == -0.099890     # orientation-only export
    assert df["t_ns"][1] - df["t_ns"][0] == 25_000_000
    assert df["t_ns"][3] - df["t_ns"][2] == 50_000_000                    # 35169 is missing
    assert df["t_ns"][0] == 35166 * 25_000_000


def _mt4(path, rows, columns="PacketCounter\tSampleTimeFine\tAcc_X\tAcc_Y\tAcc_Z", head=MT4_HEAD, sep="\t"):
    path.write_text(head + columns.replace("\t", sep) + "\n" + "".join(sep.join(r) + "\n" for r in rows))
    return path


def test_counter_wraps(tmp_path):
    """PacketCounter (uint16) and SampleTimeFine (uint32) wrap inside the file."""
    pc = [(65533 + k) % 65536 for k in range(6)]
    stf = [(2**32 - 250 + 100 * k) % 2**32 for k in range(6)]
    rows = [[f"{p:05d}", str(s), "0.1", "0.2", "9.81"] for p, s in zip(pc, stf)]
    st = xsens.read(_mt4(tmp_path / "w.txt", rows))
    df = st.table
    assert df["packet_counter"].to_list() == [65533 + k for k in range(6)]
    assert df["sample_time_fine"].to_list() == [2**32 - 250 + 100 * k for k in range(6)]
    assert np.all(np.diff(df["t_ns"].to_numpy()) == 10_000_000)        # 100 ticks of 100 us
    assert df["t_ns"][0] == (2**32 - 250) * 100_000
    rep = st.report
    assert rep["packet_counter_wraps"] == 1 and rep["sample_time_fine_wraps"] == 1
    assert rep["time_base"] == "SampleTimeFine" and rep["inferred_rate_hz"] == 100.0


@pytest.mark.parametrize("sep", ["\t", ",", ";", " "])
def test_delimiters_give_the_same_table(tmp_path, sep):
    rows = [[f"{100 + k:05d}", str(5000 + 100 * k), f"{0.01 * k:.6f}", "-0.500000", "9.810000"] for k in range(5)]
    ref = xsens.read(_mt4(tmp_path / "tab.txt", rows)).table
    dec = [[c.replace(".", ",") for c in r] for r in rows] if sep == ";" else rows    # European export
    df = xsens.read(_mt4(tmp_path / "x.txt", dec, sep=sep)).table
    assert df.equals(ref)


def test_empty_and_nan_fields_mean_not_exported(tmp_path):
    rows = [[f"{7 + k}", "", "0.1", "NaN", "9.8"] for k in range(4)]
    st = xsens.read(_mt4(tmp_path / "e.txt", rows))
    assert "acc_y" not in st.table.columns and st.report["columns_not_exported"] == ["SampleTimeFine", "Acc_Y"]


def test_duplicate_packet_dropped_and_counted(tmp_path):
    rows = [[str(10 + k), str(1000 + 100 * k), "0.1", "0.2", "9.8"] for k in range(5)]
    rows.insert(3, rows[2])
    st = xsens.read(_mt4(tmp_path / "d.txt", rows))
    assert st.report["duplicates_dropped"] == 1 and st.table["packet_counter"].to_list() == [10, 11, 12, 13, 14]
    rows[3] = [rows[2][0], rows[2][1], "0.5", "0.2", "9.8"]
    with pytest.raises(DataError) as exc:
        xsens.read(_mt4(tmp_path / "d2.txt", rows))
    assert exc.value.line == 9 and exc.value.column == "PacketCounter" and "repeats" in exc.value.message


def test_acc_in_g(tmp_path):
    rows = [[str(10 + k), str(1000 + 100 * k), "0.01", "-0.02", "1.0"] for k in range(5)]
    f = _mt4(tmp_path / "g.txt", rows)
    with pytest.raises(DataError) as exc:
        xsens.read(f)
    assert 'acc_unit = "g"' in exc.value.message and exc.value.column == "Acc_X"
    df = xsens.read(f, {"acc_unit": "g"}).table
    assert df["acc_z"][0] == pytest.approx(9.80665) and df["acc_x"][0] == pytest.approx(0.0980665)


def test_acc_in_mg_or_already_in_si(tmp_path):
    rows = [[str(10 + k), str(1000 + 100 * k), "1.0", "-2.0", "1000.0"] for k in range(5)]
    f = _mt4(tmp_path / "mg.txt", rows)
    with pytest.raises(DataError) as exc:
        xsens.read(f)
    assert 'acc_unit = "mg"' in exc.value.message and exc.value.line == 6
    assert xsens.read(f, {"acc_unit": "mg"}).table["acc_z"][0] == pytest.approx(9.80665)
    si = _mt4(tmp_path / "si.txt", [[str(10 + k), str(1000 + 100 * k), "0.1", "0.2", "9.8"] for k in range(5)])
    with pytest.raises(DataError) as exc:
        xsens.read(si, {"acc_unit": "g"})
    assert 'acc_unit = "m/s^2"' in exc.value.message


def test_rate_inferred_from_sample_time_fine(tmp_path):
    head = "// General information:\n//  MT Manager version: 2022.2.0\n// Device information:\n//  DeviceId: 0123ABCD\n"
    rows = [[str(10 + k), str(1000 + 25 * k), "0.1", "0.2", "9.8"] for k in range(6)]    # 400 Hz ticks
    st = xsens.read(_mt4(tmp_path / "r.txt", rows, head=head))
    assert st.report["rate_source"] == "SampleTimeFine" and st.report["rate_hz"] == 400.0
    assert st.report["device_id"] == "0123ABCD" and st.report["style"] == "mt2022"


def test_header_rate_disagreeing_with_sample_time_fine_is_reported(tmp_path):
    rows = [[str(10 + k), str(1000 + 50 * k), "0.1", "0.2", "9.8"] for k in range(6)]     # 200 Hz ticks
    st = xsens.read(_mt4(tmp_path / "r.txt", rows))
    assert st.report["rate_hz"] == 100.0 and st.report["inferred_rate_hz"] == 200.0
    assert "SampleTimeFine gives 200 Hz" in st.report["warning"]
    assert st.table["t_ns"][1] - st.table["t_ns"][0] == 5_000_000      # time still from the IMU clock


def test_no_time_base(tmp_path):
    f = tmp_path / "n.txt"
    f.write_text(MT4_HEAD + "Acc_X\tAcc_Y\tAcc_Z\n0.1\t0.2\t9.8\n")
    with pytest.raises(DataError) as exc:
        xsens.read(f)
    assert exc.value.line == 5 and "PacketCounter" in exc.value.message


def test_mapping_of_export_columns():
    assert xsens.column_name("Mat[2][3]") == "mat_23"
    assert xsens.column_name("FreeAcc_Z") == "free_acc_z"
    assert xsens.column_name("Quat_q0") == "quat_w" and xsens.column_name("Yaw") == "euler_yaw"
    assert xsens.column_name("UTC_Nano") is None


def test_euler_degrees_to_rad(tmp_path):
    rows = [[str(10 + k), "90.0", "-45.0", "180.0"] for k in range(3)]
    df = xsens.read(_mt4(tmp_path / "e.txt", rows, columns="PacketCounter\tRoll\tPitch\tYaw")).table
    assert df.select("euler_roll", "euler_pitch", "euler_yaw").row(0) == pytest.approx((np.pi / 2, -np.pi / 4, np.pi))
    assert df.schema["euler_roll"] == pl.Float64
