"""Laser tracker reader: the timed export (simulator preset), point exports, units, dropouts."""

from __future__ import annotations

import numpy as np
import pytest

from fusionctl.errors import ConfigError, DataError
from fusionctl.io import tracker

HEAD = ("# device: Hexagon AT930 laser tracker\n# rate_hz: 490\n"
        "# frame: tracker; point: SMR centre; units: s, mm; empty X/Y/Z = beam lost\n"
        "Time [s];X [mm];Y [mm];Z [mm]\n")


def _timed(path, rows, head=HEAD):
    path.write_text(head + "".join(";".join(r) + "\n" for r in rows))
    return path


def test_timed_export_mm_to_m_with_dropouts(tmp_path):
    rows = [[f"{184482.734772 + k / 490:.6f}", f"{2220.6005 + 0.1 * k:.4f}", "2514.9661", "506.0325"]
            for k in range(10)]
    for k in (4, 5, 8):
        rows[k][1:] = ["", "", ""]                   # beam lost
    st = tracker.read(_timed(tmp_path / "t.csv", rows))
    df = st.table
    assert df.columns == ["t_ns", "x", "y", "z"] and df.height == 10
    assert df["t_ns"][0] == 184482734772000
    assert df["x"][0] == pytest.approx(2.2206005, abs=1e-12) and df["z"][3] == pytest.approx(0.5060325)
    assert df["x"][1] - df["x"][0] == pytest.approx(1e-4)
    assert [df["x"][k] for k in (4, 5, 8)] == [None] * 3 and df["y"].null_count() == 3
    rep = st.report
    assert rep["dropouts"] == 3 and rep["dropout_runs"] == 2
    assert rep["unit"] == "mm" and rep["unit_source"] == "header" and rep["preset"] == "timed"
    assert rep["rate_hz"] == pytest.approx(490.0, rel=1e-3)


def test_metres_file(tmp_path):
    rows = [[f"{k * 0.01:.6f}", "2.2206", "-2.5149", "0.5060"] for k in range(4)]
    df = tracker.read(_timed(tmp_path / "m.csv", rows, head="Time [s];X [m];Y [m];Z [m]\n")).table
    assert df["y"].to_list() == [-2.5149] * 4


def test_mm_declared_as_m_is_caught(tmp_path):
    rows = [[f"{k * 0.01:.6f}", "12.5", "-3000.2", "500.0"] for k in range(4)]
    f = _timed(tmp_path / "bad.csv", rows, head="# note\nt,x,y,z\n".replace(",", ";"))
    with pytest.raises(DataError) as exc:
        tracker.read(f, {"unit": "m"})
    assert exc.value.line == 3 and exc.value.column == "y" and 'unit = "mm"' in exc.value.message
    assert tracker.read(f, {"unit": "mm"}).table["y"][0] == pytest.approx(-3.0002)


def test_m_declared_as_mm_is_caught(tmp_path):
    rows = [[f"{k * 0.002:.6f}", f"{2.2206 + 1e-4 * k:.7f}", "2.5149661", "0.5060325"] for k in range(5)]
    f = _timed(tmp_path / "t.csv", rows)
    with pytest.raises(DataError) as exc:
        tracker.read(f)
    assert exc.value.column == "X [mm]" and 'unit = "m"' in exc.value.message and "3.39 mm" in exc.value.message
    f2 = _timed(tmp_path / "t2.csv", rows, head="Time [s];X;Y;Z\n")
    assert tracker.read(f2, {"unit": "m"}).table["x"][0] == pytest.approx(2.2206)
    # a frame centred on the reflector is allowed when asked for
    assert tracker.read(f, {"min_distance_m": 0.0}).table.height == 5


def test_time_in_ms_under_a_seconds_header(tmp_path):
    rows = [[f"{1000.0 * k / 490:.3f}", "2000", "2500", "500"] for k in range(20)]     # ms written as s
    f = _timed(tmp_path / "t.csv", rows)
    with pytest.raises(DataError) as exc:
        tracker.read(f)
    assert exc.value.column == "Time [s]" and "0.49 Hz" in exc.value.message and "time_unit" in exc.value.message
    assert tracker.read(f, {"time_unit": "ms"}).report["rate_hz"] == pytest.approx(490, rel=1e-3)


def test_option_unit_disagreeing_with_header(tmp_path):
    f = _timed(tmp_path / "t.csv", [["0.0", "1000.0", "2000.0", "3000.0"]])
    with pytest.raises(ConfigError) as exc:
        tracker.read(f, {"unit": "m"})
    assert "declares mm" in exc.value.message


