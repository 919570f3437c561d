"""Shared pieces of the text-file readers: hashing, sniffing, and locating a bad cell.

Readers parse with polars first (the fast path) and only when that fails, or a check on
the parsed values fails, come back here to name the exact 1-based line of the raw file and
the column. Line numbers count every line of the file, the header included.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import polars as pl

from fusionctl.errors import DataError

HEAD_BYTES = 1 << 16


def sha256_of(path: str | Path) -> str:
    """SHA-256 of a file, or of a folder (ROS 2 bag): its files' relative names and contents."""
    path = Path(path)
    h = hashlib.sha256()
    if path.is_dir():
        for p in sorted(q for q in path.rglob("*") if q.is_file()):
            h.update(p.relative_to(path).as_posix().encode() + b"\0")
            with open(p, "rb") as fh:
                h.update(hashlib.file_digest(fh, "sha256").digest())
        return h.hexdigest()
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def read_head(path: str | Path, n: int = HEAD_BYTES) -> bytes:
    """The first ``n`` bytes; DataError for a missing or empty file."""
    path = Path(path)
    if not path.exists():
        raise DataError("file not found", file=path)
    if path.is_dir():
        raise DataError("is a folder, expected a file", file=path)
    with open(path, "rb") as fh:
        head = fh.read(n)
    if not head:
        raise DataError("file is empty", file=path)
    return head


def decode_text(path: str | Path, head: bytes) -> str:
    """``head`` as text; DataError naming the line and byte when the file is not text."""
    bad = head.find(b"\0")
    text = None
    if bad < 0:
        try:
            text = head.decode("utf-8")
        except UnicodeDecodeError as exc:
            # a multi-byte character cut by the end of the head is not an error
            if exc.start >= len(head) - 3 and exc.reason == "unexpected end of data":
                text = head[:exc.start].decode("utf-8")
            else:
                bad = exc.start
    if text is None:
        line = head.count(b"\n", 0, bad) + 1
        raise DataError(f"not a text file (byte 0x{head[bad]:02x} at offset {bad}); "
                        "expected a CSV/text export", file=path, line=line)
    return text


def head_lines(text: str, *, complete: bool) -> list[str]:
    """Lines of the head text without their line ends; the last one dropped when the head was cut."""
    lines = text.split("\n")
    if not complete or lines[-1] == "":
        lines = lines[:-1]
    return [ln.rstrip("\r") for ln in lines]


def ends_with_newline(path: str | Path) -> bool:
    with open(path, "rb") as fh:
        fh.seek(-1, 2)
        return fh.read(1) == b"\n"


def count_lines(path: str | Path) -> int:
    """Number of lines (a last line without a line break counts)."""
    n = 0
    last = b"\n"
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 24):
            n += chunk.count(b"\n")
            last = chunk[-1:]
    return n + (last != b"\n")


def check_complete(path: str | Path) -> None:
    """DataError when the last line has no line break: the file was cut off mid-write."""
    if not ends_with_newline(path):
        raise DataError("the last line has no line break: the file was cut off while being written "
                        "(delete the incomplete line or export again)", file=path, line=count_lines(path))


def sniff_delimiter(header: str, candidates: str = "\t;, ") -> str:
    """The delimiter of a header line: the first of ``candidates`` it contains."""
    for c in candidates:
        if c in header:
            return c
    return ","


_NUMBER = re.compile(r"^\s*[-+]?(\d+\.?\d*([eE][-+]?\d+)?|\.\d+([eE][-+]?\d+)?|nan|NaN|inf|Infinity)\s*$")


def find_field_count_error(path: str | Path, delimiter: str, n_fields: int, first_line: int) -> DataError | None:
    """The first line (1-based, from ``first_line``) whose number of fields is not ``n_fields``."""
    sep = delimiter.encode()
    with open(path, "rb") as fh:
        for lineno, raw in enumerate(fh, start=1):
            if lineno < first_line:
                continue
            line = raw.rstrip(b"\r\n")
            if not line.strip():
                continue
            n = line.count(sep) + 1
            if n != n_fields:
                return DataError(f"has {n} fields, the header has {n_fields}", file=path, line=lineno)
    return None


def cast_columns(df: pl.DataFrame, columns: Sequence[str], *, file: str | Path, first_line: int,
                 decimal_comma: bool = False) -> pl.DataFrame:
    """String ``columns`` of ``df`` (row i read from line ``first_line + i``) as float64.

    Empty cells become null, ``NaN``/``nan`` NaN; a cell that is not a number raises
    DataError naming its line and column.
    """
    out = []
    for name in columns:
        s = df[name]
        if s.dtype == pl.String:
            s = s.str.strip_chars().replace("", None)
            if decimal_comma:
                s = s.str.replace(",", ".", literal=True)
            f = s.cast(pl.Float64, strict=False)
            bad = f.is_null() & s.is_not_null()
            if bad.any():
                row = int(bad.arg_max())
                raise DataError(f"not a number: {s[row]!r}", file=file, line=first_line + row, column=name)
        else:
            f = s.cast(pl.Float64)
        out.append(f.alias(name))
    return pl.DataFrame(out)


