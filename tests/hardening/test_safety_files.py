"""Safety of files and folders (issue 14 §3): no output ever replaces an input folder, no write
follows a symbolic link out of its folder, raw/ is read only inside the run and only from
regular files, ingest commits all of its outputs or none, interrupted writes are cleaned, and a
full or read-only disk gives one line naming the path.

The runs are copies of the golden campaign's triangle (conftest.py ``golden_campaign``).
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
from pathlib import Path

import pytest
from tests.support.golden import SCORED_RUN
from click.testing import CliRunner

from fusionctl.cli import cli


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def copy_run(golden_campaign: Path, dest: Path, *, derived: bool = False) -> Path:
    """The golden triangle as recorded (run.toml, raw/, truth), or with all its stage outputs too."""
    src = golden_campaign / SCORED_RUN
    keep = {"run.toml", "raw", "truth"} | (
        {"streams", "aligned", "timing.json", "estimates", "evaluation"} if derived else set())
    dest.mkdir(parents=True)
    for p in src.iterdir():
        if p.name in keep:
            (shutil.copytree if p.is_dir() else shutil.copy2)(p, dest / p.name)
    return dest


def snapshot(root: Path) -> dict[str, str]:
    """Every file (and link) under ``root`` with its content's digest: what "unchanged" means."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_symlink():
            out[rel] = "link:" + os.readlink(p)
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
        else:
            out[rel] = "dir"
    return out


def assert_refused(args: list, watched: Path, code: int, message: str) -> None:
    """The command exits ``code`` with ``message`` on stderr, and nothing under ``watched`` changed."""
    before = snapshot(watched)
    res = invoke(*args)
    assert res.exit_code == code, res.output
    assert message in res.stderr and "Traceback" not in res.output
    assert snapshot(watched) == before


def pipeline(root: Path, folders: list[str], *, campaign_report: bool = True, estimators=("rpd",)) -> Path:
    pipe = root.parent / f"{root.name}-pipeline.toml"
    pipe.write_text('name = "files"\nrobot = "ur5e"\n[runs]\nfolders = [' + ", ".join(f'"{root.name}/{f}"' for f in folders)
                    + ']\n[registration]\nmode = "self"\n[report]\nruns = false\n'
                    f'campaign = {"true" if campaign_report else "false"}\n'
                    + "".join(f'[[estimators]]\nname = "{e}"\n' for e in estimators))
    return pipe


# --------------------------------------------------------------------------- outputs never replace inputs

@pytest.mark.parametrize("name", ["report", "campaign-summary.json", "calibration.toml", "registration.json",
                                  "campaign.json"])
def test_a_run_folder_named_like_a_campaign_output_is_refused_before_anything_is_written(
        golden_campaign, tmp_path, name):
    """The data loss of issue 14: a run folder `report` in the root was replaced by the campaign report."""
    root = tmp_path / "root"
    copy_run(golden_campaign, root / name)
    pipe = pipeline(root, [name])
    before = snapshot(tmp_path)
    res = invoke("campaign", pipe, "--root", root)
    assert res.exit_code == 2, res.output
    assert f"{root / name}: the campaign's {name} would replace the input folder {root / name}" in res.stderr
    assert "Traceback" not in res.output
    assert snapshot(tmp_path) == before


def test_a_run_nested_in_another_runs_output_folder_is_refused(golden_campaign, tmp_path):
    root = tmp_path / "root"
    copy_run(golden_campaign, root / "a")
    copy_run(golden_campaign, root / "a" / "estimates")
    pipe = pipeline(root, ["a", "a/estimates"])
    before = snapshot(tmp_path)
    res = invoke("campaign", pipe, "--root", root)
    assert res.exit_code == 2, res.output
    assert f"the run's estimates would replace the input folder {root / 'a' / 'estimates'}" in res.stderr
    assert snapshot(tmp_path) == before


