"""schemas/*.toml: the registry, validation on read and write, and `fusionctl schema`."""

from __future__ import annotations

import json
from importlib import resources

import polars as pl
import pytest
from click.testing import CliRunner

from fusionctl.cli import cli
from fusionctl.errors import ConfigError, SchemaError
from fusionctl.io import schemas
from fusionctl.io.parquet import read_table, write_table


def test_shipped_in_the_package():
    folder = resources.files("fusionctl") / "schemas"
    names = sorted(p.name for p in folder.iterdir() if p.name.endswith(".toml"))
    assert {"robot.toml", "imu.toml", "optical.toml", "tracker.toml", "estimate.toml", "truth.toml",
            "resampled.toml"} <= set(names)
    assert schemas.names() == tuple(n[:-5] for n in names)


def test_expansion_and_units():
    robot = schemas.get("robot")
    assert robot.required == ["t_ns", *(f"actual_q_{i}" for i in range(6))]
    assert robot.units_of(["actual_TCP_pose_2", "actual_TCP_pose_5", "target_moment_1", "nope"]) == {
        "actual_TCP_pose_2": "m", "actual_TCP_pose_5": "rad", "target_moment_1": "N m"}
    imu = schemas.get("imu")
    assert [c.name for c in imu.columns if c.name.startswith("quat")] == ["quat_w", "quat_x", "quat_y", "quat_z"]
    assert schemas.get("resampled").units_of(["imu.gyr_z", "tracker.x", "robot.gap"]) == {
        "imu.gyr_z": "rad/s", "tracker.x": "m"}


def _tracker(**over):
    cols = {"t_ns": pl.Series([1, 2, 3], dtype=pl.Int64), "x": [1.0, None, 3.0], "y": [1.0, None, 3.0],
            "z": [1.0, None, 3.0]}
    cols.update(over)
    return pl.DataFrame(cols)


def test_validate_accepts_and_rejects():
    assert schemas.validate(_tracker(), "tracker").name == "tracker"
    with pytest.raises(SchemaError) as exc:
        schemas.validate(_tracker().drop("z"), "tracker", where="f.parquet")
    assert exc.value.column == "z" and exc.value.file == "f.parquet"
    with pytest.raises(SchemaError, match="Did you mean 'x'"):
        schemas.validate(_tracker().with_columns(pl.lit(1.0).alias("xx")), "tracker")
    with pytest.raises(SchemaError, match="type Float32"):
        schemas.validate(_tracker(x=pl.Series([1.0, 2.0, 3.0], dtype=pl.Float32)), "tracker")
    with pytest.raises(SchemaError) as exc:
        schemas.validate(_tracker(t_ns=pl.Series([1, 3, 3], dtype=pl.Int64)), "tracker")
    assert exc.value.column == "t_ns" and "strictly increasing at row 2" in exc.value.message
    assert exc.value.time_s == pytest.approx(3e-9)
    with pytest.raises(SchemaError, match="NaN value in row 1"):
        schemas.validate(_tracker(y=[1.0, float("nan"), 3.0]), "tracker")


def test_required_not_null_and_require_any():
    df = pl.DataFrame({"t_ns": pl.Series([1, 2], dtype=pl.Int64), "packet_counter": pl.Series([1, 2], dtype=pl.Int64)})
    with pytest.raises(SchemaError, match="at least one complete column group"):
        schemas.validate(df, "imu")
    ok = df.with_columns(acc_x=pl.lit(0.0), acc_y=pl.lit(0.0), acc_z=pl.lit(9.8))
    schemas.validate(ok, "imu")
    with pytest.raises(SchemaError, match="null value in row 1"):
        schemas.validate(ok.with_columns(packet_counter=pl.Series([1, None], dtype=pl.Int64)), "imu")


def test_extra_columns_of_the_robot_must_be_numeric():
    df = pl.DataFrame({"t_ns": pl.Series([1, 2], dtype=pl.Int64),
                       **{f"actual_q_{i}": [0.0, 0.1] for i in range(6)}, "payload": [1.0, 1.0]})
    schemas.validate(df, "robot")
    with pytest.raises(SchemaError, match="allows float64, int64"):
        schemas.validate(df.with_columns(note=pl.lit("x")), "robot")


