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


def distribution(ep) -> tuple[str, str]:
    """(name, version) of the distribution that registered entry point ``ep``; ("", "") when
    it has none (an entry point made by hand)."""
    dist = getattr(ep, "dist", None)
    if dist is None:
        return "", ""
    try:
        return _name_and_version(dist)
    except TypeError:           # not hashable (a stand-in distribution): read it directly
        return _name_and_version.__wrapped__(dist)


@functools.lru_cache(maxsize=256)
def _name_and_version(dist: metadata.Distribution) -> tuple[str, str]:
    # parsing a distribution's METADATA costs ~2 ms: once per process, not once per registry
    return dist.metadata["Name"] or "", getattr(dist, "version", "") or ""


def refresh() -> None:
    """Forget the cached look-ups (after installing a plugin in the same process)."""
    entry_points.cache_clear()
    _name_and_version.cache_clear()


__all__ = ["ESTIMATORS", "FORMATS", "GROUPS", "distribution", "entry_points", "refresh"]