def test_the_campaign_report_command_refuses_a_run_folder_named_report(golden_campaign, tmp_path):
    """`fusionctl report ROOT` on a folder of runs (no campaign.json): the run `report` is kept."""
    root = tmp_path / "root"
    copy_run(golden_campaign, root / "report", derived=True)
    copy_run(golden_campaign, root / "other", derived=True)
    before = snapshot(tmp_path)
    res = invoke("report", root)
    assert res.exit_code == 2, res.output
    assert f"the campaign report would replace the input folder {root / 'report'}" in res.stderr
    assert snapshot(tmp_path) == before


# --------------------------------------------------------------------------- no write through a link

@pytest.fixture(scope="module")
def ingested(golden_campaign, tmp_path_factory) -> Path:
    return copy_run(golden_campaign, tmp_path_factory.mktemp("ingested") / "run", derived=True)


def _linked_run(golden_campaign, tmp_path: Path, folder: str) -> tuple[Path, Path]:
    """An ingested run whose ``folder`` is a symbolic link to a folder outside it."""
    run = copy_run(golden_campaign, tmp_path / "root" / "run", derived=True)
    outside = tmp_path / "outside"
    if (run / folder).exists():
        shutil.move(run / folder, outside)
    else:
        outside.mkdir()
    (run / folder).symlink_to(outside, target_is_directory=True)
    return run, outside


@pytest.mark.parametrize("folder, command", [
    ("estimates", ["run", "{run}", "-e", "rpd"]),
    ("evaluation", ["evaluate", "{run}", "--mode", "self"]),
    ("report", ["report", "{run}"]),
    ("aligned", ["ingest", "{run}"]),
    ("streams", ["ingest", "{run}"]),
    ("aligned", ["align", "{run}"]),
])
def test_a_symlinked_output_folder_is_refused_and_nothing_lands_outside(golden_campaign, tmp_path, folder, command):
    run, outside = _linked_run(golden_campaign, tmp_path, folder)
    before = snapshot(tmp_path)
    res = invoke(*[a.format(run=run) for a in command])
    assert res.exit_code == 2, res.output
    assert f"{run / folder}: the {folder if folder != 'estimates' else 'estimate'}" in res.stderr
    assert f"is a symbolic link (to {outside})" in res.stderr
    assert snapshot(tmp_path) == before


def test_a_campaign_refuses_an_in_place_run_with_a_symlinked_output(golden_campaign, tmp_path):
    run, outside = _linked_run(golden_campaign, tmp_path, "estimates")
    root = run.parent
    pipe = pipeline(root, ["run"], campaign_report=False)
    before = snapshot(tmp_path)
    res = invoke("campaign", pipe, "--root", root)
    assert res.exit_code == 2, res.output
    assert f"{run / 'estimates'}: the run's estimates folder is a symbolic link" in res.stderr
    assert snapshot(tmp_path) == before


# --------------------------------------------------------------------------- raw/ without [devices]

def _auto_run(golden_campaign, tmp_path: Path) -> Path:
    """The golden triangle with no [devices] table: its raw files are found and told apart by content."""
    import tomllib

    import tomli_w

    run = copy_run(golden_campaign, tmp_path / "run")
    doc = tomllib.loads((run / "run.toml").read_text())
    doc.pop("devices")
    (run / "run.toml").write_text(tomli_w.dumps(doc))
    return run


def test_auto_detection_refuses_a_raw_link_that_leads_outside_the_run(golden_campaign, tmp_path):
    run = _auto_run(golden_campaign, tmp_path)
    outside = tmp_path / "tracker-elsewhere.csv"
    shutil.move(run / "raw" / "tracker.csv", outside)
    (run / "raw" / "tracker.csv").symlink_to(outside)
    assert_refused(["ingest", run], tmp_path, 2, f"{run / 'raw' / 'tracker.csv'}: leads outside the run "
                   f"directory (to {outside}); raw files must lie inside the run directory")