def test_enforced_on_write_and_read(tmp_path):
    with pytest.raises(SchemaError):
        write_table(_tracker().drop("x"), tmp_path / "t.parquet", schema="tracker")
    assert not (tmp_path / "t.parquet").exists()
    write_table(_tracker(), tmp_path / "t.parquet", schema="tracker")
    df, meta = read_table(tmp_path / "t.parquet", schema="tracker")
    assert meta["schema"] == "tracker" and meta["units"] == {"t_ns": "ns", "x": "m", "y": "m", "z": "m"}
    write_table(_tracker().drop("z"), tmp_path / "u.parquet")            # no schema: not checked
    with pytest.raises(SchemaError):
        read_table(tmp_path / "u.parquet", schema="tracker")


def test_validate_parquet_without_loading(tmp_path):
    p = tmp_path / "t.parquet"
    _tracker(t_ns=pl.Series([1, 5, 4], dtype=pl.Int64)).write_parquet(p)
    with pytest.raises(SchemaError) as exc:
        schemas.validate_parquet(p, "tracker")
    assert exc.value.column == "t_ns"


def test_validate_parquet_values_false_leaves_the_value_rules_to_the_writer(tmp_path):
    p = tmp_path / "t.parquet"
    _tracker(t_ns=pl.Series([1, 5, 4], dtype=pl.Int64)).write_parquet(p)
    assert schemas.validate_parquet(p, "tracker", values=False).name == "tracker"     # order not read
    _tracker(t_ns=pl.Series([1, None, 4], dtype=pl.Int64)).write_parquet(p)
    with pytest.raises(SchemaError) as exc:           # nulls still seen (from the statistics)
        schemas.validate_parquet(p, "tracker", values=False)
    assert exc.value.column == "t_ns"
    _tracker().drop("x").write_parquet(p)
    with pytest.raises(SchemaError):                  # and the names and types
        schemas.validate_parquet(p, "tracker", values=False)


def test_bad_schema_text():
    with pytest.raises(ConfigError, match="unknown column type 'float'"):
        schemas.parse('name = "x"\nversion = 1\n[[columns]]\nname = "a"\ntype = "float"\n')
    with pytest.raises(ConfigError) as exc:
        schemas.parse('name = "x"\nversion = 1\n[[columns]]\nname = "a"\ntype = "int64"\nunits = "m"\n')
    assert "Did you mean 'unit'" in exc.value.message


def test_cli_lists_and_prints():
    r = CliRunner().invoke(cli, ["schema"])
    assert r.exit_code == 0
    tables = r.output.split("JSON outputs")[0].splitlines()[1:]      # then the JSON Schemas (test_json_schemas.py)
    assert [ln.split()[0] for ln in tables] == list(schemas.names())
    r = CliRunner().invoke(cli, ["schema", "optical"])
    assert r.exit_code == 0
    line = next(ln for ln in r.output.splitlines() if ln.strip().startswith("velocity_1"))
    assert line.split()[:3] == ["velocity_1", "float64", "m/s"]
    r = CliRunner().invoke(cli, ["schema", "robot", "--json"])
    doc = json.loads(r.output)
    assert doc["extra_columns"] is True and doc["columns"][0]["name"] == "t_ns"
    r = CliRunner().invoke(cli, ["schema", "--json"])
    assert [d["name"] for d in json.loads(r.output)] == list(schemas.names())
    r = CliRunner().invoke(cli, ["schema", "trackr"])
    assert r.exit_code == 2 and "Did you mean 'tracker'" in r.stderr


def test_write_batches_checks_and_is_atomic(tmp_path):
    import pyarrow as pa

    from fusionctl.io.parquet import write_batches

    good = [pa.table({"t_ns": pa.array([1, 2], pa.int64()), "x": [1.0, 2.0], "y": [0.0, 0.0], "z": [0.0, 0.0]}),
            pa.table({"t_ns": pa.array([3, 4], pa.int64()), "x": [3.0, None], "y": [0.0, None], "z": [0.0, None]})]
    write_batches(iter(good), tmp_path / "t.parquet", schema="tracker", metadata={"note": "x"})
    df, meta = read_table(tmp_path / "t.parquet", schema="tracker")
    assert df["x"].to_list() == [1.0, 2.0, 3.0, None] and meta["note"] == "x" and meta["units"]["x"] == "m"
    bad = [good[0], pa.table({"t_ns": pa.array([2, 5], pa.int64()), "x": [1.0, 1.0], "y": [0.0, 0.0],
                              "z": [0.0, 0.0]})]
    with pytest.raises(SchemaError) as exc:
        write_batches(iter(bad), tmp_path / "u.parquet", schema="tracker")
    assert exc.value.column == "t_ns" and exc.value.file == str(tmp_path / "u.parquet")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.parquet"]
