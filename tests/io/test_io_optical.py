"""Optical DAQ reader: distance -> velocity by central differences, its noise, gaps, units."""

from __future__ import annotations

import numpy as np
import pytest

from fusionctl.errors import ConfigError, DataError
from fusionctl.io import optical

HEAD = ("# device: 2 x SICK Speetec 1D on a DAQ\n# rate_hz: 490\n# time_s: DAQ clock [s]\n"
        "time_s,distance1_um,distance2_um\n")


def _write(path, t, d1_um, d2_um, head=HEAD):
    path.write_text(head + "".join(f"{a:.6f},{int(b)},{int(c)}\n" for a, b, c in zip(t, d1_um, d2_um)))
    return path


def test_velocity_of_a_sine_matches_its_derivative_within_quantisation_noise(tmp_path):
    """d = A sin(2 pi f t) in integer um at 490 Hz: the central difference's error is the
    quantisation noise sigma_v = (q / sqrt(12)) / (sqrt(2) dt) (the truncation error
    A w^3 dt^2 / 6 = 1.7e-6 m/s is far below it)."""
    fs, A, f = 490.0, 0.01, 1.0
    t = 1000.0 + np.arange(4900) / fs
    w = 2 * np.pi * f
    d = A * np.sin(w * (t - 1000.0))
    d_um = np.round(d * 1e6)
    st = optical.read(_write(tmp_path / "o.csv", t, d_um, -d_um))
    df = st.table
    assert df["distance_1"].to_numpy() == pytest.approx(d_um * 1e-6, abs=1e-12)
    v = df["velocity_1"].to_numpy()
    err = v[1:-1] - A * w * np.cos(w * (t[1:-1] - 1000.0))
    sigma = (1e-6 / np.sqrt(12)) / (np.sqrt(2) / fs)
    assert sigma == pytest.approx(1.0e-4, rel=0.01)
    assert 0.8 * sigma < np.std(err) < 1.2 * sigma
    assert abs(np.mean(err)) < 0.1 * sigma
    assert df["velocity_2"].to_numpy() == pytest.approx(-v)
    assert st.report["rate_hz"] == pytest.approx(490.0, rel=1e-4)
    assert st.report["distance_units"] == ["um", "um"] and st.report["gaps"] == 0


def test_uneven_spacing_is_exact_for_a_parabola(tmp_path):
    """The three-point formula for unequal spacing differentiates a parabola exactly."""
    rng = np.random.default_rng(1)
    t = 5.0 + np.cumsum(rng.uniform(0.0015, 0.0025, 200))
    t = np.round(t, 6)
    a, b = 0.3, 0.05                      # d = a (t-5)^2 + b (t-5) [m]; written in um
    d = a * (t - 5.0) ** 2 + b * (t - 5.0)
    f = tmp_path / "p.csv"
    f.write_text("time_s,distance1_m,distance2_m\n"
                 + "".join(f"{x:.6f},{float(y)!r},{float(y)!r}\n" for x, y in zip(t, d)))
    v = optical.read(f).table["velocity_1"].to_numpy()
    assert v[1:-1] == pytest.approx(2 * a * (t[1:-1] - 5.0) + b, abs=1e-9)


def test_no_difference_spans_a_gap(tmp_path):
    t = 1.0 + np.arange(40) / 490.0
    keep = np.ones(40, bool)
    keep[10:20] = False                   # a 10-sample hole
    keep[30] = keep[32] = False           # sample 31 is alone between two gaps
    d_um = 1000.0 * np.arange(40)         # 1 mm per sample: 0.49 m/s
    st = optical.read(_write(tmp_path / "g.csv", t[keep], d_um[keep], d_um[keep]))
    v = st.table["velocity_1"].to_list()
    assert st.report["gaps"] == 3
    assert all(x == pytest.approx(0.49, rel=1e-3) for x in v if x is not None)   # stamps rounded to 1 us
    assert v.count(None) == 1 and st.report["velocity_null"] == 1
    assert v[np.flatnonzero(keep).tolist().index(31)] is None


def test_units_and_columns_from_options(tmp_path):
    f = tmp_path / "o.csv"
    f.write_text("t;a;b\n0.0;0.0;0.0\n0.5;1.0;2.0\n1.0;2.0;4.0\n")
    with pytest.raises(DataError) as exc:
        optical.read(f)
    assert exc.value.line == 1 and "distance columns" in exc.value.message
    st = optical.read(f, {"distance_columns": ["a", "b"], "distance_unit": "mm"})
    assert st.table["velocity_2"].to_list() == pytest.approx([4e-3, 4e-3, 4e-3])
    assert st.table["t_ns"].to_list() == [0, 500_000_000, 1_000_000_000]
    with pytest.raises(ConfigError):
        optical.read(f, {"distance_unit": "furlong"})


def test_time_in_ms_under_a_seconds_header(tmp_path):
    t_ms = 1000.0 * np.arange(50) / 490.0
    f = _write(tmp_path / "o.csv", t_ms, np.arange(50), np.arange(50))
    with pytest.raises(DataError) as exc:
        optical.read(f)
    assert exc.value.column == "time_s" and "0.49 Hz" in exc.value.message
    assert optical.read(f, {"time_unit": "ms"}).table["velocity_1"][5] == pytest.approx(1e-6 * 490, rel=1e-3)


def test_detected_from_content(tmp_path):
    f = _write(tmp_path / "o.csv", [0.0, 0.002, 0.004], [0, 1, 2], [0, 1, 2])
    assert optical.looks_like(f.read_text())
    assert not optical.looks_like("Time [s];X [mm];Y [mm];Z [mm]\n")


def test_fractional_micrometres_mean_another_unit(tmp_path):
    f = tmp_path / "o.csv"
    f.write_text(HEAD + "".join(f"{k / 490:.6f},{0.011 * k:.3f},0\n" for k in range(20)))
    with pytest.raises(DataError) as exc:
        optical.read(f)
    assert exc.value.column == "distance1_um" and exc.value.line == 6 and "distance_unit" in exc.value.message
    st = optical.read(f, {"distance_unit": "mm"})        # said explicitly: trusted
    assert st.table["distance_1"][10] == pytest.approx(0.11e-3)
