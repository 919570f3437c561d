"""A raw format fusionctl reads, and the set of them registered in the ``fusionctl.formats`` group.

Every reader, built-in or third-party, is a :class:`Format` object named by an entry point
of the ``fusionctl.formats`` group (pyproject.toml)::

    [project.entry-points."fusionctl.formats"]
    rtde = "fusionctl.io.rtde:FORMAT"

:func:`installed` loads them (through :func:`fusionctl.registry.entry_points`, the only reader
of the group) into a :class:`FormatSet`. A format that cannot be imported, is not a
``Format``, or whose name two packages register, is kept as a problem naming it and the
cause: it is reported where it is asked for, and never stops the others from working.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fusionctl import registry
from fusionctl.errors import ConfigError, unknown_choice
from fusionctl.io.stream import Stream

DEFAULT_PRIORITY = 100


@dataclass(frozen=True)
class Format:
    """A raw format: the stream kinds it holds, how to recognise it and how to read it.

    ``read(path, kind, options)`` returns the ``kind`` stream of ``path``; ``options`` is the
    ``[devices.<name>.options]`` table of run.toml as a dict, which the reader builds into
    ``options`` (a config dataclass, see :func:`fusionctl.config.setting`).
    ``looks_like(text)`` tells the format from the first 64 KiB of a text file, decoded;
    ``looks_like_file(path)`` from the file or folder itself (binary containers, tried before
    any text is decoded). ``kinds_in(path)``: the kinds a container file holds (default: all
    of ``kinds``). Detection tries the formats in ascending ``priority``, then name.
    """

    name: str
    kinds: tuple[str, ...]
    description: str
    options: type
    read: Callable[[Path, str, dict[str, Any]], Stream]
    looks_like: Callable[[str], bool] | None = None
    looks_like_file: Callable[[Path], bool] | None = None
    kinds_in: Callable[[Path], Sequence[str]] | None = None
    priority: int = DEFAULT_PRIORITY

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise TypeError(f"a Format needs a name, got {self.name!r}")
        if not self.kinds or isinstance(self.kinds, str):
            raise TypeError(f"format '{self.name}': kinds must be a non-empty tuple of stream kinds")
        if not (isinstance(self.options, type) and dataclasses.is_dataclass(self.options)):
            raise TypeError(f"format '{self.name}': options must be a config dataclass")
        if not callable(self.read):
            raise TypeError(f"format '{self.name}': read must be callable")

    def kinds_of(self, path: str | Path) -> tuple[str, ...]:
        """The stream kinds the file ``path`` holds: those found in a container, else ``kinds``."""
        return tuple(self.kinds_in(Path(path))) if self.kinds_in is not None else self.kinds


@dataclass(frozen=True)
class FormatSet:
    """The registered formats that loaded, and a problem (its cause) per name that did not."""

    formats: dict[str, Format]
    problems: dict[str, str]

    def ordered(self) -> list[Format]:
        """The usable formats in detection order: ascending priority, then name."""
        return sorted(self.formats.values(), key=lambda f: (f.priority, f.name))

    def names(self) -> list[str]:
        """The usable formats' names, in detection order."""
        return [f.name for f in self.ordered()]

    def get(self, name: str, **where: Any) -> Format:
        """The format ``name``; ConfigError (``where``: file, key) when unknown or broken."""
        if not self.formats and not self.problems:
            raise ConfigError(f"no raw formats are registered in the entry-point group '{registry.FORMATS}': "
                              "is fusionctl installed (pip install -e .)?", **where)
        if name in self.problems:
            raise ConfigError(f"format '{name}' {self.problems[name]}", **where)
        if name not in self.formats:
            raise unknown_choice("format", name, self.formats, **where)
        return self.formats[name]

    def describe(self) -> list[dict[str, Any]]:
        """Every registered format, usable ones first (for a listing of the installed plugins)."""
        out: list[dict[str, Any]] = [
            {"name": f.name, "kinds": list(f.kinds), "description": f.description, "priority": f.priority,
             "status": "ok"} for f in self.ordered()]
        out += [{"name": n, "status": "broken", "error": e} for n, e in sorted(self.problems.items())]
        return out


def load(entry_points: Iterable[Any]) -> FormatSet:
    """Load ``entry_points`` (``importlib.metadata.EntryPoint`` or anything with name, value,
    load and optionally dist) into a FormatSet; no exception of a plugin escapes."""
    formats: dict[str, Format] = {}
    problems: dict[str, str] = {}
    seen: dict[str, tuple[str, str]] = {}       # name -> (entry-point value, package) first seen
    for ep in entry_points:
        origin = (ep.value, _package(ep))
        if ep.name in seen:
            if seen[ep.name] != origin:
                first, second = (o[1] or o[0] for o in (seen[ep.name], origin))
                formats.pop(ep.name, None)
                problems[ep.name] = f"is registered twice: by '{first}' and '{second}'; uninstall one of them"
            continue
        seen[ep.name] = origin
        try:
            obj = ep.load()
        except Exception as exc:  # ImportError, SyntaxError, TypeError of a bad Format: anything at import
            problems[ep.name] = f"cannot be imported from {ep.value}: {type(exc).__name__}: {exc}"
            continue
        if not isinstance(obj, Format):
            problems[ep.name] = f"is not a fusionctl Format: {ep.value} is a {type(obj).__name__}"
        elif obj.name != ep.name:
            problems[ep.name] = f"is registered under another name than its Format's ('{obj.name}')"
        else:
            formats[ep.name] = obj
    return FormatSet(formats, problems)


# One FormatSet per distinct answer of registry.entry_points, which caches its answer: loading
# the installed formats then happens once, while a test that replaces the entry points is seen.
_last: tuple[object, FormatSet] | None = None


def installed() -> FormatSet:
    """The formats registered in the ``fusionctl.formats`` entry-point group."""
    global _last
    eps = registry.entry_points(registry.FORMATS)
    if _last is None or _last[0] is not eps:
        _last = (eps, load(eps))
    return _last[1]


def _package(ep: Any) -> str:
    return registry.distribution(ep)[0]


__all__ = ["DEFAULT_PRIORITY", "Format", "FormatSet", "installed", "load"]
