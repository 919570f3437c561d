"""Reader inputs a lab produces when something went wrong, beyond tests/bad_inputs/cases.toml.

Three groups:

- tests/bad_inputs/readers/cases.toml: small files wrong in one way (make_corpus.py there).
  An error case must exit 1 (or 2 for a config gap) with one error line, leave the run
  directory exactly as it was, and name the file, line, column and cause. A harmless oddity
  (mixed line endings, another delimiter) must give exactly the table of the clean file.
- Units off by 1000 and other scale errors, made from the golden campaign's triangle (they
  only show against real motion): the stream must never be aligned as if it were right.
- ROS 2 bags that are cut, garbage, lack the topic or have it twice.
"""

from __future__ import annotations

import math
import shutil
import tomllib
from pathlib import Path

from tests.support import TESTS

import numpy as np
import polars as pl
import pytest
from tests.support.bags import Ros1Scenario, write_bag, write_ros1_bag
from tests.support.golden import SCORED_RUN
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.errors import DataError
from fusionctl.io import detect, rosbag

HERE = TESTS
CORPUS = HERE / "bad_inputs" / "readers"
CASES = tomllib.loads((CORPUS / "cases.toml").read_text())["case"]
ROBOT_OK = CORPUS / "rtde_ok.csv"
DEFAULT_FORMAT = {"robot": "rtde", "imu": "xsens", "optical": "optical-daq", "tracker": "tracker-csv"}


def listing(run: Path) -> list[str]:
    return sorted(str(p.relative_to(run)) for p in run.rglob("*"))


def run_dir(tmp_path: Path, file: Path, device: str, fmt: str) -> Path:
    """A run with ``file`` as ``device``'s raw file (and, for the other devices, a clean robot log)."""
    run = tmp_path / "run"
    (run / "raw").mkdir(parents=True)
    shutil.copy(file, run / "raw" / file.name)
    doc = 'path = "bad-input"\nrobot = "ur5e"\n'
    if device != "robot":
        shutil.copy(ROBOT_OK, run / "raw" / "rtde.csv")
        doc += '[devices.robot]\nfile = "raw/rtde.csv"\nformat = "rtde"\n'
    doc += f'[devices.{device}]\nfile = "raw/{file.name}"\nformat = "{fmt}"\n'
    (run / "run.toml").write_text(doc)
    return run


def ingest(run: Path):
    return CliRunner().invoke(cli, ["ingest", str(run)])


def clean_failure(res, code: int = 1) -> str:
    """The one-line error of a failed command, checked: exit code, no traceback, no other exception."""
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert res.exit_code == code, res.output
    err = res.stderr
    assert err.count("error:") == 1 and "Traceback" not in err, err
    return err


def _id(c: dict) -> str:
    return c["file"]


ERRORS = [c for c in CASES if c.get("expect", "error") == "error"]
SAME = [c for c in CASES if c.get("expect") == "same"]
OK = [c for c in CASES if c.get("expect") == "ok"]


@pytest.fixture(scope="module")
def failures(tmp_path_factory) -> dict[str, tuple[object, list[str], list[str], Path]]:
    """Each error case ingested once: (result, listing before, listing after, run dir)."""
    out = {}
    for case in ERRORS:
        run = run_dir(tmp_path_factory.mktemp("case"), CORPUS / case["file"], case["device"],
                      case.get("format", DEFAULT_FORMAT[case["device"]]))
        before = listing(run)
        res = ingest(run)
        out[case["file"]] = (res, before, listing(run), run)
    return out


@pytest.mark.parametrize("case", ERRORS, ids=_id)
def test_error_case_fails_cleanly_and_writes_nothing(case, failures):
    res, before, after, _ = failures[case["file"]]
    err = clean_failure(res, case.get("exit", 1))
    assert len(err.strip().splitlines()) == 1, err
    assert after == before                     # no streams/, aligned/, timing.json, no .tmp-* leftovers


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.xfail(reason=c["xfail_message"], strict=True))
                                  if "xfail_message" in c else c for c in ERRORS], ids=_id)
def test_error_case_names_file_line_column_and_cause(case, failures):
    res, _, _, run = failures[case["file"]]
    err = res.stderr
    assert f"{run}/raw/{case['file']}" in err, err
    if "line" in case:
        assert f"line {case['line']}," in err or f"line {case['line']}:" in err, err
    if "column" in case:
        assert f"column '{case['column']}'" in err, err
    if "key" in case:
        assert f"key '{case['key']}'" in err, err
    assert case["message"] in err, err


