"""Estimator plugin look-ups the campaign needs before running anything (cheap, no stage imports).

Names come from the ``fusionctl.estimators`` entry-point group, read through
:func:`fusionctl.registry.entry_points` (a name two distributions register is reported
by the run stage's registry, not here: here the last one wins); a plugin's identity
for caching is its entry point, distribution version and module source, so upgrading
or editing a plugin recomputes its estimates.
"""

from __future__ import annotations

import functools
import importlib.util
from importlib.metadata import EntryPoint

from fusionctl.io.digest import file_sha256

from fusionctl import registry

GROUP = registry.ESTIMATORS


def _entry_points() -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in registry.entry_points(GROUP)}


def plugin_names() -> list[str]:
    """Every estimator name registered in the entry-point group (loadable or not)."""
    return sorted(_entry_points())


def _module_sha256(module: str) -> str:
    """SHA-256 of the source file of ``module`` ("" when it has none), found without importing it."""
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return ""
    origin = getattr(spec, "origin", None)
    if not origin or not origin.endswith(".py"):
        return ""
    try:
        return file_sha256(origin)
    except OSError:
        return ""


@functools.cache
def plugin_identity(name: str) -> dict[str, str]:
    """What identifies the code of plugin ``name``: its entry point, distribution version and
    the SHA-256 of the entry point's module source (an edited estimator recomputes)."""
    ep = _entry_points().get(name)
    if ep is None:
        return {"name": name, "entry_point": "", "version": ""}
    package, version = registry.distribution(ep)
    return {"name": name, "entry_point": ep.value, "package": package, "version": version,
            "source_sha256": _module_sha256(ep.module)}


def plugin_config_class(name: str) -> type | None:
    """The typed config dataclass of plugin ``name``; None when the plugin cannot be loaded."""
    ep = _entry_points().get(name)
    if ep is None:
        return None
    try:
        cls = ep.load()
    except Exception:  # noqa: BLE001 - a broken plugin is reported by its stage, per run
        return None
    return getattr(cls, "Config", None)
