"""Format detection from file content."""

from __future__ import annotations

import pytest

from fusionctl.errors import ConfigError, DataError
from fusionctl.io import detect


def test_real_files(real_dir):
    assert detect.detect(real_dir / "rtde" / "ur10_ursim_125hz_official_client.csv") == "rtde"
    for f in (real_dir / "xsens").iterdir():
        assert detect.detect(f) == "xsens", f.name


@pytest.mark.parametrize("content, fmt", [
    ("timestamp,actual_q_0,actual_q_1\n1,2,3\n", "rtde"),                        # ur_rtde dialect
    ("PacketCounter\tAcc_X\tAcc_Y\tAcc_Z\n1\t0\t0\t9.8\n", "xsens"),              # no // header
    ("# daq\ntime_s,distance1_um,distance2_um\n0,0,0\n", "optical-daq"),
    ("# tracker\nTime [s];X [mm];Y [mm];Z [mm]\n0;1;2;3\n", "tracker-csv"),
    ("P1 1.0 2.0 3.0\n", "tracker-points"),
    ("time_s,x_mm,y_mm,z_mm\n0,1,2,3\n", "tracker-csv"),                          # unit suffixes
    ("t_ms;X_m;Y_m;Z_m\n0;1;2;3\n", "tracker-csv"),
])
def test_text_formats(tmp_path, content, fmt):
    f = tmp_path / "f.txt"
    f.write_text(content)
    assert detect.detect(f) == fmt


def test_unknown_text_names_the_formats(tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("hello robot\n")
    with pytest.raises(DataError) as exc:
        detect.detect(f)
    assert exc.value.line == 1 and "rtde, xsens, optical-daq" in exc.value.message


def test_binary_and_empty(tmp_path):
    f = tmp_path / "b.bin"
    f.write_bytes(b"\x00\x01\x02")
    with pytest.raises(DataError, match="not a text file"):
        detect.detect(f)
    (tmp_path / "e.csv").write_bytes(b"")
    with pytest.raises(DataError, match="file is empty"):
        detect.detect(tmp_path / "e.csv")


def test_format_kind_mismatch_and_unknown_format(real_dir):
    f = real_dir / "rtde" / "ur10_ursim_125hz_official_client.csv"
    with pytest.raises(DataError, match="holds robot data, not 'imu'"):
        detect.read(f, "imu", "rtde")
    with pytest.raises(ConfigError, match="Did you mean 'xsens'"):
        detect.get("xsense")