def test_point_export_without_header(tmp_path):
    f = tmp_path / "points.txt"
    f.write_text("P1  1000.0  2000.0  300.0\nP2  1000.5  2000.0  300.0\nP3  1001.0  2000.0  300.0\n")
    with pytest.raises(ConfigError) as exc:
        tracker.read(f, format="tracker-points")
    assert exc.value.key == "devices.tracker.options.rate_hz"
    st = tracker.read(f, {"rate_hz": 10.0}, format="tracker-points")
    df = st.table
    assert df["point_id"].to_list() == ["P1", "P2", "P3"]
    assert df["t_ns"].to_list() == [0, 100_000_000, 200_000_000]
    assert df["x"].to_list() == pytest.approx([1.0, 1.0005, 1.001])
    assert st.report["preset"] == "points" and st.report["unit_source"] == "default"


def test_point_export_with_header_and_columns_by_name(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("name,stamp_ms,east,north,up\na,0,1,2,3\nb,20,1,2,4\n")
    st = tracker.read(f, {"time_column": "stamp_ms", "time_unit": "ms", "x_column": "east", "y_column": "north",
                          "z_column": "up", "id_column": "name", "unit": "m"}, format="tracker-points")
    df = st.table
    assert df["t_ns"].to_list() == [0, 20_000_000] and df["z"].to_list() == [3.0, 4.0]
    assert df["point_id"].to_list() == ["a", "b"]


def test_detection():
    assert tracker.looks_like(HEAD) == "tracker-csv"
    assert tracker.looks_like("# x\nid x y z\n1 2 3 4\n") == "tracker-points"
    assert tracker.looks_like("P1 1000.0 2000.0 300.0\n") == "tracker-points"
    assert tracker.looks_like("time_s,distance1_um,distance2_um\n") is None


def test_dropout_rows_keep_their_time(tmp_path):
    rows = [[f"{k * 0.002:.6f}", "", "", ""] if k % 2 else [f"{k * 0.002:.6f}", "2000", "2500", "500"]
            for k in range(6)]
    df = tracker.read(_timed(tmp_path / "d.csv", rows)).table
    assert np.diff(df["t_ns"].to_numpy()).tolist() == [2_000_000] * 5
    assert df["x"].null_count() == 3


def test_a_time_beyond_int64_nanoseconds_names_its_line(tmp_path):
    rows = [[f"{k / 490:.6f}", "2000", "2500", "500"] for k in range(6)]
    rows[3][0] = "1e300"                                 # a corrupted time stamp
    with pytest.raises(DataError) as exc:
        tracker.read(_timed(tmp_path / "t.csv", rows))
    assert exc.value.line == 4 + 4 and exc.value.column == "Time [s]" and "out of range" in exc.value.message


@pytest.mark.parametrize("rate", [0.0, -490.0, float("nan"), 1e12])
def test_an_impossible_rate_for_a_point_export_is_a_config_error(tmp_path, rate):
    f = tmp_path / "points.txt"
    f.write_text("P1  1000.0  2000.0  300.0\nP2  1000.5  2000.0  300.0\n")
    with pytest.raises(ConfigError) as exc:
        tracker.read(f, {"rate_hz": rate}, format="tracker-points")
    assert exc.value.key == "devices.tracker.options.rate_hz"


@pytest.mark.parametrize("header, scale, t_scale", [
    ("time_s,x_mm,y_mm,z_mm", 1.0, 1.0),
    ("time_ms,x_m,y_m,z_m", 1e-3, 1e3),
    ("t_us,X_mm,Y_mm,Z_mm", 1.0, 1e6),
    ("time_ns,x_um,y_um,z_um", 1e3, 1e9),
])
def test_unit_suffixes_in_the_header(tmp_path, header, scale, t_scale):
    """Suffixes _mm/_m/_um and _s/_ms/_us/_ns are units: no option is needed (four were)."""
    rows = [[f"{(10 + k / 490) * t_scale:.6f}", f"{(2220.6 + k) * scale:.6f}", f"{2514.9 * scale:.6f}",
             f"{506.0 * scale:.6f}"] for k in range(10)]
    f = tmp_path / "t.csv"
    f.write_text(header + "\n" + "".join(",".join(r) + "\n" for r in rows))
    st = tracker.read(f)
    df = st.table
    assert df["x"][0] == pytest.approx(2.2206, abs=1e-9) and df["z"][9] == pytest.approx(0.506, abs=1e-9)
    assert df["t_ns"][1] - df["t_ns"][0] == pytest.approx(1e9 / 490, abs=1e3)     # printed to 1 us
    assert st.report["unit_source"] == "header" and st.report["time_column"] == header.split(",")[0]
