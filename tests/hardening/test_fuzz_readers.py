"""Property-based fuzzing of every reader in fusionctl/io and of the format detection.

Seeds are small valid files of each format (the clean files of tests/bad_inputs/readers/,
the first lines of the real vendor files of tests/fixtures/real/, a ur_rtde log, a tracker
point export, a ROS 2 MCAP bag). Each example damages one seed (tests/support/fuzz.py: cut,
flipped bytes, delimiters, line ends, NaN cells, scaled numbers, ...) and reads it with its
own reader, with another reader, and through ``detect``. The contract: a stream that writes
and reads back, or a FusionError; never another exception, never a hang, and after an
error no output file and no temporary file.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from tests.support import TESTS

import numpy as np
import polars as pl
import pytest
from tests.support.fuzz import damaged, fuzz_settings, only_fusion_errors
from hypothesis import example, given
from hypothesis import strategies as st

from fusionctl.io import detect

pytestmark = pytest.mark.slow          # hypothesis fuzzing: the full suite's job

HERE = TESTS
CORPUS = HERE / "bad_inputs" / "readers"
REAL = HERE / "fixtures" / "real"


def _head(path: Path, lines: int) -> bytes:
    """The first ``lines`` lines, each with its own line end (RTDE's is \\r\\r\\n)."""
    return b"".join(line + b"\n" for line in path.read_bytes().split(b"\n")[:lines])


def _ur_rtde() -> bytes:
    names = ["timestamp"] + [f"actual_q_{i}" for i in range(6)] + [f"actual_TCP_pose_{i}" for i in range(6)]
    rows = [",".join([f"{1.002 * k:.6f}"] + [f"{-1.5 + 0.001 * k + i:.6f}" for i in range(6)]
                     + [f"{0.1 * i:.6f}" for i in range(6)]) for k in range(15)]
    return ("\n".join([",".join(names)] + rows) + "\n").encode()


def _points() -> bytes:
    return "".join(f"P{k} {2220.6 + 0.3 * k:.4f} {2514.9661:.4f} {506.0325:.4f}\n" for k in range(15)).encode()


def _bag() -> bytes:
    from tests.support.bags import write_bag

    with tempfile.TemporaryDirectory(prefix="fuzz-bag-") as folder:
        return next(write_bag(Path(folder) / "bag", n=8).glob("*.mcap")).read_bytes()


# seed name -> (bytes, kind, format, options)
SEEDS: dict[str, tuple[bytes, str, str, dict]] = {
    "rtde_ok.csv": ((CORPUS / "rtde_ok.csv").read_bytes(), "robot", "rtde", {}),
    "ur_rtde.csv": (_ur_rtde(), "robot", "rtde", {}),
    "ur10_official.csv": (_head(REAL / "rtde" / "ur10_ursim_125hz_official_client.csv", 25), "robot", "rtde", {}),
    "xsens_ok.txt": ((CORPUS / "xsens_ok.txt").read_bytes(), "imu", "xsens", {}),
    "MT46.txt": (_head(REAL / "xsens" / "MT46_01-000_00B42D4D.txt", 30), "imu", "xsens", {}),
    "MT2022.txt": (_head(REAL / "xsens" / "MT2022_ACC_GYRO_ROT_MAT_COMMA_00B42D4B.txt", 30), "imu", "xsens", {}),
    "MT_sit.txt": (_head(REAL / "xsens" / "MT_012005D6-000_sit_to_stand-000_00B421ED.txt", 30), "imu", "xsens", {}),
    "optical_ok.csv": ((CORPUS / "optical_ok.csv").read_bytes(), "optical", "optical-daq", {}),
    "tracker_ok.csv": ((CORPUS / "tracker_ok.csv").read_bytes(), "tracker", "tracker-csv", {}),
    "points.txt": (_points(), "tracker", "tracker-points", {"rate_hz": 490.0}),
}
BAG = _bag()
KINDS = {f.name: f.kinds for f in detect.formats().ordered()}

# Inputs fuzzing found (kept as explicit examples, so they run every time):
# a lost leading digit of SampleTimeFine left a gap of 10^9 ticks that the reader listed
# tick by tick (minutes; now at most 20 a gap) ...
STF_DIGIT_LOST = SEEDS["xsens_ok.txt"][0].replace(b"39267\t1844830168", b"39267\t0844830168")
# ... an RTDE log without its header, read as a DAQ log: repeated "header" names crashed polars
RTDE_NO_HEADER = b"\r\n" + SEEDS["rtde_ok.csv"][0].split(b"\n", 1)[1]


def _read(data: bytes, name: str, kind: str, fmt: str, options: dict):
    """Read ``data`` as ``fmt`` and write the stream; check the write left nothing on failure."""
    with tempfile.TemporaryDirectory(prefix="fuzz-") as folder:
        return _read_in(Path(folder), data, name, kind, fmt, options)


def _read_in(folder: Path, data: bytes, name: str, kind: str, fmt: str, options: dict):
    path = folder / name
    path.write_bytes(data)
    out = folder / "out" / f"{kind}.parquet"

    def go():
        st_ = detect.read(path, kind, fmt, options)
        st_.write(out, {})
        return pl.read_parquet(out)

    df = only_fusion_errors(go)
    leftovers = [p.name for p in out.parent.glob(".tmp-*")] if out.parent.exists() else []
    assert leftovers == [], f"temporary files left: {leftovers}"
    if df is None:
        assert not out.exists(), "a failed read left its output file"
    else:
        assert "t_ns" in df.columns and df["t_ns"].null_count() == 0
        t = df["t_ns"].to_numpy()
        assert np.all(np.diff(t) > 0), "a stream that was written has time going forward"
    return df


def test_every_seed_reads():
    for name, (data, kind, fmt, opts) in SEEDS.items():
        df = _read(data, name, kind, fmt, opts)
        assert df is not None and df.height >= 5, name
    assert _read(BAG, "bag.mcap", "robot", "rosbag", {}).height == 8


@fuzz_settings(400)
@given(damaged({k: v[0] for k, v in SEEDS.items()}))
def test_each_reader_on_its_damaged_files(case):
    name, data = case
    _, kind, fmt, opts = SEEDS[name]
    _read(data, name, kind, fmt, opts)


@fuzz_settings(150)
@given(damaged({k: v[0] for k, v in SEEDS.items()}), st.sampled_from(sorted(KINDS)))
@example(("rtde_ok.csv", RTDE_NO_HEADER), "optical-daq")
@example(("xsens_ok.txt", STF_DIGIT_LOST), "xsens")
def test_any_reader_on_any_damaged_file(case, fmt):
    name, data = case
    kind = KINDS[fmt][0]
    _read(data, name, kind, fmt, {"rate_hz": 490.0} if fmt == "tracker-points" else {})


@fuzz_settings(200)
@given(damaged({k: v[0] for k, v in SEEDS.items()}) | st.binary(max_size=300).map(lambda b: ("blob", b)))
@example(("xsens_ok.txt", STF_DIGIT_LOST))
def test_detection_on_damaged_files(case):
    name, data = case
    with tempfile.TemporaryDirectory(prefix="fuzz-") as folder:
        path = Path(folder) / name
        path.write_bytes(data)
        fmt = only_fusion_errors(lambda: detect.detect(path))
        if fmt is not None:
            assert fmt in KINDS
            kinds = only_fusion_errors(lambda: detect.kinds_of(path, fmt))
            if kinds:
                _read(data, name, kinds[0], fmt, {"rate_hz": 490.0} if fmt == "tracker-points" else {})


@fuzz_settings(120)
@given(damaged({"bag.mcap": BAG}), st.sampled_from(["robot", "imu"]))
def test_rosbag_reader_on_damaged_bags(case, kind):
    _read(case[1], "bag.mcap", kind, "rosbag", {})


@fuzz_settings(100)
@given(st.sampled_from(sorted(SEEDS)), st.dictionaries(
    st.sampled_from(["rate_hz", "unit", "delimiter", "time_column", "x_column", "gap_factor", "acc_unit",
                     "distance_columns", "time_unit", "preset", "topic", "bogus"]),
    st.one_of(st.none(), st.floats(allow_nan=True), st.integers(-5, 5), st.text(max_size=6),
              st.sampled_from(["mm", "m", "g", ";", ",", "Time [s]", "s", "ms", "points"]),
              st.lists(st.text(max_size=4), max_size=3)), max_size=3))
@example("points.txt", {"delimiter": "mm"})          # polars refused a 2-byte separator with a ValueError
def test_reader_options_never_crash(name, options):
    """run.toml's [devices.<name>.options] reach the reader as given: wrong ones are a ConfigError."""
    data, kind, fmt, _ = SEEDS[name]
    _read(data, name, kind, fmt, {k: v for k, v in options.items() if v is not None})
