"""--jobs on the commands that take several runs: parallel processes, the same results as one job."""

from __future__ import annotations

import json
import shutil

import pytest
from tests.support.aligned_run import make_run
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.io.parquet import read_table


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("jobs")
    make_run(root / "a", duration_s=0.5, streams=("robot",))
    make_run(root / "b", duration_s=0.5, streams=("robot",))
    return root


@pytest.mark.slow        # spawns worker processes (each imports fusionctl)
def test_run_with_two_jobs_writes_what_one_job_writes_and_reports_json(two_runs, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    shutil.copytree(two_runs, one)
    shutil.copytree(two_runs, two)
    shutil.rmtree(two / "b" / "aligned")                       # b cannot run: reported, a still written
    res1 = CliRunner().invoke(cli, ["run", str(one / "a"), str(one / "b"), "-e", "rpd", "-e", "fk", "-j", "1",
                                    "--json"])
    res2 = CliRunner().invoke(cli, ["run", str(two / "a"), str(two / "b"), "-e", "rpd", "-e", "fk", "-j", "2",
                                    "--json"])
    assert res1.exit_code == 0, res1.output
    assert res2.exit_code == 1 and "2 of 4 estimator runs failed" in res2.stderr
    doc1, doc2 = json.loads(res1.stdout), json.loads(res2.stdout)
    assert [(d["run"].split("/")[-1], d["label"], d["ok"]) for d in doc2] == [
        ("a", "rpd", True), ("a", "fk", True), ("b", "rpd", False), ("b", "fk", False)]
    assert doc2[2]["error"] and doc2[2]["path"] is None and doc1[0]["error"] is None
    for name in ("rpd", "fk"):
        a1, _ = read_table(one / "a" / "estimates" / f"{name}.parquet")
        a2, _ = read_table(two / "a" / "estimates" / f"{name}.parquet")
        assert a1.equals(a2)
