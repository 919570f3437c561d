"""Golden files: the golden campaign's outputs against the reviewed summaries in tests/golden/.

The campaign (tests/golden/campaign.toml, fixed seed) is simulated and processed once per
session by the CLI (conftest.py ``golden_campaign``). Each golden JSON file summarises one
stage of one run; ``pytest --update-golden`` rewrites them and the diff is what a reviewer
reads. Tolerances and the platform rule are in tests/golden/README.md and tests/support/golden.py.
"""

from __future__ import annotations

import json

import pytest
from tests.support.golden import (GOLDEN, RUNS, SCORED_RUN, TOLERANCES, compare, dumps, fingerprint_differences, normalise,
                     platform_fingerprint, stage_of, summaries, table_summary, tolerance_of, write_golden)

GOLDEN_FILES = tuple(
    [f"{r}/{s}.json" for r in RUNS for s in ("raw", "streams", "aligned")]
    + [f"{SCORED_RUN}/{s}.json" for s in ("estimates", "evaluation", "report")]
    + ["campaign-report.json", "calibration.json"])
PLATFORM = GOLDEN / "platform.json"
HINT = ("If the change is intended, run `python -m pytest tests/stages/test_golden.py --update-golden` and review "
        "`git diff tests/golden/`.")


@pytest.fixture(scope="module")
def actual(golden_campaign):
    return {name: normalise(doc) for name, doc in summaries(golden_campaign).items()}


@pytest.fixture(scope="module")
def exact(update_golden) -> bool:
    """True on the platform the goldens were recorded on: then everything must be bit-exact."""
    if update_golden or not PLATFORM.is_file():
        return True
    return not fingerprint_differences(json.loads(PLATFORM.read_text()))


@pytest.mark.parametrize("name", GOLDEN_FILES)
def test_output_matches_golden(name, actual, exact, update_golden):
    doc = actual[name]
    path = GOLDEN / name
    if update_golden:
        write_golden(name, doc)
        assert normalise(json.loads(path.read_text())) == doc
        return
    assert path.is_file(), f"{path} is missing. {HINT}"
    golden = json.loads(path.read_text())
    rtol, atol = TOLERANCES[stage_of(name)]
    diffs = [f"<top>: key '{k}' missing" for k in sorted(golden.keys() - doc.keys())]
    diffs += [f"<top>: unexpected key '{k}'" for k in sorted(doc.keys() - golden.keys())]
    for entry in sorted(golden.keys() & doc.keys()):    # each with its own tolerance (tolerance_of)
        entry_rtol, entry_atol = tolerance_of(name, entry)
        diffs += compare(golden[entry], doc[entry], exact=exact, rtol=entry_rtol, atol=entry_atol, path=entry)
    mode = "bit-exact (recording platform)" if exact else f"rtol {rtol:g}, atol {atol:g} (another platform)"
    shown = "\n  ".join(diffs[:40]) + (f"\n  ... and {len(diffs) - 40} more" if len(diffs) > 40 else "")
    assert not diffs, f"{name} differs from the golden file, compared {mode}:\n  {shown}\n{HINT}"


def test_recording_platform(update_golden):
    """Digests are compared only where the goldens were recorded; elsewhere this says why not."""
    if update_golden:
        PLATFORM.write_text(dumps(platform_fingerprint()) + "\n")
        return
    assert PLATFORM.is_file(), f"{PLATFORM} is missing. {HINT}"
    diffs = fingerprint_differences(json.loads(PLATFORM.read_text()))
    if diffs:
        pytest.skip("goldens were recorded on another platform, so their digests were not compared and "
                    "numbers were compared with tolerances: " + "; ".join(diffs))


def test_the_golden_set_is_complete(actual, update_golden):
    """Every summary has its golden file and no golden file is left over (runs after the writes)."""
    assert sorted(actual) == sorted(GOLDEN_FILES)
    stored = sorted(p.relative_to(GOLDEN).as_posix() for p in GOLDEN.rglob("*.json") if p != PLATFORM)
    if update_golden:
        for name in set(stored) - set(GOLDEN_FILES):
            (GOLDEN / name).unlink()
        stored = sorted(set(stored) & set(GOLDEN_FILES))
    assert stored == sorted(GOLDEN_FILES), f"tests/golden/ holds files no test compares, or lacks some. {HINT}"