def first_true(mask: pl.Series) -> int | None:
    mask = mask.fill_null(False)
    return int(mask.arg_max()) if mask.any() else None


def nan_run(s: pl.Series, start: int) -> int:
    """Length of the run of NaN/null values of ``s`` starting at row ``start``."""
    bad = (s.is_null() | s.is_nan()).slice(start).to_numpy()
    n = 0
    for v in bad:
        if not v:
            break
        n += 1
    return n


def check_finite(df: pl.DataFrame, columns: Sequence[str], *, file: str | Path, first_line: int,
                 what: str = "value") -> None:
    """DataError at the first NaN, infinite or empty cell of ``columns``, naming the line,
    column and the length of a run of missing values."""
    best: tuple[int, str] | None = None
    for c in columns:
        s = df[c]
        bad = s.is_null() | (~s.is_finite() if s.dtype == pl.Float64 else pl.Series([False] * len(s)))
        row = first_true(bad)
        if row is not None and (best is None or row < best[0]):
            best = (row, c)
    if best is not None:
        row, c = best
        value = df[c][row]
        if value is not None and value == value:          # +/- inf
            raise DataError(f"infinite {what} ({value})", file=file, line=first_line + row, column=c)
        n = nan_run(df[c], row)
        span = f" (a run of {n} rows, lines {first_line + row}-{first_line + row + n - 1})" if n > 1 else ""
        raise DataError(f"missing {what} (NaN or empty){span}", file=file, line=first_line + row, column=c)


def check_rate(t_ns, *, min_hz: float, max_hz: float, device: str, file: str | Path, column: str,
               hint: str) -> None:
    """DataError when the median sample interval gives a rate outside [min_hz, max_hz]: a
    time column in another unit than declared (ms read as s gives a 1000x lower rate)."""
    dt = np.diff(np.asarray(t_ns))
    if dt.size == 0:
        return
    med = float(np.median(dt)) * 1e-9
    rate = 1.0 / med if med > 0 else float("inf")
    if not min_hz <= rate <= max_hz:
        raise DataError(f"the median interval between samples is {med:.4g} s ({rate:.3g} Hz), outside the "
                        f"{min_hz:g}-{max_hz:g} Hz a {device} records at; {hint}", file=file, column=column)


def is_number(cell: str) -> bool:
    return bool(_NUMBER.match(cell))


# --- delimited text tables with a comment header -------------------------------------------------

class Delimited:
    """A delimited text table read as strings: ``raw`` row i is line ``first_line + i``."""

    def __init__(self, raw: pl.DataFrame, names: list[str], header_line: int | None,
                 first_line: int, delimiter: str, comments: list[str]) -> None:
        self.raw, self.names, self.header_line = raw, names, header_line
        self.first_line, self.delimiter, self.comments = first_line, delimiter, comments


def read_delimited(path: str | Path, *, comment: str = "#", delimiter: str | None = None,
                   header: bool | None = None, names: Sequence[str] | None = None,
                   collapse_spaces: bool = True, numeric: bool = False,
                   text_columns: Sequence[str] = (), first_column_text: bool = False) -> Delimited:
    """Read a table after its ``comment`` lines, all cells as strings, or with ``numeric``
    as float64 but ``text_columns`` (and the first column, with ``first_column_text``).

    ``delimiter`` None sniffs it from the first table line (tab, semicolon, comma, space;
    runs of spaces count as one unless ``collapse_spaces`` is false). ``header`` None: the
    first line is a header unless all its fields but the first are numbers. Raises DataError
    for empty, header-only, truncated or ragged files, naming the line. A numeric read that
    polars cannot parse falls back to strings, so that ``cast_columns`` can name the bad
    cell's line and column.
    """
    path = Path(path)
    head = read_head(path)
    lines = head_lines(decode_text(path, head), complete=len(head) < HEAD_BYTES)
    skip = 0
    comments = []
    while skip < len(lines) and (lines[skip].startswith(comment) or not lines[skip].strip()):
        comments.append(lines[skip])
        skip += 1
    if skip >= len(lines):
        raise DataError("no table after the comment lines", file=path, line=skip + 1)
    first = lines[skip]
    delim = delimiter or sniff_delimiter(first)
    whitespace = delim == " " and collapse_spaces
    fields = first.split() if whitespace else [f.strip() for f in first.split(delim)]
    if header is None:
        header = not all(is_number(f) for f in fields[1:]) or len(fields) == 1
    if header:
        col_names = list(fields)
    else:
        col_names = list(names) if names else [f"column_{i + 1}" for i in range(len(fields))]
    if len(col_names) != len(fields):
        raise DataError(f"{len(fields)} fields but {len(col_names)} column names", file=path, line=skip + 1)
    twice = next((n for i, n in enumerate(col_names) if n in col_names[:i]), None)
    if twice is not None:
        raise DataError(f"column '{twice}' appears twice in the header", file=path, line=skip + 1)
    check_complete(path)
    first_line = skip + (2 if header else 1)
    text = set(text_columns) | ({col_names[0]} if first_column_text else set())
    typed = None
    if numeric and not whitespace:
        try:
            typed = pl.read_csv(path, separator=delim, skip_lines=first_line - 1, has_header=False,
                                schema={n: pl.String if n in text else pl.Float64 for n in col_names},
                                quote_char=None)
        except pl.exceptions.PolarsError:
            typed = None      # the careful, string read below names what is wrong
    if typed is not None:
        raw = typed
    elif whitespace:
        raw = _read_whitespace(path, first_line, col_names)
    else:
        try:
            raw = pl.read_csv(path, separator=delim, skip_lines=first_line - 1, has_header=False,
                              new_columns=col_names, infer_schema=False, quote_char=None,
                              encoding="utf8-lossy")
        except pl.exceptions.NoDataError:
            raw = pl.DataFrame({n: [] for n in col_names}, schema={n: pl.String for n in col_names})
        except pl.exceptions.PolarsError as exc:
            err = find_field_count_error(path, delim, len(col_names), first_line)
            raise err or DataError(f"cannot parse the file: {str(exc).splitlines()[0]}", file=path) from None
        if raw.width != len(col_names):
            err = find_field_count_error(path, delim, len(col_names), first_line)
            raise err or DataError("rows have more fields than the header", file=path)
    blank = [pl.col(c).is_null() | (pl.col(c).str.strip_chars() == "") if raw.schema[c] == pl.String
             else pl.col(c).is_null() for c in raw.columns]
    empty = raw.select(pl.all_horizontal(blank)).to_series() if raw.height else pl.Series([], dtype=pl.Boolean)
    n = raw.height
    while n and empty[n - 1]:
        n -= 1
    raw = raw.head(n)
    if raw.height == 0:
        raise DataError("has a header but no data rows", file=path, line=first_line)
    if empty.head(n).any():
        raise DataError("empty line", file=path, line=first_line + int(empty.head(n).arg_max()))
    return Delimited(raw, col_names, skip + 1 if header else None, first_line, delim, comments)


