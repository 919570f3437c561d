"""The table schemas of ``schemas/*.toml``: load, validate on read and on write, describe.

A schema file is data: ``name``, ``version``, ``description``, ``extra_columns`` (are columns
beyond the listed ones allowed, and of which ``extra_types``), optional ``require_any``
(groups of which at least one must be complete) and ``[[columns]]`` entries with ``name``,
``type`` (int64, float64, string, bool), ``unit``, ``required``, ``nullable`` (default:
not for required columns), ``finite`` (no NaN or inf), ``monotonic`` ("strict" or
"increasing") and ``description``. A ``name`` with ``{i}`` expands over ``count = n``
(0..n-1) or ``index = [...]``; ``unit`` may then be one unit per element.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import polars as pl

from fusionctl.errors import ConfigError, SchemaError, nearest, unknown_choice

TYPES: dict[str, pl.DataType] = {
    "int64": pl.Int64(), "float64": pl.Float64(), "string": pl.String(), "bool": pl.Boolean(),
}
_COLUMN_KEYS = {"name", "type", "unit", "required", "nullable", "finite", "monotonic",
                "description", "count", "index"}
_TOP_KEYS = {"name", "version", "description", "extra_columns", "extra_types", "require_any",
             "units_from_prefix", "columns"}


@dataclass(frozen=True)
class Column:
    """One column of a schema (after ``{i}`` expansion)."""

    name: str
    type: str
    unit: str
    required: bool = False
    nullable: bool = True
    finite: bool = False
    monotonic: str = ""          # "", "increasing" or "strict"
    description: str = ""
    family: str = field(default="", compare=False, repr=False)   # the schema's name with {i}, if any

    @property
    def dtype(self) -> pl.DataType:
        return TYPES[self.type]


@dataclass(frozen=True)
class Schema:
    """A table schema. ``validate`` checks a DataFrame against it."""

    name: str
    version: int
    description: str
    columns: tuple[Column, ...]
    extra_columns: bool = False
    extra_types: tuple[str, ...] = ()
    require_any: tuple[tuple[str, ...], ...] = ()
    units_from_prefix: bool = False
    file: str = ""
    _by_name: dict[str, Column] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._by_name.update({c.name: c for c in self.columns})

    def column(self, name: str) -> Column | None:
        return self._by_name.get(name)

    def family(self, pattern: str) -> tuple[str, ...]:
        """The column names a ``{i}`` entry expands to, in schema order: ``family("actual_q_{i}")``
        is ``("actual_q_0", ..., "actual_q_5")``. ConfigError when the schema has no such entry."""
        names = tuple(c.name for c in self.columns if c.family == pattern)
        if not names:
            families = sorted({c.family for c in self.columns if c.family})
            raise unknown_choice(f"column family of schema '{self.name}'", pattern, families, file=self.file)
        return names

    @property
    def required(self) -> list[str]:
        return [c.name for c in self.columns if c.required]

    def units_of(self, columns: Iterable[str]) -> dict[str, str]:
        """Unit of each of ``columns`` known to this schema (or, for ``<stream>.<col>``
        columns of a view, to the stream's schema); unknown extra columns are left out."""
        out = {}
        for name in columns:
            col = self.column(name)
            if col is not None:
                out[name] = col.unit
            elif self.units_from_prefix and "." in name:
                prefix, rest = name.split(".", 1)
                if prefix in names() and rest != "gap":
                    inner = get(prefix).column(rest)
                    if inner is not None:
                        out[name] = inner.unit
        return out

    def validate(self, df: pl.DataFrame, *, where: str | None = None) -> "Schema":
        """Check names, types and values of ``df``; SchemaError naming the column (and time)."""
        self.check_columns(df.schema, where=where)
        for col in self.columns:
            if col.name in df.columns:
                _check_values(df, col, where, self.name)
        return self

    def check_columns(self, schema: Mapping[str, pl.DataType], *, where: str | None = None) -> None:
        """Check column names and types only (for tables streamed to disk)."""
        names_ = list(schema)
        for name in self.required:
            if name not in schema:
                raise SchemaError(f"missing required column of table '{self.name}'", file=where, column=name)
        if self.require_any and not any(all(c in schema for c in g) for g in self.require_any):
            groups = "; ".join(", ".join(g) for g in self.require_any)
            raise SchemaError(f"table '{self.name}' needs at least one complete column group of: {groups}",
                              file=where)
        known = [c.name for c in self.columns]
        for name, dtype in schema.items():
            col = self.column(name)
            if col is None:
                if not self.extra_columns:
                    hint = nearest(name, known)
                    tip = f" Did you mean '{hint}'?" if hint else ""
                    raise SchemaError(f"column not in schema '{self.name}' (schemas/{self.name}.toml).{tip}",
                                      file=where, column=name)
                if self.extra_types and not any(dtype == TYPES[t] for t in self.extra_types):
                    raise SchemaError(f"extra column has type {dtype}; schema '{self.name}' allows "
                                      f"{', '.join(self.extra_types)}", file=where, column=name)
            elif dtype != col.dtype and not (dtype == pl.Null and col.nullable):
                raise SchemaError(f"column has type {dtype}, schema '{self.name}' says {col.type}",
                                  file=where, column=name)
        if len(set(names_)) != len(names_):
            dup = next(n for n in names_ if names_.count(n) > 1)
            raise SchemaError("duplicate column", file=where, column=dup)

    def describe(self) -> dict[str, Any]:
        """A JSON-serialisable description (what ``fusionctl schema --json`` prints)."""
        return {
            "name": self.name, "version": self.version, "description": self.description,
            "extra_columns": self.extra_columns, "extra_types": list(self.extra_types),
            "require_any": [list(g) for g in self.require_any],
            "columns": [{"name": c.name, "type": c.type, "unit": c.unit, "required": c.required,
                         "nullable": c.nullable, "finite": c.finite, "monotonic": c.monotonic,
                         "description": c.description} for c in self.columns],
        }


def _time_of(df: pl.DataFrame, row: int) -> float | None:
    if "t_ns" in df.columns and df.schema["t_ns"] == pl.Int64:
        t = df["t_ns"][row]
        return None if t is None else t * 1e-9
    return None


def _check_values(df: pl.DataFrame, col: Column, where: str | None, table: str) -> None:
    s = df[col.name]
    if not col.nullable and s.null_count():
        row = int(s.is_null().arg_max())
        raise SchemaError(f"null value in row {row} of table '{table}'", file=where, column=col.name,
                          time_s=_time_of(df, row))
    if col.finite and s.dtype == pl.Float64:
        bad = ~s.is_finite()
        bad = bad.fill_null(False)
        if bad.any():
            row = int(bad.arg_max())
            what = "NaN" if s[row] != s[row] else "infinite"
            raise SchemaError(f"{what} value in row {row} of table '{table}'", file=where,
                              column=col.name, time_s=_time_of(df, row))
    if col.monotonic and df.height > 1:
        d = s.diff().slice(1)
        bad = (d <= 0) if col.monotonic == "strict" else (d < 0)
        bad = bad.fill_null(False)
        if bad.any():
            row = int(bad.arg_max()) + 1
            how = "strictly increasing" if col.monotonic == "strict" else "non-decreasing"
            raise SchemaError(f"not {how} at row {row} of table '{table}' ({s[row - 1]} then {s[row]})",
                              file=where, column=col.name, time_s=_time_of(df, row))


# --- the registry -----------------------------------------------------------------------------

def _folder():
    return resources.files("fusionctl") / "schemas"


@cache
def names() -> tuple[str, ...]:
    """Names of the shipped schemas."""
    return tuple(sorted(p.name[:-5] for p in _folder().iterdir() if p.name.endswith(".toml")))


@cache
def get(name: str) -> Schema:
    """The schema ``name``; ConfigError naming the valid ones when unknown."""
    if name not in names():
        raise unknown_choice("schema", name, names())
    res = _folder() / f"{name}.toml"
    return parse(res.read_text(encoding="utf-8"), file=f"schemas/{name}.toml")


def column_family(schema: str, pattern: str) -> tuple[str, ...]:
    """The column names of schema ``schema``'s ``{i}`` entry ``pattern`` (the one source of
    names like ``actual_q_0..5``, ``q_0..5``, ``tcp_x..z``)."""
    return get(schema).family(pattern)


def validate(df: pl.DataFrame, name: str, *, where: str | None = None) -> Schema:
    """Validate ``df`` against schema ``name`` and return the schema (io.parquet calls this)."""
    return get(name).validate(df, where=where)


def parse(text: str, *, file: str = "<schema>") -> Schema:
    """Parse the TOML text of a schema file; ConfigError naming the file and key."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"invalid TOML: {exc}", file=file) from None
    for key in doc:
        if key not in _TOP_KEYS:
            raise unknown_choice("schema key", key, _TOP_KEYS, file=file)
    for key in ("name", "version", "columns"):
        if key not in doc:
            raise ConfigError("missing", file=file, key=key)
    columns: list[Column] = []
    for i, entry in enumerate(doc["columns"]):
        where = f"columns[{i}]"
        for key in entry:
            if key not in _COLUMN_KEYS:
                raise unknown_choice("column key", key, _COLUMN_KEYS, file=file, key=where)
        if entry.get("type") not in TYPES:
            raise unknown_choice("column type", str(entry.get("type")), TYPES, file=file, key=f"{where}.type")
        if entry.get("monotonic", "") not in ("", "increasing", "strict"):
            raise ConfigError("monotonic must be 'increasing' or 'strict'", file=file, key=f"{where}.monotonic")
        name = entry.get("name")
        if not isinstance(name, str) or not name:
            raise ConfigError("missing column name", file=file, key=f"{where}.name")
        if "count" in entry or "index" in entry:
            if "{i}" not in name:
                raise ConfigError("a column with count or index needs '{i}' in its name", file=file,
                                  key=f"{where}.name")
            labels = [str(k) for k in entry["index"]] if "index" in entry else [str(k) for k in range(entry["count"])]
        else:
            labels = [None]
        units = entry.get("unit", "")
        if isinstance(units, list) and len(units) != len(labels):
            raise ConfigError(f"expected {len(labels)} units", file=file, key=f"{where}.unit")
        required = bool(entry.get("required", False))
        for k, label in enumerate(labels):
            columns.append(Column(
                name=name if label is None else name.replace("{i}", label),
                type=entry["type"],
                unit=units[k] if isinstance(units, list) else str(units),
                required=required,
                nullable=bool(entry.get("nullable", not required)),
                finite=bool(entry.get("finite", False)),
                monotonic=entry.get("monotonic", ""),
                description=str(entry.get("description", "")),
                family="" if label is None else name,
            ))
    extra_types = tuple(doc.get("extra_types", ()))
    for t in extra_types:
        if t not in TYPES:
            raise unknown_choice("extra type", t, TYPES, file=file, key="extra_types")
    return Schema(name=doc["name"], version=int(doc["version"]), description=str(doc.get("description", "")),
                  columns=tuple(columns), extra_columns=bool(doc.get("extra_columns", False)),
                  extra_types=extra_types,
                  require_any=tuple(tuple(g) for g in doc.get("require_any", ())),
                  units_from_prefix=bool(doc.get("units_from_prefix", False)), file=file)


def validate_parquet(path: str | Path, name: str, *, values: bool = True) -> Schema:
    """Validate a Parquet file on disk without loading it whole: names and types from its
    schema, nulls from its column statistics, value rules (finite, monotonic) on the
    constrained columns only; ``values=False`` leaves the value rules to a writer that
    enforced them itself (then no column is read unless the statistics show nulls)."""
    import pyarrow.parquet as pq

    spec = get(name)
    where = str(path)
    pf = pq.ParquetFile(path)
    arrow = pf.schema_arrow
    # polars' reading of the file's schema, as pl.from_arrow(arrow.empty_table()) gives, without
    # the import of pandas that pyarrow's table construction makes (0.5 CPU-s in a fresh process)
    schema = pl.read_parquet_schema(path)
    spec.check_columns(schema, where=where)
    index = {name: i for i, name in enumerate(arrow.names)}
    check = []
    for col in spec.columns:
        if col.name not in index:
            continue
        if values and (col.finite or col.monotonic):
            check.append(col)
        elif not col.nullable:
            nulls = 0
            for rg in range(pf.metadata.num_row_groups):
                stats = pf.metadata.row_group(rg).column(index[col.name]).statistics
                nulls += stats.null_count if stats is not None and stats.has_null_count else 0
            if nulls or any(pf.metadata.row_group(rg).column(index[col.name]).statistics is None
                            for rg in range(pf.metadata.num_row_groups)):
                check.append(col)
    if check:
        cols = [c.name for c in check] + (["t_ns"] if "t_ns" in index and "t_ns" not in
                                           [c.name for c in check] else [])
        df = pl.read_parquet(path, columns=cols)
        for col in check:
            _check_values(df, col, where, spec.name)
    return spec


def describe_all() -> str:
    """All schemas as JSON text."""
    return json.dumps([get(n).describe() for n in names()], indent=2)
