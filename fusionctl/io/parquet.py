"""Parquet tables with fusionctl's key/value metadata, written atomically and deterministically.

Metadata keys (DESIGN.md): ``fusionctl.schema``, ``fusionctl.schema_version``,
``fusionctl.units`` (JSON), ``fusionctl.source_sha256`` (JSON), ``fusionctl.version``,
``fusionctl.config_hash``, plus any stage-specific ``fusionctl.*`` key. Values that are
not strings are stored as JSON. No wall-clock time is ever written, so the same input
gives byte-identical files.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from fusionctl import __version__
from fusionctl.errors import DataError
from fusionctl.io.atomic import atomic_path, flushing

PREFIX = "fusionctl."
ZSTD_LEVEL = 3
ROW_GROUP_ROWS = 131_072   # ~4 min at 500 Hz per group: one group for a run, bounded memory for an hour
# (codec, level) of ``sink_table``: zstd, not lz4: a simulated run's robot table is 15 % smaller,
# and no slower to write
SINK_COMPRESSION: tuple[str, int | None] = ("zstd", ZSTD_LEVEL)


def _writer_options(schema: pa.Schema) -> dict[str, Any]:
    """pyarrow Parquet writer options: zstd; float columns byte-stream-split and without a
    dictionary (measured on a simulated run: a fifth to a third fewer bytes than plain
    dictionary + zstd, and faster), dictionaries for the rest (strings, flags, integers)."""
    floats = [f.name for f in schema if pa.types.is_floating(f.type)]
    others = [f.name for f in schema if not pa.types.is_floating(f.type)]
    return {"compression": "zstd", "compression_level": ZSTD_LEVEL, "use_dictionary": others,
            "use_byte_stream_split": floats or False, "write_statistics": True, "store_schema": True}


def _encode(meta: Mapping[str, Any]) -> dict[str, str]:
    return {f"{PREFIX}{k}": (v if isinstance(v, str) else json.dumps(v, sort_keys=True))
            for k, v in sorted(meta.items())}


def write_table(df: pl.DataFrame, path: str | Path, *, schema: str | None = None,
                metadata: Mapping[str, Any] | None = None) -> None:
    """Write ``df`` to ``path`` atomically with metadata; validated first when ``schema`` is named."""
    meta: dict[str, Any] = {"version": __version__}
    if schema is not None:
        from fusionctl.io import schemas  # the schema registry (schemas/*.toml)

        spec = schemas.validate(df, schema, where=str(path))
        meta["schema"] = spec.name
        meta["schema_version"] = spec.version
        meta["units"] = spec.units_of(df.columns)
    meta.update(metadata or {})
    table = df.to_arrow()
    kv = {k.encode(): v.encode() for k, v in _encode(meta).items()}
    table = table.replace_schema_metadata(kv)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, row_group_size=ROW_GROUP_ROWS, **_writer_options(table.schema))


def sink_table(lf: pl.LazyFrame, path: str | Path, *, schema: str | None = None,
               metadata: Mapping[str, Any] | Callable[[], Mapping[str, Any]] | None = None,
               on_error: Callable[[Exception], Exception] | None = None,
               check: Callable[[Path], None] | None = None, values_checked: bool = False,
               compression: tuple[str, int | None] = SINK_COMPRESSION) -> None:
    """Stream ``lf`` into ``path`` atomically, in constant memory, with the same metadata as
    ``write_table``. ``metadata`` may be a function, called once the data is written (so it
    can hold figures computed alongside). With ``schema`` the column names and types are
    checked before writing and the values (nulls, NaN, order) in the file before it is
    renamed into place. ``compression`` is polars' (codec, level; None: the codec's default),
    with polars' own encodings. A polars error while
    streaming becomes ``on_error(exc)``; ``check(written)`` runs on the written temporary
    file before the rename (raise to abandon it); ``values_checked``: ``check`` enforces the
    schema's value rules (finite, monotonic) itself, so the schema check reads no column again."""
    from fusionctl.io import schemas

    spec = None
    columns = list(lf.collect_schema().names())
    if schema is not None:
        spec = schemas.get(schema)
        spec.check_columns(lf.collect_schema(), where=str(path))

    def kv(_ctx: Any = None) -> dict[str, str]:
        meta: dict[str, Any] = {"version": __version__}
        if spec is not None:
            meta.update(schema=spec.name, schema_version=spec.version, units=spec.units_of(columns))
        meta.update((metadata() if callable(metadata) else metadata) or {})
        return _encode(meta)

    with atomic_path(path) as tmp, flushing(tmp):     # its pages go to disk while it is written and checked
        try:
            codec, level = compression
            lf.sink_parquet(tmp, compression=codec, compression_level=level, statistics=True,
                            row_group_size=ROW_GROUP_ROWS, metadata=kv)
        except pl.exceptions.PolarsError as exc:
            if on_error is None:
                raise DataError(f"cannot write table: {exc}", file=path) from None
            raise on_error(exc) from None
        if check is not None:
            check(tmp)
        if spec is not None:
            _validate_as(tmp, spec.name, path, values=not (values_checked and check is not None))


