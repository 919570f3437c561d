"""TOML config files and typed configs: defaults, merging, validation with the key named.

Every config in fusionctl is a frozen dataclass whose fields are declared with
:func:`setting`: a default, ``metadata["unit"]`` / ``metadata["doc"]`` saying what it means,
and optional constraints (bounds, choices). Files and ``--set key=value`` pairs are merged
over the defaults by :func:`build_config`; an unknown key is named with the nearest valid
one, a wrong type with the type expected, a value outside its constraints with the range
or the valid choices.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import re
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from fusionctl.errors import ConfigError, nearest, unknown_choice

T = TypeVar("T")


BOUNDS = ("gt", "ge", "lt", "le")
_DIMENSIONLESS = ("", "1")


def setting(default: Any, *, gt: float | None = None, ge: float | None = None, lt: float | None = None,
            le: float | None = None, choices: Iterable[Any] | None = None, unit: str = "", doc: str = "",
            **metadata: Any) -> Any:
    """A config dataclass field: its default, ``unit`` and ``doc``, and the constraints
    :func:`build_config` checks on a given value (the key named in the error).

    ``gt``/``ge``/``lt``/``le``: bounds of a finite number (of each number of a list);
    ``choices``: the valid values. None passes every constraint (an optional value left unset).
    The constraints sit in ``dataclasses.field`` metadata beside ``unit`` and ``doc`` under
    the keys of :data:`BOUNDS` and ``"choices"``, only when given; further ``metadata``
    keys (e.g. ``source``) are kept as they are. A list or dict default becomes a factory.
    """
    meta: dict[str, Any] = {"unit": unit, "doc": doc, **metadata}
    for name, bound in zip(BOUNDS, (gt, ge, lt, le)):
        if bound is not None:
            meta[name] = bound
    if choices is not None:
        meta["choices"] = tuple(choices)
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: copy.deepcopy(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def constraint_error(f: dataclasses.Field, value: Any) -> ConfigError | None:
    """The ConfigError (naming the key) when ``value`` breaks field ``f``'s constraints, else None."""
    if value is None:
        return None
    meta = f.metadata
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        return unknown_choice(f.name, str(value), [str(c) for c in choices], key=f.name)
    bounds = {b: meta[b] for b in BOUNDS if b in meta}
    numbers = value if isinstance(value, (list, tuple)) else (value,)
    if not bounds or all(_within(v, bounds) for v in numbers):
        return None
    shown = list(value) if isinstance(value, (list, tuple)) else value
    return ConfigError(f"must {_range_phrase(bounds, meta.get('unit', ''))}, got {shown!r}", key=f.name)


def check_constraints(cls: type, values: Mapping[str, Any]) -> None:
    """ConfigError for the first of ``values`` (in field order) that breaks its field's constraints."""
    for f in dataclasses.fields(cls):
        if f.name in values:
            err = constraint_error(f, values[f.name])
            if err is not None:
                raise err


def _within(v: Any, bounds: Mapping[str, float]) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return False
    return (("gt" not in bounds or v > bounds["gt"]) and ("ge" not in bounds or v >= bounds["ge"])
            and ("lt" not in bounds or v < bounds["lt"]) and ("le" not in bounds or v <= bounds["le"]))


def _range_phrase(bounds: Mapping[str, float], unit: str) -> str:
    """``be positive`` / ``not be negative`` for a lone bound of zero (a sign, no unit), ``lie in
    [a, b] unit`` for a closed interval, else ``be a number above a and at most b unit``."""
    if bounds == {"gt": 0}:
        return "be positive"
    if bounds == {"ge": 0}:
        return "not be negative"
    unit = "" if unit in _DIMENSIONLESS else f" {unit}"
    if set(bounds) == {"ge", "le"} and bounds["ge"] != 0:
        return f"lie in [{bounds['ge']:g}, {bounds['le']:g}]{unit}"
    low = [f"above {bounds['gt']:g}"] if "gt" in bounds else [f"at least {bounds['ge']:g}"] if "ge" in bounds else []
    high = [f"below {bounds['lt']:g}"] if "lt" in bounds else [f"at most {bounds['le']:g}"] if "le" in bounds else []
    return "be a number " + " and ".join(low + high) + unit


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a syntax error names the file and line."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError("file not found", file=path) from None
    except IsADirectoryError:
        raise ConfigError("is a folder, expected a TOML file", file=path) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not UTF-8 text (byte {exc.start})", file=path,
                          line=raw.count(b"\n", 0, exc.start) + 1) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"\(at line (\d+), column (\d+)\)", msg)
        line = int(m.group(1)) if m else None
        msg = re.sub(r"\s*\(at line \d+, column \d+\)", "", msg)
        raise ConfigError(f"invalid TOML: {msg}", file=path, line=line) from None


