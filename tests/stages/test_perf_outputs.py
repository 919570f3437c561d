"""Issue 17's report, disk and campaign outputs: indexed-colour figure PNGs, zstd Parquet with
byte-stream-split floats, the campaign summary's stage seconds and disk figures, and the
benchmarks' arithmetic (growth exponent, stage shares). No timing is asserted."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
from PIL import Image

from fusionctl.campaign.summary import Summary, disk_usage
from fusionctl.io.parquet import read_metadata, read_table, sink_table, write_table


def _figure_png() -> bytes:
    from fusionctl.report import drawing

    @drawing.report_style
    def draw():
        fig, axes = drawing.new_figure(4.0, 3.0)
        axes[0, 0].plot([0, 1, 2], [0, 1, 0], color="#d62728", lw=2)
        axes[0, 0].set_title("a title")
        return drawing.encode_png(fig)

    return draw()


def test_figure_png_is_indexed_with_an_exactly_white_background():
    png = _figure_png()
    im = Image.open(io.BytesIO(png))
    assert im.mode == "P"
    assert len(im.getpalette()) // 3 <= 256
    rgb = np.asarray(im.convert("RGB"))
    assert rgb.shape == (330, 440, 3)          # 4 x 3 in at 110 dpi
    assert tuple(rgb[0, 0]) == (255, 255, 255)
    assert (rgb == 255).all(axis=2).mean() > 0.8    # the background stays white, not light grey
    # the red line survives the palette: some pixel within a few levels of #d62728
    red = np.array([0xd6, 0x27, 0x28])
    assert (np.abs(rgb.astype(int) - red).max(axis=2) <= 8).any()


def test_figure_png_is_deterministic():
    assert _figure_png() == _figure_png()


def _frame() -> pl.DataFrame:
    n = 1000
    t = np.arange(n, dtype=np.int64) * 2_000_000
    return pl.DataFrame({"t_ns": t, "x": np.sin(t * 1e-9), "flag": np.arange(n) % 2 == 0,
                         "name": ["a", "b"] * (n // 2)})


def _encodings(path: Path) -> dict[str, tuple[str, set[str]]]:
    md = pq.ParquetFile(path).metadata
    rg = md.row_group(0)
    return {rg.column(i).path_in_schema: (rg.column(i).compression, set(rg.column(i).encodings))
            for i in range(rg.num_columns)}


def test_write_table_is_zstd_with_byte_stream_split_floats_and_keeps_metadata(tmp_path):
    f = tmp_path / "t.parquet"
    df = _frame()
    write_table(df, f, metadata={"stage": {"k": 1}})
    enc = _encodings(f)
    assert {c for c, _ in enc.values()} == {"ZSTD"}
    assert "BYTE_STREAM_SPLIT" in enc["x"][1]
    assert "BYTE_STREAM_SPLIT" not in enc["t_ns"][1]
    back, meta = read_table(f)
    assert back.equals(df)
    assert pl.scan_parquet(f).collect().equals(df)
    assert meta["stage"] == {"k": 1} and "version" in meta


def test_sink_table_is_zstd(tmp_path):
    f = tmp_path / "s.parquet"
    df = _frame()
    sink_table(df.lazy(), f, metadata={"stage": "x"})
    assert {c for c, _ in _encodings(f).values()} == {"ZSTD"}
    assert pl.read_parquet(f).equals(df)
    assert read_metadata(f)["stage"] == "x"


def _run_dir(root: Path, name: str, raw: int, derived: dict[str, int], inputs: int) -> Path:
    d = root / name
    (d / "raw").mkdir(parents=True)
    (d / "raw" / "rtde.csv").write_bytes(b"r" * raw)
    (d / "run.toml").write_bytes(b"t" * inputs)
    (d / "truth.parquet").write_bytes(b"u" * inputs)
    for rel, n in derived.items():
        (d / rel).parent.mkdir(parents=True, exist_ok=True)
        (d / rel).write_bytes(b"d" * n)
    return d


def test_summary_reports_stage_seconds_and_disk(tmp_path):
    a = _run_dir(tmp_path, "a", 1000, {"aligned/robot.parquet": 300, "report/index.html": 200}, 7)
    b = _run_dir(tmp_path, "b", 3000, {"streams/robot.parquet": 1000}, 11)
    (tmp_path / "campaign.json").write_bytes(b"c" * 5)
    runs = {"a": {"dir": str(a), "stages": {"ingest": {"status": "computed", "elapsed_s": 1.5},
                                            "estimate-ekf": {"status": "computed", "elapsed_s": 0.25},
                                            "report": {"status": "skipped", "elapsed_s": 0.0}}},
            "b": {"dir": str(b), "stages": {"ingest": {"status": "computed", "elapsed_s": 2.0},
                                            "report": {"status": "computed", "elapsed_s": 0.5}}}}
    s = Summary(pipeline="p", root=tmp_path, runs=runs,
                campaign={"campaign-report": {"status": "computed", "elapsed_s": 0.75}}, failed=[],
                elapsed_s=5.0, computed_stages=5, skipped_stages=1, blocked_stages=0)
    assert s.stage_seconds() == {"campaign-report": 0.75, "estimate-ekf": 0.25, "ingest": 3.5, "report": 0.5}
    doc = json.loads(json.dumps(s.to_json()))
    assert doc["stage_seconds"] == s.stage_seconds()
    assert doc["disk"] == {"root_bytes": 1000 + 500 + 14 + 3000 + 1000 + 22 + 5, "raw_bytes": 4000,
                           "derived_bytes": 1500, "derived_over_raw": 0.375}


def test_disk_usage_without_runs_has_no_ratio(tmp_path):
    assert disk_usage(tmp_path, {}) == {"root_bytes": 0, "raw_bytes": 0, "derived_bytes": 0,
                                        "derived_over_raw": None}


def test_scale_growth_exponent():
    from fusionctl.bench.scale import _exponent

    assert _exponent([1, 4, 16], [3.0, 12.0, 48.0]) == 1.0
    assert _exponent([1, 10, 60], [1.0, 100.0, 3600.0]) == 2.0
    assert _exponent([1, 4, 16], [5.0, 5.0, 5.0]) == 0.0
    assert _exponent([1, 4], [0.0, 1.0]) is None


def test_campaign_bench_groups_estimators_in_the_shares():
    from fusionctl.bench.campaign import _shares

    shares = _shares({"ingest": 2.0, "estimate-rpd": 1.0, "estimate-ekf": 3.0, "report": 4.0})
    assert shares == {"estimators": 40.0, "report": 40.0, "ingest": 20.0}


def test_ingest_bench_profile_points_name_functions_that_exist():
    # the profile wraps each (module, attribute) for the duration of an ingest: a renamed
    # function must fail here, not in the middle of `fusionctl bench ingest`
    import importlib

    from fusionctl.bench.ingest import PROFILE_POINTS

    for category, module, attr in PROFILE_POINTS:
        owner = importlib.import_module(module)
        *path, name = attr.split(".")
        for part in path:
            owner = getattr(owner, part)
        assert callable(owner.__dict__.get(name)), (category, module, attr)