def _read_whitespace(path: Path, first_line: int, names: list[str]) -> pl.DataFrame:
    """Whitespace-separated rows (runs of blanks are one separator)."""
    rows: list[list[str]] = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            if lineno < first_line:
                continue
            parts = line.split()
            if parts and len(parts) != len(names):
                raise DataError(f"has {len(parts)} fields, the header has {len(names)}", file=path, line=lineno)
            rows.append(parts or [None] * len(names))
    return pl.DataFrame(rows, schema={n: pl.String for n in names}, orient="row")


def time_to_ns(values: pl.Series, unit: str, *, file: str | Path, first_line: int) -> np.ndarray:
    """Finite times in ``unit`` as int64 ns; a time beyond int64's ±292 years is a DataError."""
    scale = {"s": 1e9, "ms": 1e6, "us": 1e3, "ns": 1.0}[unit]
    with np.errstate(over="ignore"):          # 1e300 s * 1e9 -> inf, reported below
        ns = np.round(values.to_numpy() * scale)
    beyond = np.flatnonzero(~(np.abs(ns) < 2.0**63))
    if beyond.size:
        raise DataError(f"time {values[int(beyond[0])]!r} {unit} is out of range (beyond ±292 years in ns)",
                        file=file, line=first_line + int(beyond[0]), column=values.name)
    return ns.astype(np.int64)


def ordered_rows(t_ns: np.ndarray, raw: pl.DataFrame, *, file: str | Path, first_line: int,
                 column: str) -> tuple[np.ndarray, int]:
    """Rows to keep so that time strictly increases: exact duplicate rows are dropped (and
    counted); a time that goes backwards, or repeats with other values, is a DataError."""
    dt = np.diff(t_ns)
    back = np.flatnonzero(dt < 0)
    cell = raw[column].cast(pl.String).str.strip_chars() if column in raw.columns else None
    if back.size:
        i = int(back[0]) + 1
        was, now = (cell[i - 1], cell[i]) if cell is not None else (t_ns[i - 1], t_ns[i])
        raise DataError(f"time goes backwards from {was} to {now}",
                        file=file, line=first_line + i, column=column, time_s=float(t_ns[i] * 1e-9))
    keep = np.ones(t_ns.size, dtype=bool)
    for i in np.flatnonzero(dt == 0) + 1:
        i = int(i)
        if raw.row(i) != raw.row(i - 1):
            now = cell[i] if cell is not None else t_ns[i]
            raise DataError(f"time {now} repeats (line {first_line + i - 1}) with different values",
                            file=file, line=first_line + i, column=column, time_s=float(t_ns[i] * 1e-9))
        keep[i] = False
    return keep, int((~keep).sum())


def gap_mask(t_ns: np.ndarray, factor: float) -> tuple[np.ndarray, float]:
    """Intervals longer than ``factor`` median intervals (bool per interval), and the median [ns]."""
    dt = np.diff(t_ns)
    if dt.size == 0:
        return np.zeros(0, dtype=bool), float("nan")
    med = float(np.median(dt))
    return dt > factor * med, med
