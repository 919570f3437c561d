"""The report model's seams: reading a report's JSON inputs (report.inputs), a campaign's
scored runs (report.model) and which run reports are stale (report.campaign_loader)."""

from __future__ import annotations

import json
import os

import pytest

from fusionctl.errors import ReportError
from fusionctl.report.campaign_loader import is_campaign, report_is_stale
from fusionctl.report.inputs import check_metric_table, read_json_object
from fusionctl.report.model import CampaignData, CampaignRun


def test_read_json_object_absent_required_malformed(tmp_path):
    f = tmp_path / "metrics.json"
    assert read_json_object(f) is None
    with pytest.raises(ReportError) as exc:
        read_json_object(f, required=True, hint="run `fusionctl evaluate` first")
    assert exc.value.file == str(f) and "missing; run `fusionctl evaluate` first" in str(exc.value)
    f.write_text('{"estimators": {\n  "rpd": [1,\n}')
    with pytest.raises(ReportError) as exc:
        read_json_object(f)
    assert exc.value.line == 3 and "not valid JSON" in exc.value.message
    f.write_text("[1, 2]")
    with pytest.raises(ReportError, match="expected a JSON object"):
        read_json_object(f)
    f.write_bytes(b'{"a": "\xff"}')
    with pytest.raises(ReportError, match="not UTF-8"):
        read_json_object(f)
    f.write_text('{"a": 1}')
    assert read_json_object(f) == {"a": 1}


def test_check_metric_table_names_the_bad_key(tmp_path):
    f = tmp_path / "metrics.json"
    check_metric_table({"estimators": {"rpd": {"axes": {}}, "ekf": {}}}, f)   # "axes" may be absent
    with pytest.raises(ReportError) as exc:
        check_metric_table({}, f)
    assert exc.value.key == "estimators"
    with pytest.raises(ReportError) as exc:
        check_metric_table({"estimators": {"ekf": {"axes": [1]}}}, f)
    assert exc.value.key == "estimators.ekf"


def test_campaign_scores_evaluated_runs_only(tmp_path):
    m = {"estimators": {}}
    camp = CampaignData(root=tmp_path, name="c", runs=[
        CampaignRun("ok", tmp_path, metrics=m), CampaignRun("partial", tmp_path, status="partial", metrics=m),
        CampaignRun("no-metrics", tmp_path), CampaignRun("failed", tmp_path, status="failed", metrics=m),
        CampaignRun("reference", tmp_path, status="reference")])
    assert [r.name for r in camp.scored] == ["ok", "partial"]


def test_report_is_stale_follows_the_inputs_mtimes(tmp_path):
    run = tmp_path / "run"
    (run / "evaluation").mkdir(parents=True)
    (run / "run.toml").write_text("")
    metrics = run / "evaluation" / "metrics.json"
    metrics.write_text("{}")
    assert report_is_stale(run)                       # no report yet
    index = run / "report" / "index.html"
    index.parent.mkdir()
    index.write_text("")
    os.utime(run / "run.toml", (1000, 1000))
    os.utime(metrics, (1000, 1000))
    os.utime(index, (2000, 2000))
    assert not report_is_stale(run)
    os.utime(metrics, (3000, 3000))                   # evaluated again after the report
    assert report_is_stale(run)
    os.utime(metrics, (1000, 1000))
    (run / "estimates").mkdir()
    (run / "estimates" / "ekf.parquet").write_bytes(b"")
    os.utime(run / "estimates" / "ekf.parquet", (3000, 3000))
    assert report_is_stale(run)


def test_is_campaign(tmp_path):
    (tmp_path / "c" / "r1").mkdir(parents=True)
    assert not is_campaign(tmp_path / "c")
    (tmp_path / "c" / "r1" / "run.toml").write_text("")
    assert is_campaign(tmp_path / "c") and not is_campaign(tmp_path / "c" / "r1")
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "campaign.json").write_text(json.dumps({"runs": []}))
    assert is_campaign(tmp_path / "d")
