"""Which registered format a raw file is, told from its content, and reading it in that format.

``detect(path)`` asks the formats of the ``fusionctl.formats`` entry-point group
(:mod:`fusionctl.io.formats`) in their priority order: first those that recognise a file or
folder itself (ROS bags), then, on the first 64 KiB decoded as text, those that recognise
text. run.toml's ``format`` or ``--format DEVICE=FORMAT`` override it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fusionctl.config import build_config, key_line
from fusionctl.errors import ConfigError, DataError
from fusionctl.io import text
from fusionctl.io.formats import Format, FormatSet, installed
from fusionctl.io.stream import Stream


def formats() -> FormatSet:
    """The registered formats (see :func:`fusionctl.io.formats.installed`)."""
    return installed()


def get(name: str, **where) -> Format:
    """The registered format ``name``; ConfigError (naming ``where``: file, key) when unknown
    or broken."""
    return installed().get(name, **where)


def check_options(fmt: str, device: str, options: dict[str, Any], *, file: str | Path,
                  text: str = "") -> None:
    """The reader options ``[devices.<device>.options]`` of run.toml ``file`` (TOML ``text``,
    for line numbers) against format ``fmt``'s typed options, before any raw file is read.
    ConfigError naming run.toml, the line and the key ``devices.<device>.options.<key>``."""
    section = f"devices.{device}.options"
    try:
        build_config(get(fmt).options, options, source=f"[{section}] of format '{fmt}'")
    except ConfigError as exc:
        key = f"{section}.{exc.key}" if exc.key else section
        raise ConfigError(exc.message, file=file, key=key, line=key_line(text, section, exc.key)) from None


def detect(path: str | Path) -> str:
    """The name of the registered format of the raw file ``path``; DataError when it is none."""
    path = Path(path)
    registered = installed()
    order = registered.ordered()
    for f in order:
        if f.looks_like_file is not None and f.looks_like_file(path):
            return f.name
    content = text.decode_text(path, text.read_head(path))
    for f in order:
        if f.looks_like is not None and f.looks_like(content):
            return f.name
    first = next((ln for ln in content.splitlines() if ln.strip()), "")
    broken = "".join(f"; format '{n}' {cause}" for n, cause in sorted(registered.problems.items()))
    raise DataError(f"cannot tell the format from the content (first line {first[:60]!r}); name it in "
                    f"run.toml [devices.<name>] format = one of {', '.join(registered.names())}{broken}",
                    file=path, line=1)


def kinds_of(path: str | Path, fmt: str) -> tuple[str, ...]:
    """The stream kinds the file holds: those found in a container such as a bag, else the format's."""
    return get(fmt).kinds_of(path)


def read(path: str | Path, kind: str, fmt: str, options: dict[str, Any] | None = None) -> Stream:
    """Read the ``kind`` stream of ``path`` in format ``fmt``."""
    f = get(fmt)
    if kind not in f.kinds:
        raise DataError(f"format '{fmt}' holds {' or '.join(f.kinds)} data, not '{kind}'", file=path)
    return f.read(Path(path), kind, dict(options or {}))
