"""The only reader of fusionctl's entry-point groups.

Third-party packages extend fusionctl by declaring entry points in their packaging metadata:
``fusionctl.estimators`` (estimator classes) and ``fusionctl.formats`` (raw-file readers).
Every look-up of an installed plugin goes through :func:`entry_points`.
"""

from __future__ import annotations

import functools
from importlib import metadata

ESTIMATORS = "fusionctl.estimators"
FORMATS = "fusionctl.formats"
GROUPS = (ESTIMATORS, FORMATS)


@functools.cache
def entry_points(group: str) -> tuple[metadata.EntryPoint, ...]:
    """The installed entry points of ``group``, by name, first distribution on sys.path winning."""
    if group not in GROUPS:
        raise ValueError(f"unknown entry-point group {group!r}; one of {', '.join(GROUPS)}")
    seen: dict[str, metadata.EntryPoint] = {}
    for ep in metadata.entry_points(group=group):
        seen.setdefault(ep.name, ep)
    return tuple(sorted(seen.values(), key=lambda ep: ep.name))


def refresh() -> None:
    """Forget the cached look-ups (after installing a plugin in the same process)."""
    entry_points.cache_clear()


__all__ = ["ESTIMATORS", "FORMATS", "GROUPS", "entry_points", "refresh"]