def _validate_as(tmp: Path, schema: str, path: str | Path, *, values: bool = True) -> None:
    """Check the written temporary ``tmp`` against ``schema`` (``values``: as validate_parquet);
    errors name the final ``path``."""
    from fusionctl.io import schemas

    try:
        schemas.validate_parquet(tmp, schema, values=values)
    except DataError as exc:
        raise type(exc)(exc.message, file=path, line=exc.line, column=exc.column, time_s=exc.time_s) from None


def write_batches(batches: Iterable[pa.Table], path: str | Path, *, schema: str | None = None,
                  metadata: Mapping[str, Any] | None = None) -> None:
    """Write a sequence of Arrow tables (same columns; each becomes row groups) to ``path``
    atomically, in the memory of one batch, with the metadata of ``write_table``; with
    ``schema`` the names and types are checked first and the values in the file before it
    is renamed into place."""
    from fusionctl.io import schemas

    it = iter(batches)
    first = next(it)
    spec = None
    meta: dict[str, Any] = {"version": __version__}
    if schema is not None:
        spec = schemas.get(schema)
        spec.check_columns(pl.from_arrow(first.slice(0, 0)).schema, where=str(path))   # (no pandas import)
        meta.update(schema=spec.name, schema_version=spec.version, units=spec.units_of(first.column_names))
    meta.update(metadata or {})
    arrow_schema = first.schema.with_metadata({k.encode(): v.encode() for k, v in _encode(meta).items()})
    with atomic_path(path) as tmp:
        with pq.ParquetWriter(tmp, arrow_schema, **_writer_options(arrow_schema)) as writer:
            writer.write_table(first.replace_schema_metadata(arrow_schema.metadata))
            for batch in it:
                writer.write_table(batch.replace_schema_metadata(arrow_schema.metadata))
        if spec is not None:
            _validate_as(tmp, spec.name, path)


def read_table(path: str | Path, *, schema: str | None = None,
               columns: list[str] | None = None) -> tuple[pl.DataFrame, dict[str, Any]]:
    """Read a table and its decoded ``fusionctl.*`` metadata; validated when ``schema`` is named."""
    path = Path(path)
    if not path.is_file():
        raise DataError("file not found", file=path)
    try:
        table = pq.read_table(path, columns=columns)
    except (pa.ArrowInvalid, OSError) as exc:
        raise DataError(f"not a readable Parquet file ({exc})", file=path) from None
    df = pl.from_arrow(table)
    if isinstance(df, pl.Series):
        df = df.to_frame()
    if schema is not None:
        from fusionctl.io import schemas

        schemas.validate(df, schema, where=str(path))
    return df, read_metadata(path)


def read_metadata(path: str | Path, raw: Mapping[bytes, bytes] | None = None) -> dict[str, Any]:
    """The ``fusionctl.*`` key/value metadata of a Parquet file, JSON values decoded.

    Read from the file footer by default, which holds it whether pyarrow or polars wrote it.
    """
    if raw is None:
        raw = pq.read_metadata(path).metadata or {}
    out: dict[str, Any] = {}
    for k, v in raw.items():
        key = k.decode()
        if not key.startswith(PREFIX):
            continue
        text = v.decode()
        try:
            out[key[len(PREFIX):]] = json.loads(text)
        except json.JSONDecodeError:
            out[key[len(PREFIX):]] = text
    return out