def test_golden_metrics_keep_the_studys_shape(actual):
    """What the golden metrics must say whatever their digits: every estimator scored per axis
    against tracker and truth, registration on the calibration run, not optimistic."""
    m = actual[f"{SCORED_RUN}/evaluation.json"]["metrics.json"]
    assert sorted(m["estimators"]) == ["complementary", "ekf", "fk", "rpd"]
    cal = actual["calibration.json"]
    assert all(c >= 0 for c in cal["compliance"]["rad_per_nm"])   # a spring, never negative (issue 14)
    assert m["registration"]["mode"] == "calibration-run" and m["optimistic"] is False
    assert m["registration"]["fitted_on"] == ["calibration_f100_r01"]
    for doc in m["estimators"].values():
        for block in ("axes", "truth"):
            assert sorted(doc[block]) == ["3d", "x", "y", "z"]
            for axis in doc[block].values():
                assert axis["rmse_m"] >= abs(axis["mean_m"]) - 1e-15
                assert axis["maxae_m"] >= axis["rmse_m"] - 1e-15


# --------------------------------------------------------------------------- the comparator itself

METRICS = {"rmse_m": 5.4321e-05, "rows": 2040, "label": "ekf", "file_sha256": "ab" * 32, "stats": [1.0, 2.5]}


@pytest.mark.parametrize("exact", [True, False])
def test_comparator_catches_real_changes_in_both_modes(exact):
    changed = dict(METRICS, rmse_m=METRICS["rmse_m"] * 1.001)
    assert compare(METRICS, changed, exact=exact, rtol=1e-6, atol=1e-12) == \
        [f"rmse_m: {changed['rmse_m']!r}, golden {METRICS['rmse_m']!r}"]
    assert compare(METRICS, dict(METRICS, rows=2041), exact=exact, rtol=1e-6, atol=0) == ["rows: 2041, golden 2040"]
    assert compare(METRICS, dict(METRICS, label="ekf2"), exact=exact, rtol=1e-6, atol=0) == \
        ["label: 'ekf2', golden 'ekf'"]
    missing = {k: v for k, v in METRICS.items() if k != "stats"}
    assert compare(METRICS, missing, exact=exact, rtol=1e-6, atol=0) == ["<top>: key 'stats' missing"]
    assert compare(METRICS, dict(METRICS, stats=[1.0]), exact=exact, rtol=1e-6, atol=0) == \
        ["stats: 1 items, golden has 2"]


def test_comparator_tolerates_last_bit_noise_only_across_platforms():
    noisy = dict(METRICS, rmse_m=METRICS["rmse_m"] * (1 + 1e-13), file_sha256="cd" * 32)
    assert compare(METRICS, noisy, exact=False, rtol=1e-6, atol=1e-12) == []
    assert sorted(compare(METRICS, noisy, exact=True, rtol=1e-6, atol=1e-12)) == [
        f"file_sha256: {'cd' * 32!r}, golden {'ab' * 32!r}", f"rmse_m: {noisy['rmse_m']!r}, golden 5.4321e-05"]
    # an int that became a float is a change of type, caught bit-exact
    assert compare({"n": 3}, {"n": 3.0}, exact=True, rtol=0, atol=0) == ["n: 3.0, golden 3"]


def test_comparator_skips_digests_wherever_they_sit_across_platforms():
    golden = {"metadata": {"source_sha256": {"raw/rtde.csv": "ab" * 32}, "schema": "robot"}}
    moved = {"metadata": {"source_sha256": {"raw/rtde.csv": "cd" * 32}, "schema": "robot"}}
    assert compare(golden, moved, exact=False, rtol=1e-9, atol=0) == []
    assert compare(golden, moved, exact=True, rtol=1e-9, atol=0) != []
    renamed = {"metadata": {"source_sha256": {"raw/rtde.csv": "ab" * 32}, "schema": "robots"}}
    assert compare(golden, renamed, exact=False, rtol=1e-9, atol=0) == ["metadata.schema: 'robots', golden 'robot'"]