def read_frame(path: Path, kind: str, fmt: str, tmp: Path) -> pl.DataFrame:
    """The stream a reader makes of ``path``, through its Parquet file (RTDE streams on write)."""
    st = detect.read(path, kind, fmt)
    out = tmp / f"{path.stem}.parquet"
    st.write(out, {})
    return pl.read_parquet(out)


@pytest.mark.parametrize("case", SAME, ids=_id)
def test_harmless_oddity_gives_the_clean_table(case, tmp_path):
    fmt = case.get("format", DEFAULT_FORMAT[case["device"]])
    got = read_frame(CORPUS / case["file"], case["device"], fmt, tmp_path)
    want = read_frame(CORPUS / case["same_as"], case["device"], fmt, tmp_path)
    assert got.height == 20 and got.equals(want)


@pytest.mark.parametrize("case", OK, ids=_id)
def test_recoverable_case(case, tmp_path):
    st = detect.read(CORPUS / case["file"], case["device"], case.get("format", DEFAULT_FORMAT[case["device"]]))
    df = read_frame(CORPUS / case["file"], case["device"], DEFAULT_FORMAT[case["device"]], tmp_path)
    if case["check"] == "wraps":
        # 65530..65535 then 0..13; SampleTimeFine 2^32 - 500 then wrapping after 5 samples
        assert st.report["packet_counter_wraps"] == 1 and st.report["sample_time_fine_wraps"] == 1
        assert df["packet_counter"].to_list() == list(range(65530, 65550))
        assert np.all(np.diff(df["t_ns"].to_numpy()) == 10_000_000)        # 100 ticks of 100 us
        assert df["sample_time_fine"].to_list() == [(1 << 32) - 500 + 100 * k for k in range(20)]
    elif case["check"] == "partial-nan-is-dropout":
        assert st.report["dropouts"] == 3 and st.report["dropout_runs"] == 1
        lost = df["x"].is_null() & df["y"].is_null() & df["z"].is_null()
        assert lost.to_list() == [4 <= k <= 6 for k in range(20)]
        assert df["x"][0] == pytest.approx(2.2206005, abs=1e-12)              # mm -> m elsewhere
    elif case["check"] == "reset":
        # PacketCounter 39267..39276, then 0..9 (the device restarted) while SampleTimeFine runs on
        assert st.report["packet_counter_resets"] == 1 and st.report["packet_counter_reset_lines"] == [16]
        assert st.report["packets_missing"] == 0 and st.report["packet_counter_wraps"] == 0
        assert df["packet_counter"].to_list() == list(range(39267, 39287))
        assert np.all(np.diff(df["t_ns"].to_numpy()) == 10_000_000)
    else:
        raise AssertionError(f"unknown check {case['check']!r}")


def test_every_corpus_file_has_a_case():
    used = {c["file"] for c in CASES} | {c["same_as"] for c in SAME}
    files = {p.name for p in CORPUS.iterdir() if p.suffix in (".csv", ".txt")}
    assert files == used


# --------------------------------------------------------------------------- scale errors

def _rows(text: str, sep: str, fn) -> str:
    """Apply ``fn`` to the cells of every data row (after comment lines and the header line)."""
    out, header_seen = [], False
    for line in text.split("\n"):
        body = line.rstrip("\r")
        if not body or body.startswith(("#", "//")) or not header_seen:
            header_seen = header_seen or bool(body and not body.startswith(("#", "//")))
            out.append(line)
            continue
        out.append(sep.join(fn(body.split(sep))) + line[len(body):])
    return "\n".join(out)


def _scale(cells, idx, factor, digits):
    return [f"{float(c) * factor:.{digits}f}" if i in idx and c else c for i, c in enumerate(cells)]


# name: (raw file, delimiter, cell transformation, stream, column the message must name)
SCALE_CASES = {
    "optical distances in mm under a um header": (
        "optical.csv", ",", lambda c: _scale(c, {1, 2}, 1e-3, 3), "optical", "distance1_um"),
    "optical DAQ time in ms under a s header": (
        "optical.csv", ",", lambda c: _scale(c, {0}, 1e3, 3), "optical", "time_s"),
    "tracker coordinates in m under mm headers": (
        "tracker.csv", ";", lambda c: _scale(c, {1, 2, 3}, 1e-3, 7), "tracker", "X [mm]"),
    "tracker time in ms under a s header": (
        "tracker.csv", ";", lambda c: _scale(c, {0}, 1e3, 3), "tracker", "Time [s]"),
    "Xsens acceleration in mg read as m/s^2": (
        "MT_03302D4D-000.txt", "\t", lambda c: _scale(c, {2, 3, 4}, 1e3 / 9.80665, 3), "imu", "Acc_X"),
}
@pytest.fixture(scope="module")
def scaled(golden_campaign, tmp_path_factory) -> dict[str, tuple[object, Path]]:
    out = {}
    src = golden_campaign / SCORED_RUN
    for name, (file, sep, fn, _, _) in SCALE_CASES.items():
        run = tmp_path_factory.mktemp("scale") / "run"
        (run / "raw").mkdir(parents=True)
        shutil.copy2(src / "run.toml", run / "run.toml")
        for f in (src / "raw").iterdir():
            shutil.copy2(f, run / "raw" / f.name)
        p = run / "raw" / file
        p.write_bytes(_rows(p.read_bytes().decode(), sep, fn).encode())
        out[name] = (ingest(run), run)
    return out


