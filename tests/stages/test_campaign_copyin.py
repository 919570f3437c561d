"""Runs outside --root are copied in and processed there; their folders are only read.

The campaign machinery runs on the fake stages of tests/support/campaign.py (the real
stages on a copied run: tests/hardening/test_safety.py).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from click.testing import CliRunner

import tests.support.campaign as h
from fusionctl.campaign import copyin
from fusionctl.cli._progress import CampaignBar, CampaignLog
from fusionctl.progress import ProgressEvent
from fusionctl.cli import cli
from fusionctl.errors import ConfigError
from fusionctl.rundir import read_run_toml

RUNS = ("triangle_f150_r01", "triangle_f150_r02")
LAB_PIPELINE = """\
name = "lab"
[runs]
folders = [{folders}]
[registration]
mode = "leave-one-out"
[[estimators]]
name = "rpd"
"""


@pytest.fixture
def log(tmp_path, monkeypatch) -> Path:
    path = tmp_path / "calls.log"
    monkeypatch.setenv("FUSIONCTL_TEST_LOG", str(path))
    monkeypatch.setattr("fusionctl.campaign.runner.default_stages", h.fake_stages)
    # the shipped plugins do not know the fakes: names are checked, configs are not
    monkeypatch.setattr("fusionctl.campaign.pipeline._check_estimators", lambda pipe, text: None)
    return path


def recordings(folder: Path) -> Path:
    """Two fake recordings under ``folder``/lab, with files that are not inputs beside them."""
    (folder / "sim.toml").write_text('[simulate]\nseed = 5\n[[simulate.runs]]\npath = "triangle"\n'
                                     'feed_mm_s = 150.0\nrepetitions = 2\n')
    lab = folder / "lab"
    h.simulate_runs(folder / "sim.toml", lab)
    for name in RUNS:
        (lab / name / "notes.txt").write_text("operator: A. N. Other\n")          # not an input
        (lab / name / "raw" / "photo.txt").write_text("setup photo\n")              # raw/: an input
    return lab


def tree(folder: Path) -> dict[str, bytes | None]:
    """Every entry under ``folder`` with the bytes of the files (None for folders)."""
    return {p.relative_to(folder).as_posix(): (p.read_bytes() if p.is_file() else None)
            for p in sorted(folder.rglob("*"))}


def invoke(pipe: Path, root: Path):
    return CliRunner().invoke(cli, ["campaign", str(pipe), "--root", str(root), "--json", "-j", "1"])


def test_runs_outside_the_root_are_copied_in_processed_there_and_kept_in_step(tmp_path, log):
    lab = recordings(tmp_path)
    pipe = tmp_path / "lab.toml"
    pipe.write_text(LAB_PIPELINE.format(folders=", ".join(f'"lab/{n}"' for n in RUNS)))
    root = tmp_path / "root"
    before = tree(lab)

    res = invoke(pipe, root)
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert tree(lab) == before                                   # nothing written to the source
    for name in RUNS:
        run = doc["runs"][name]
        assert run["status"] == "ok" and run["dir"] == str((root / name).resolve())
        assert run["source"] == str((lab / name).resolve())
        assert run["copied_files"] == 4                          # run.toml, raw/rtde.csv, raw/photo.txt, truth
        for rel in ("run.toml", "raw/rtde.csv", "raw/photo.txt", "truth/truth.parquet"):
            assert (root / name / rel).read_bytes() == (lab / name / rel).read_bytes()
            assert (root / name / rel).stat().st_mtime_ns == (lab / name / rel).stat().st_mtime_ns
        assert not (root / name / "notes.txt").exists()
        assert (root / name / "evaluation" / "metrics.json").is_file()
        assert f"run '{name}' lies outside --root: 4 input file(s) copied from {lab / name}" in res.stderr
    listed = json.loads((root / "campaign.json").read_text())["runs"]
    assert {r["name"]: r["source"] for r in listed} == {n: str((lab / n).resolve()) for n in RUNS}

    # Nothing changed: nothing copied, nothing computed, nothing said, not even the record rewritten.
    records = [copyin.record_path(root / n).stat().st_mtime_ns for n in RUNS]
    res = invoke(pipe, root)
    assert [copyin.record_path(root / n).stat().st_mtime_ns for n in RUNS] == records
    doc = json.loads(res.stdout)
    assert res.exit_code == 0 and doc["computed_stages"] == 0 and "copied" not in res.stderr
    assert [r["copied_files"] for r in doc["runs"].values()] == [0, 0]

    # A re-exported raw file and a deleted one: copied again / removed; that run's ingest reruns.
    log.write_text("")
    src = lab / RUNS[0] / "raw" / "rtde.csv"
    src.write_text(src.read_text() + "0 1\n")
    (lab / RUNS[1] / "raw" / "photo.txt").unlink()
    before = tree(lab)
    res = invoke(pipe, root)
    doc = json.loads(res.stdout)
    assert res.exit_code == 0, res.output
    assert [doc["runs"][n]["copied_files"] for n in RUNS] == [1, 0]
    assert (root / RUNS[0] / "raw" / "rtde.csv").read_bytes() == src.read_bytes()
    assert not (root / RUNS[1] / "raw" / "photo.txt").exists()
    assert "ingest triangle_f150_r01" in h.read_log(log) and "ingest triangle_f150_r02" not in h.read_log(log)
    assert tree(lab) == before


def test_a_copy_cannot_take_a_folder_of_the_root_or_lose_its_calibration(tmp_path, log):
    lab = recordings(tmp_path)
    root = tmp_path / "root"
    # First the run lies in the root, processed in place; then the pipeline names another
    # folder of the same name outside: the root's folder is the lab's data, not a copy.
    root.mkdir()
    os.rename(lab / RUNS[0], root / RUNS[0])
    h.simulate_runs(tmp_path / "sim.toml", lab)
    pipe = tmp_path / "lab.toml"
    pipe.write_text(LAB_PIPELINE.format(folders=f'"root/{RUNS[0]}"'))
    assert invoke(pipe, root).exit_code == 0
    before = tree(root)
    pipe.write_text(LAB_PIPELINE.format(folders=f'"lab/{RUNS[0]}"'))
    res = invoke(pipe, root)
    assert res.exit_code == 2, res.output
    assert f"{pipe}, line 3, key 'runs.folders[0]': 'lab/{RUNS[0]}' lies outside --root" in res.stderr
    assert "exists and is not such a copy" in res.stderr and tree(root) == before

    # run.toml's calibration by a relative path outside the run folder: a copy could not keep it.
    (tmp_path / "cal.toml").write_text('robot = "ur5e"\n')
    doc = (lab / RUNS[1] / "run.toml").read_text()
    (lab / RUNS[1] / "run.toml").write_text('calibration = "../../cal.toml"\n' + doc)
    pipe.write_text(LAB_PIPELINE.format(folders=f'"lab/{RUNS[1]}"'))
    before = tree(tmp_path)
    res = invoke(pipe, tmp_path / "other-root")
    assert res.exit_code == 2, res.output
    assert "key 'runs.folders[0]'" in res.stderr and "names the calibration '../../cal.toml'" in res.stderr
    assert tree(tmp_path) == before
    # ... the same file by its absolute path is fine
    info = read_run_toml(lab / RUNS[0])
    src = copyin.Source((lab / RUNS[0]).resolve(), "runs.folders[0]", RUNS[0])
    copyin.check_copy(src, tmp_path / "nowhere" / RUNS[0], info, file=pipe)
    info = read_run_toml(lab / RUNS[1])
    with pytest.raises(ConfigError, match="outside the run folder"):
        copyin.check_copy(copyin.Source((lab / RUNS[1]).resolve(), "runs.glob", "x"), tmp_path / "n", info,
                          file=pipe)


def test_inputs_links_and_named_files_are_mirrored_exactly(tmp_path):
    src = tmp_path / "src" / "run"
    (src / "raw" / "bag").mkdir(parents=True)
    (src / "data").mkdir()
    outside = tmp_path / "outside.csv"
    outside.write_text("x\n")
    (src / "raw" / "bag" / "metadata.yaml").write_text("a: 1\n")
    (src / "raw" / "bag" / "bag_0.mcap").write_bytes(b"\x89MCAP")
    (src / "raw" / "link.csv").symlink_to(outside)               # an absolute link: kept as the link
    (src / "raw" / ".tmp-rtde.csv.123").write_text("half written")
    (src / "data" / "tracker.csv").write_text("Time [s];X [mm];Y [mm];Z [mm]\n")
    (src / "data" / "unrelated.csv").write_text("not named\n")
    (src / "cal.toml").write_text('robot = "ur5e"\n')
    (src / "streams").mkdir()
    (src / "streams" / "robot.parquet").write_bytes(b"derived")
    (src / "run.toml").write_text('path = "triangle"\nrobot = "ur5e"\ncalibration = "cal.toml"\n'
                                  '[devices.robot]\nfile = "raw/bag"\nformat = "rosbag"\n'
                                  '[devices.tracker]\nfile = "data/tracker.csv"\nformat = "tracker-csv"\n')
    src = src.resolve()
    info = read_run_toml(src)
    want = ["cal.toml", "data/tracker.csv", "raw/bag/bag_0.mcap", "raw/bag/metadata.yaml", "raw/link.csv",
            "run.toml"]
    assert copyin.input_files(src, info) == want
    copy = tmp_path / "root" / "run"
    assert copyin.sync_copy(src, copy, info) == want
    assert os.readlink(copy / "raw" / "link.csv") == str(outside)
    for rel in want:
        if rel != "raw/link.csv":
            assert (copy / rel).read_bytes() == (src / rel).read_bytes()
            assert not (copy / rel).is_symlink()
    assert not (copy / "streams").exists() and not (copy / "data" / "unrelated.csv").exists()
    assert json.loads(copyin.record_path(copy).read_text()) == {"source": str(src), "files": want}
    assert copyin.sync_copy(src, copy, info) == []
    # the record of an interrupted copy names every file it may hold: the next sync finishes it
    (copy / "data" / "tracker.csv").unlink()
    assert copyin.sync_copy(src, copy, info) == ["data/tracker.csv"]


def test_progress_notes_go_above_the_progress_line():
    import io

    out = io.StringIO()
    p = CampaignBar(out)
    p(ProgressEvent("copy-in", "note", item="a", message="run 'a' lies outside --root"))
    assert out.getvalue() == "\r\x1b[Krun 'a' lies outside --root\n"
    piped = io.StringIO()
    CampaignLog(piped)(ProgressEvent("copy-in", "note", item="a", message="run 'a' lies outside --root"))
    assert piped.getvalue() == "run 'a' lies outside --root\n"