def test_comparator_scales_a_columns_absolute_tolerance_with_its_magnitude():
    """A column whose mean is FP noise around zero: last bits there pass, a real shift does not."""
    golden = {"target_qdd_1": ["Float64", 0, 0, -2.5, 2.5, -3.19e-18]}
    assert compare(golden, {"target_qdd_1": ["Float64", 0, 0, -2.5, 2.5, 0.0]}, exact=False, rtol=1e-6, atol=0) == []
    shifted = {"target_qdd_1": ["Float64", 0, 0, -2.5, 2.5, 1e-4]}
    assert compare(golden, shifted, exact=False, rtol=1e-6, atol=0) == ["target_qdd_1[5]: 0.0001, golden -3.19e-18"]
    one_more_null = {"target_qdd_1": ["Float64", 1, 0, -2.5, 2.5, -3.19e-18]}
    assert compare(golden, one_more_null, exact=False, rtol=1e-6, atol=0) != []
    # the counts of a column never borrow its values' tolerance, nor the values its counts' scale
    assert compare({"c": ["Float64", 900, 0, 1e-5, 2e-5, 1.5e-5]}, {"c": ["Float64", 900, 0, 1e-5, 2e-5, 1.6e-5]},
                   exact=False, rtol=1e-6, atol=0) != []


def test_comparator_lets_a_fitted_quantity_move_by_a_fraction_of_its_own_sigma():
    golden = {"drift_ppm": 26.02456, "drift_sigma_ppm": 60.8, "offset_s": 0.7019911, "offset_sigma_s": 3.7e-4}
    platform_noise = dict(golden, drift_ppm=26.024374, offset_s=0.7019911 + 2e-9)    # 3e-6 sigma, 5e-6 sigma
    assert compare(golden, platform_noise, exact=False, rtol=1e-6, atol=1e-9) == []
    refit = dict(golden, drift_ppm=26.02456 + 0.1 * 60.8)                           # a tenth of a sigma: a real change
    assert compare(golden, refit, exact=False, rtol=1e-6, atol=1e-9) == [f"drift_ppm: {refit['drift_ppm']!r}, golden 26.02456"]
    assert compare(golden, platform_noise, exact=True, rtol=1e-6, atol=1e-9) != []


def test_comparator_unit_floors_pass_last_bits_of_small_results_only():
    golden = {"FV_m_s": 0.006669238831153335, "AT_m": 8.2e-05}
    assert compare(golden, dict(golden, FV_m_s=0.0066692388 + 4e-9), exact=False, rtol=1e-6, atol=1e-12) == []
    assert compare(golden, dict(golden, FV_m_s=0.0067), exact=False, rtol=1e-6, atol=1e-12) != []
    assert compare(golden, dict(golden, AT_m=8.2e-05 * (1 + 1e-4)), exact=False, rtol=1e-6, atol=1e-12) != []


def _scaled_copy(src, dest, column: str, factor: float):
    """``src`` with one column multiplied by ``factor``, its Parquet metadata kept."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    table = pq.read_table(src)
    i = table.schema.get_field_index(column)
    table = table.set_column(i, table.schema.field(i), pa.array(table.column(i).to_numpy() * factor))
    pq.write_table(table.replace_schema_metadata(pq.read_schema(src).metadata), dest)
    return dest


def test_a_deliberate_small_change_to_an_estimate_fails_in_either_mode(golden_campaign, exact, tmp_path):
    """The tolerances are not blind: on this numeric path the unchanged estimate passes and one
    changed by 1e-4 relative (about 40 um on a TCP 0.4 m from the base) fails."""
    golden = json.loads((GOLDEN / SCORED_RUN / "estimates.json").read_text())["ekf.parquet"]
    rtol, atol = TOLERANCES["estimates"]
    src = golden_campaign / SCORED_RUN / "estimates" / "ekf.parquet"
    assert compare(golden, normalise(table_summary(src)), exact=exact, rtol=rtol, atol=atol) == []
    changed = normalise(table_summary(_scaled_copy(src, tmp_path / "ekf.parquet", "x", 1 + 1e-4)))
    diffs = compare(golden, changed, exact=exact, rtol=rtol, atol=atol)
    assert any(d.startswith("columns.x[") for d in diffs), diffs