def test_scale_transformations_change_only_the_numbers(golden_campaign):
    """The mutation keeps the layout: same lines, same header, other numbers."""
    src = golden_campaign / SCORED_RUN / "raw"
    for file, sep, fn, _, _ in SCALE_CASES.values():
        text = (src / file).read_bytes().decode()
        new = _rows(text, sep, fn)
        assert new.count("\n") == text.count("\n") and new != text
        assert [ln for ln in new.split("\n") if ln.startswith(("#", "//"))] == \
            [ln for ln in text.split("\n") if ln.startswith(("#", "//"))]


@pytest.mark.parametrize("name", SCALE_CASES)
def test_scale_error_is_never_aligned_as_if_right(name, scaled):
    """Either a clean error naming the file, or the stream kept out of aligned/ with a warning
    (the weaker guarantee, which held before the readers checked the scale)."""
    res, run = scaled[name]
    file, _, _, stream, _ = SCALE_CASES[name]
    if res.exit_code != 0:
        err = clean_failure(res)
        assert f"raw/{file}" in err
        assert not (run / "aligned").exists()
        return
    assert not (run / "aligned" / f"{stream}.parquet").exists(), f"{stream} was aligned"
    assert f"{stream}: clock offset not estimated" in res.stderr


@pytest.mark.parametrize("name", SCALE_CASES)
def test_scale_error_is_an_error_naming_file_and_column(name, scaled):
    res, run = scaled[name]
    file, _, _, _, column = SCALE_CASES[name]
    err = clean_failure(res)
    assert f"raw/{file}" in err and f"column '{column}'" in err
    assert not (run / "streams").exists()


def test_rtde_timestamps_in_ms_are_refused(golden_campaign, tmp_path):
    """Checked at the reader, not by a full ingest: before the reader refused it, ingest resampled
    the 4 s run over 4000 s (2.2 GB of aligned/ views, 144 s)."""
    src = golden_campaign / SCORED_RUN / "raw" / "rtde.csv"
    bad = tmp_path / "rtde.csv"
    bad.write_bytes(_rows(src.read_bytes().decode(), " ", lambda c: [repr(float(c[0]) * 1e3)] + c[1:]).encode())
    with pytest.raises(DataError) as exc:
        detect.read(bad, "robot", "rtde").write(tmp_path / "robot.parquet", {})
    assert exc.value.column == "timestamp" and exc.value.file == str(bad) and "are these ms?" in exc.value.message


# --------------------------------------------------------------------------- ROS 2 bags

def _mcap(bag: Path) -> Path:
    return next(bag.glob("*.mcap"))


