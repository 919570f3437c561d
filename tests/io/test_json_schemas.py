"""The shipped JSON Schemas (schemas/*.schema.json) and the real JSON outputs validated against them."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import jsonschema
import pytest
from click.testing import CliRunner

import tests.support.campaign as h
from tests.support.golden import CALIBRATION_RUN, SCORED_RUN
from fusionctl.campaign import run_campaign
from fusionctl.cli import cli
from fusionctl.io import json_schemas
from fusionctl.campaign.pipeline import load_pipeline

OUTPUTS = ("campaign-summary", "metrics", "registration", "timing")


def _read(path: Path):
    return json.loads(path.read_text())


def test_the_four_schemas_ship_in_the_package_and_are_draft_2020_12():
    assert json_schemas.names() == OUTPUTS
    for name in OUTPUTS:
        doc = json_schemas.get(name)
        assert doc["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        jsonschema.Draft202012Validator.check_schema(doc)


def test_schema_command_lists_and_prints_them():
    res = CliRunner().invoke(cli, ["schema"])
    assert res.exit_code == 0
    listed = [ln.split()[0] for ln in res.output.splitlines() if ln.startswith("  ")]
    assert listed[-4:] == list(OUTPUTS)
    res = CliRunner().invoke(cli, ["schema", "metrics"])
    assert res.exit_code == 0 and json.loads(res.output) == json_schemas.get("metrics")
    res = CliRunner().invoke(cli, ["schema", "metrix"])
    assert res.exit_code == 2 and "Did you mean 'metrics'" in res.stderr


def test_real_run_outputs_validate(golden_campaign):
    for run in (CALIBRATION_RUN, SCORED_RUN):
        json_schemas.validate(_read(golden_campaign / run / "timing.json"), "timing")
    ev = golden_campaign / SCORED_RUN / "evaluation"
    metrics = _read(ev / "metrics.json")
    json_schemas.validate(metrics, "metrics")
    json_schemas.validate(_read(ev / "registration.json"), "registration")
    assert set(metrics["estimators"]) >= {"rpd", "fk"}


def test_the_schemas_are_strict_on_the_keys_and_types_that_exist(golden_campaign):
    metrics = _read(golden_campaign / SCORED_RUN / "evaluation" / "metrics.json")
    metrics["new_key_of_another_engineer"] = {"any": "thing"}            # permissive at the top
    json_schemas.validate(metrics, "metrics")
    for mutate in (lambda d: d["estimators"]["rpd"]["axes"]["3d"].__setitem__("rmse_m", "21 um"),
                   lambda d: d["estimators"]["rpd"]["axes"].pop("z"),
                   lambda d: d.__setitem__("frame", "tracker"),
                   lambda d: d["registration"].__setitem__("mode", "guess"),
                   lambda d: d["association"].__setitem__("n_used", -1)):
        bad = copy.deepcopy(metrics)
        mutate(bad)
        with pytest.raises(jsonschema.ValidationError):
            json_schemas.validate(bad, "metrics")
    timing = _read(golden_campaign / SCORED_RUN / "timing.json")
    timing["streams"]["imu"]["offset_s"] = "0.1"
    with pytest.raises(jsonschema.ValidationError):
        json_schemas.validate(timing, "timing")


def test_campaign_summary_validates_with_and_without_failures(tmp_path, monkeypatch):
    monkeypatch.setenv("FUSIONCTL_TEST_LOG", str(tmp_path / "calls.log"))
    pipe = load_pipeline(h.write_pipeline(tmp_path, reps=1), check_estimators=False)
    summary = run_campaign(pipe, tmp_path / "root", stages=h.fake_stages(), jobs=1)
    json_schemas.validate(_read(tmp_path / "root" / "campaign-summary.json"), "campaign-summary")
    (tmp_path / "root" / "triangle_f150_r01" / "fail-evaluate").write_text("")
    assert summary.ok
    failed = run_campaign(pipe, tmp_path / "root", stages=h.fake_stages(), jobs=1, force=True)
    doc = _read(tmp_path / "root" / "campaign-summary.json")
    json_schemas.validate(doc, "campaign-summary")
    assert not failed.ok and doc["failed"] and doc["failed"][0]["stage"] == "evaluate"