@pytest.mark.parametrize("devices", [False, True])
def test_a_fifo_in_raw_is_refused_instead_of_blocking_ingest(golden_campaign, tmp_path, devices):
    """Opening a FIFO for reading blocks until a writer comes: the old code hung forever."""
    run = _auto_run(golden_campaign, tmp_path) if not devices else copy_run(golden_campaign, tmp_path / "run")
    (run / "raw" / "tracker.csv").unlink()
    os.mkfifo(run / "raw" / "tracker.csv")
    assert_refused(["ingest", run], tmp_path, 1, f"{run / 'raw' / 'tracker.csv'}: is a FIFO (named pipe), not "
                   "a regular file; raw files must be regular files")


# --------------------------------------------------------------------------- ingest commits all or nothing

@pytest.fixture
def ingested_copy(golden_campaign, tmp_path) -> Path:
    return copy_run(golden_campaign, tmp_path / "run", derived=True)


def test_a_rename_failing_during_the_ingest_commit_leaves_the_run_as_it_was(ingested_copy, monkeypatch):
    """Issue 14: EBUSY on the second of three renames left new streams/ beside the old aligned/."""
    run = ingested_copy
    before = snapshot(run)
    real, failed = os.replace, []

    def busy(src, dst):
        if str(dst) == str(run / "aligned") and not failed:
            failed.append(dst)
            raise OSError(errno.EBUSY, "Device or resource busy", str(dst))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", busy)
    res = invoke("ingest", run)
    assert failed and res.exit_code == 1, res.output
    assert res.stderr.strip().splitlines() == [
        f"error: {run / 'aligned'}: cannot write or read here: the file or folder is busy (EBUSY); "
        "outputs already in place were left as they were"]
    assert snapshot(run) == before


def test_a_full_disk_during_ingest_gives_one_line_naming_the_file_and_changes_nothing(ingested_copy, monkeypatch):
    run = ingested_copy
    before = snapshot(run)

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    res = invoke("ingest", run)
    assert res.exit_code == 1, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {run / 'streams'}{os.sep}"), res.stderr
    assert lines[0].endswith(".parquet: cannot write or read here: no space left on the device (ENOSPC); "
                             "outputs already in place were left as they were")
    assert snapshot(run) == before


@pytest.mark.parametrize("code, reason", [(errno.EROFS, "the file system is read-only (EROFS)"),
                                          (errno.EACCES, "permission denied (EACCES)")])
def test_a_read_only_run_folder_gives_one_line_naming_it(ingested_copy, monkeypatch, code, reason):
    """What a read-only mount (EROFS) or a folder without write permission (EACCES) does to
    the first file created in it; monkeypatched, since the tests may run as root."""
    import tempfile

    run = ingested_copy
    before = snapshot(run)

    def refused(*args, dir=None, **kw):
        raise OSError(code, os.strerror(code), os.path.join(str(dir), ".tmp-x"))

    monkeypatch.setattr(tempfile, "mkstemp", refused)
    monkeypatch.setattr(tempfile, "mkdtemp", refused)
    res = invoke("run", run, "-e", "rpd", "--label", "ro")
    assert res.exit_code == 1, res.output
    assert res.stderr.strip().splitlines() == [
        f"error: {run / 'estimates'}: cannot write or read here: {reason}; outputs already in place were "
        "left as they were"], res.stderr
    res = invoke("ingest", run)
    assert res.exit_code == 1 and f"error: {run}: cannot write or read here: {reason}" in res.stderr, res.output
    assert snapshot(run) == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a folder without write permission")
def test_a_folder_without_write_permission_gives_one_line(ingested_copy):
    run = ingested_copy
    (run / "estimates").chmod(0o555)
    try:
        res = invoke("run", run, "-e", "rpd", "--label", "ro")
    finally:
        (run / "estimates").chmod(0o755)
    assert res.exit_code == 1 and f"error: {run / 'estimates'}: cannot write or read here: permission " \
                                  "denied (EACCES)" in res.stderr, res.output