def _bag_case(tmp_path: Path, name: str) -> Path:
    """A bag file (or folder) broken in the way ``name`` says."""
    rng = np.random.default_rng(4)
    if name == "cut in half":
        src = _mcap(write_bag(tmp_path / "src"))
        out = tmp_path / "cut.mcap"
        data = src.read_bytes()
        out.write_bytes(data[:len(data) // 2])
    elif name == "MCAP magic then garbage":
        out = tmp_path / "garbage.mcap"
        out.write_bytes(rosbag.MCAP_MAGIC + b"0\r\n" + rng.integers(0, 256, 4000, dtype=np.uint8).tobytes())
    elif name == "SQLite magic then garbage":
        out = tmp_path / "garbage.db3"
        out.write_bytes(rosbag.SQLITE_MAGIC + rng.integers(0, 256, 4000, dtype=np.uint8).tobytes())
    elif name == "no JointState topic":
        out = _mcap(write_bag(tmp_path / "bag", topics=()))
    elif name == "two JointState topics":
        out = _mcap(write_bag(tmp_path / "bag", topics=("/joint_states", "/arm/joint_states")))
    elif name == "a record length of 2^62":          # rosbags raised MemoryError (found by fuzzing)
        src = _mcap(write_bag(tmp_path / "src"))
        data = bytearray(src.read_bytes())
        data[9:17] = (1 << 62).to_bytes(8, "little")  # the header record's length, after the magic and opcode
        out = tmp_path / "huge.mcap"
        out.write_bytes(bytes(data))
    elif name == "metadata.yaml that is not YAML":
        out = write_bag(tmp_path / "bag")
        (out / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n  version: 9\n")
    else:
        raise AssertionError(name)
    return out


BAG_CASES = {   # case: the fragment the error must carry
    "cut in half": "not a readable ROS 2 bag",
    "MCAP magic then garbage": "not a readable ROS 2 bag",
    "SQLite magic then garbage": "not a readable ROS 2 bag",
    "no JointState topic": "no sensor_msgs/msg/JointState messages",
    "two JointState topics": "several sensor_msgs/msg/JointState topics (/arm/joint_states, /joint_states)",
    "metadata.yaml that is not YAML": "not a readable ROS 2 bag",
    "a record length of 2^62": "not a readable ROS 2 bag",
}


def _ingest_bad_bag(tmp_path: Path, bag: Path, devices: tuple[str, ...]) -> tuple[str, Path]:
    """Ingest a run whose ``devices`` all read ``bag``: (the clean failure's message, the bag
    in the run), after checking that the failure left the run as it was."""
    run = tmp_path / "run"
    (run / "raw").mkdir(parents=True)
    dest = run / "raw" / bag.name
    (shutil.copytree if bag.is_dir() else shutil.copy2)(bag, dest)
    (run / "run.toml").write_text('path = "bag"\nrobot = "ur5e"\n' + "".join(
        f'[devices.{d}]\nfile = "raw/{bag.name}"\nformat = "rosbag"\n' for d in devices))
    before = listing(run)
    err = clean_failure(ingest(run))
    assert listing(run) == before
    return err, dest


@pytest.mark.parametrize("name", BAG_CASES)
def test_bad_bag_is_a_clean_error_naming_it(name, tmp_path):
    bag = _bag_case(tmp_path, name)
    err, dest = _ingest_bad_bag(tmp_path, bag, ("robot",))
    assert f"raw/{bag.name}" in err and BAG_CASES[name] in err, err
    with pytest.raises(DataError):          # the library call raises the project's error, too
        detect.read(dest, "robot", "rosbag")


def _ros1_case(tmp_path: Path, name: str) -> Path:
    """A ROS 1 bag file broken in the way ``name`` says (a short scenario of tests/support/bags.py)."""
    sc = Ros1Scenario(duration_s=4.0, n_stale=0, n_glitch=0)
    if name == "ROS 1 bag cut in half":
        data = write_ros1_bag(tmp_path / "src.bag", sc).read_bytes()
        out = tmp_path / "cut.bag"
        out.write_bytes(data[:len(data) // 2])
    elif name == "ROS 1 magic then garbage":
        out = tmp_path / "garbage.bag"
        out.write_bytes(rosbag.ROS1_MAGIC + np.random.default_rng(5).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    elif name == "ROS 1 bag not named .bag":
        out = tmp_path / "session.rec"
        out.write_bytes(write_ros1_bag(tmp_path / "src.bag", sc).read_bytes())
    elif name == "tracker points in mm":
        sc.tracker_points = sc.tracker_points * 1e3
        out = write_ros1_bag(tmp_path / "mm.bag", sc)
    else:
        raise AssertionError(name)
    return out


ROS1_CASES = {   # case: the fragment the error must carry
    "ROS 1 bag cut in half": "not a readable ROS 1 bag",
    "ROS 1 magic then garbage": "not a readable ROS 1 bag",
    "ROS 1 bag not named .bag": "a ROS 1 bag must be named *.bag",
    "tracker points in mm": "topic /tracker/point: point 0 is",
}


@pytest.mark.parametrize("name", ROS1_CASES)
def test_bad_ros1_bag_is_a_clean_error_naming_it(name, tmp_path):
    bag = _ros1_case(tmp_path, name)
    err, _ = _ingest_bad_bag(tmp_path, bag, ("robot", "tracker"))
    assert f"raw/{bag.name}" in err and ROS1_CASES[name] in err, err


def test_a_good_bag_reads(tmp_path):
    """The writer of the cases above makes bags the reader accepts: the cases are bad only as named."""
    st = detect.read(_mcap(write_bag(tmp_path / "bag")), "robot", "rosbag")
    assert st.table.height == 30 and st.table["actual_q_0"][10] == pytest.approx(1.0)
    assert math.isclose(st.report["rate_hz"], 500.0)
