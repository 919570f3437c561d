"""TOML config files and typed configs: defaults, merging, validation with the key named.

Every config in fusionctl is a frozen dataclass whose fields carry defaults and
whose ``metadata["unit"]`` / ``metadata["doc"]`` say what they mean. Files and
``--set key=value`` pairs are merged over the defaults; an unknown key is named with
the nearest valid one, a wrong type is named with the type expected.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from fusionctl.errors import ConfigError, nearest

T = TypeVar("T")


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
    """Name, type, default, unit and doc of every field of a config dataclass."""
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
    """Merge ``values`` over the defaults of dataclass ``cls``, checking names and types."""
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
            raise ConfigError(f"{value!r} is not one of {', '.join(map(repr, args))} in {source}", key=key)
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