def test_a_killed_ingest_leaves_temporaries_the_next_ingest_removes(ingested_copy):
    """A killed `fusionctl ingest` left its staging folders (gigabytes for an hour's recording)."""
    run = ingested_copy
    leftovers = [run / ".tmp-commit.k1ll3d" / "new" / "streams" / "robot.parquet",   # this version's staging
                 run / ".tmp-streams.abc123" / "robot.parquet",                      # the old atomic_dir's
                 run / ".tmp-timing.json.x1y2z3",
                 run / "aligned" / ".tmp-resampled_100hz.parts" / "0.parquet"]
    for p in leftovers:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"\0" * 4096)
    res = invoke("ingest", run)
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in run.iterdir() if p.name.startswith(".tmp-")) == []
    assert not (run / "aligned" / ".tmp-resampled_100hz.parts").exists()
    assert (run / "streams" / "robot.parquet").is_file() and (run / "timing.json").is_file()


def test_a_second_ingest_of_the_same_run_waits_its_turn(ingested_copy):
    """The run's lock: a concurrent ingest is refused, and does not clean the running one's files."""
    import fcntl

    run = ingested_copy
    staging = run / ".tmp-commit.running" / "new"
    staging.mkdir(parents=True)
    fd = os.open(run, os.O_RDONLY)          # what another ingest holds: a lock on the run folder
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        res = invoke("ingest", run)
    finally:
        os.close(fd)
    assert res.exit_code == 1, res.output
    assert f"{run}: another fusionctl process is ingesting or aligning this run" in res.stderr
    assert staging.is_dir()


def test_a_symlinked_campaign_report_folder_is_refused(golden_campaign, tmp_path):
    root = tmp_path / "root"
    copy_run(golden_campaign, root / "run")
    (root / ".fusionctl").mkdir()         # a root this pipeline already worked on
    (root / ".fusionctl" / "campaign.json").write_text('{"pipeline": "files"}')
    (tmp_path / "elsewhere").mkdir()
    (root / "report").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    assert_refused(["campaign", pipeline(root, ["run"]), "--root", root], tmp_path, 2,
                   f"{root / 'report'}: the campaign's report folder is a symbolic link")


def test_a_campaign_stage_that_meets_a_full_disk_fails_in_one_line_naming_the_path(tmp_path):
    from fusionctl.campaign.tasks import Task, execute

    target = tmp_path / "run" / "estimates" / "rpd.parquet"

    def full_disk() -> None:
        raise OSError(errno.ENOSPC, "No space left on device", str(target))

    res = execute(Task(id="run/estimate-rpd", stage="estimate-rpd", base=str(tmp_path / "run"), func=full_disk,
                       kwargs={}, key="k", version="v", config_hash="c", inputs={}, outputs=()))
    assert res.status == "failed"
    assert res.error == (f"{target}: cannot write or read here: no space left on the device (ENOSPC); "
                         "outputs already in place were left as they were")


def test_a_failed_swap_of_a_resimulated_run_keeps_the_previous_run(tmp_path, monkeypatch):
    """The simulate stage moved the old run aside, then could fail to move the new one in: the
    old one sat in .fusionctl/.tmp-old-*, which the next campaign start deletes."""
    import fusionctl.sim.campaign as sim_campaign
    import fusionctl.sim.spec as sim_spec
    from fusionctl.campaign import stages

    root = tmp_path / "root"
    (root / "r1").mkdir(parents=True)
    (root / "r1" / "run.toml").write_text("old")

    def fake_simulate(spec, out, only):
        (out / only).mkdir(parents=True)
        (out / only / "run.toml").write_text("new")

    monkeypatch.setattr(sim_spec, "parse_simulate", lambda doc, file: None)
    monkeypatch.setattr(sim_campaign, "simulate_campaign", fake_simulate)
    real, failed = os.replace, []

    def busy(src, dst):
        if str(dst) == str(root / "r1") and Path(src).name == "r1" and not failed:
            failed.append(src)
            raise OSError(errno.EBUSY, "Device or resource busy", str(dst))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", busy)
    with pytest.raises(OSError):
        stages.simulate(doc={}, pipeline_file=str(tmp_path / "p.toml"), root=str(root), run="r1")
    assert failed and (root / "r1" / "run.toml").read_text() == "old"
    assert [p.name for p in (root / ".fusionctl").iterdir()] == []