_HEADER_RE = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_.\-\"]+)\s*\]\]?")


def key_line(text: str, section: str, key: str | None, nth: int = 0) -> int | None:
    """Best-effort 1-based line of ``key`` in table ``section`` of the TOML ``text``
    (``""``: the top level; the ``nth`` one, 1-based, of an array of tables; ``key`` None:
    the table's header). A key the text does not spell out gives its table's header line;
    None when nothing is found. For error messages, which name a line where they can.
    """
    if not text:
        return None
    lines = text.splitlines()
    start, count, header = 0, 0, None
    if section:
        for i, line in enumerate(lines):
            m = _HEADER_RE.match(line)
            if m and m.group(1) == section:
                count += 1
                if nth <= 1 or count == nth:
                    start, header = i, i + 1
                    if key is None:
                        return i + 1
                    break
        else:
            start = 0
    if key is None:
        return None
    pat = re.compile(rf"(^|[{{,\s]){re.escape(key)}\s*=")
    for i in range(start + (1 if section else 0), len(lines)):
        line = lines[i]
        m = _HEADER_RE.match(line)
        if m and i > start and section:
            if not m.group(1).startswith(section + "."):
                break
        if not section and m:
            break
        if pat.search(line.split("#", 1)[0]):
            return i + 1
    if not section:  # a top-level table given as [key]
        for i, line in enumerate(lines):
            m = _HEADER_RE.match(line)
            if m and m.group(1) == key:
                return i + 1
    return header    # a defaulted key: the line of its table


def config_hash(obj: Any) -> str:
    """A stable SHA-256 of a config (dataclass or JSON-like), for caching and metadata."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    blob = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def field_info(cls: type) -> list[dict[str, Any]]:
    """Name, type, default, unit and doc of every field of a config dataclass, and its
    constraints (:func:`setting`) where it has any."""
    out = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        out.append({
            "name": f.name,
            "type": _type_name(_resolved_hints(cls)[f.name]),
            "default": default,
            "unit": f.metadata.get("unit", ""),
            "doc": f.metadata.get("doc", ""),
            **{k: f.metadata[k] for k in (*BOUNDS, "choices") if k in f.metadata},
        })
    return out


def parse_set_pairs(pairs: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """Turn ``--set key=value`` strings into a mapping; values are parsed as TOML literals."""
    out: dict[str, Any] = {}
    for pair in pairs:
        if "=" not in pair:
            raise ConfigError(f"--set expects KEY=VALUE, got '{pair}'")
        key, value = pair.split("=", 1)
        key = key.strip()
        try:
            out[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = value  # a bare word: keep it as a string
    return out


def build_config(cls: type[T], values: Mapping[str, Any] | None = None, *, source: str = "config") -> T:
    """Merge ``values`` over the defaults of dataclass ``cls``, checking names, types and the
    fields' constraints (:func:`setting`). ConfigError naming the key; callers add file and line."""
    values = dict(values or {})
    hints = _resolved_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in values.items():
        if key not in hints:
            hint = nearest(key, names)
            tip = f" Did you mean '{hint}'?" if hint else ""
            raise ConfigError(f"unknown key in {source}; valid keys: {', '.join(names)}.{tip}", key=key)
        kwargs[key] = _coerce(value, hints[key], key, source)
    check_constraints(cls, kwargs)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"invalid {source}: {exc}") from None


def _resolved_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _type_name(tp: Any) -> str:
    if isinstance(tp, type) and not typing.get_args(tp):   # plain classes; generics show their args
        return tp.__name__
    return str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key, source)
            except ConfigError as exc:
                errors.append(exc)
        raise errors[0]
    if origin is typing.Literal:
        if value not in args:
            raise unknown_choice(key, str(value), [str(a) for a in args], key=key)
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"expected a list, got {value!r} in {source}", key=key)
        inner = args[0] if args else Any
        items = [_coerce(v, inner, key, source) for v in value]
        return tuple(items) if origin is tuple else items
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"expected a number, got {value!r} in {source}", key=key)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"expected an integer, got {value!r} in {source}", key=key)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"expected true or false, got {value!r} in {source}", key=key)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"expected a string, got {value!r} in {source}", key=key)
        return value
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"expected a table, got {value!r} in {source}", key=key)
        return value
    return value
