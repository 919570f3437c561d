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
    """The installed entry points of ``group``, sorted by name. A name two distributions
    register appears twice: the caller reports the clash rather than picking one."""
    if group not in GROUPS:
        raise ValueError(f"unknown entry-point group {group!r}; one of {', '.join(GROUPS)}")
    return tuple(sorted(metadata.entry_points(group=group), key=lambda ep: ep.name))


def refresh() -> None:
    """Forget the cached look-ups (after installing a plugin in the same process)."""
    entry_points.cache_clear()


__all__ = ["ESTIMATORS", "FORMATS", "GROUPS", "entry_points", "refresh"]
