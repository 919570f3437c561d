"""The estimator registry (entry-point group ``fusionctl.estimators``) and the one path that calls a plugin.

Plugins are written against :mod:`fusionctl.plugin` (the public surface, API version 2).
``registry()`` builds a fresh :class:`Registry` from the installed entry points (read
through :func:`fusionctl.registry.entry_points`) or the ones given. Plugins are imported
lazily, on first use; one that cannot be imported, or that does not satisfy the API, is
listed as broken with its error instead of breaking the others. :func:`call_estimator`
runs a plugin class on one :class:`~fusionctl.plugin.RunContext`, the deprecated API-1
signature ``run(aligned, robot, config)`` included.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from fusionctl import registry as entry_point_registry
from fusionctl.config import build_config, field_info
from fusionctl.errors import EstimatorError, unknown_choice
# the plugin-facing types, also importable from here as before the plugin surface existed
from fusionctl.plugin import (
    API_VERSION, DEFAULT_WORKSPACE_M, QUATERNION_COLUMNS, RESERVED_COLUMNS, WORKSPACE_REACHES,
    AlignedRun, Estimate, RobotContext, RunContext, _json_default, param, workspace_radius_m,
)

GROUP = entry_point_registry.ESTIMATORS
LEGACY_API_VERSION = 1     # ``run(self, aligned, robot, config)``, no ``api_version`` attribute


# --- the deprecated API-1 base class ----------------------------------------------------------

class Estimator:
    """Deprecated base class of API-1 estimator plugins: subclass :class:`fusionctl.plugin.Estimator`.

    Subclasses set ``name`` (the entry-point name), ``version``, ``requires`` (aligned
    streams read; the stage checks they exist before calling ``run``) and ``Config`` (a
    frozen dataclass, fields via :func:`param`), and implement ``run``. ``run`` is called
    on a fresh instance per run and must not write files.
    """

    name: ClassVar[str] = ""
    version: ClassVar[str] = "0"
    requires: ClassVar[tuple[str, ...]] = ()
    summary: ClassVar[str] = ""

    @dataclass(frozen=True)
    class Config:
        """No options."""

    def run(self, aligned: AlignedRun, robot: RobotContext, config: Any) -> Estimate:
        raise NotImplementedError(f"estimator '{self.name}' does not implement run()")


def check_estimator_class(cls: Any, name: str) -> None:
    """Raise EstimatorError naming ``name`` when ``cls`` does not satisfy the plugin API."""
    def bad(msg: str) -> None:
        raise EstimatorError(msg, plugin=name)

    if not isinstance(cls, type):
        bad(f"entry point must load a class, got {type(cls).__name__}")
    if getattr(cls, "name", None) != name:
        bad(f"class {cls.__module__}.{cls.__qualname__} has name {getattr(cls, 'name', None)!r}, "
            f"expected the entry-point name '{name}'")
    if not isinstance(getattr(cls, "version", None), str) or not cls.version:
        bad("'version' must be a non-empty string")
    req = getattr(cls, "requires", None)
    if not isinstance(req, tuple) or not all(isinstance(r, str) for r in req):
        bad("'requires' must be a tuple of stream names")
    cfg = getattr(cls, "Config", None)
    if not (isinstance(cfg, type) and dataclasses.is_dataclass(cfg)):
        bad("'Config' must be a dataclass")
    for f in dataclasses.fields(cfg):
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            bad(f"config field '{f.name}' has no default")
    version = api_version(cls)
    if version not in (API_VERSION, LEGACY_API_VERSION):
        bad(f"is written for plugin API {getattr(cls, 'api_version', None)!r}; this fusionctl provides "
            f"API {API_VERSION} (declare api_version = {API_VERSION} and implement run(self, ctx))")
    run = getattr(cls, "run", None)
    if not callable(run) or run is Estimator.run or getattr(run, "not_implemented", False):
        bad("does not implement run(ctx)" if version == API_VERSION else "does not implement run(aligned, robot, config)")
    if version == API_VERSION and _positional_arity(run) != 2:
        bad(f"declares api_version = {API_VERSION}, so run must take one argument besides self: "
            "run(self, ctx: RunContext)")
    try:
        field_info(cfg)
    except Exception as exc:  # unresolvable annotations etc.
        bad(f"config fields cannot be read ({exc})")


# --- the registry ---------------------------------------------------------------------------

@dataclass
class PluginInfo:
    """One registered estimator: where it comes from, and its class or why it is broken."""

    name: str
    value: str                 # "module:attribute"
    package: str               # distribution that registered it ("" if none)
    package_version: str
    cls: type | None = None
    error: str | None = None
    loaded: bool = False

    @property
    def ok(self) -> bool:
        return self.loaded and self.error is None

    def describe(self) -> dict[str, Any]:
        """JSON-ready description (what ``fusionctl plugins --json`` prints)."""
        out: dict[str, Any] = {"name": self.name, "entry_point": self.value, "package": self.package,
                               "package_version": self.package_version}
        if self.ok:
            cls = self.cls
            fields = field_info(cls.Config)
            for f in fields:
                f["default"] = json.loads(json.dumps(f["default"], default=_json_default))
            out.update(status="ok", version=cls.version, requires=list(cls.requires),
                       summary=_summary(cls), config=fields)
        else:
            out.update(status="broken", error=self.error)
        return out


def _summary(cls: type) -> str:
    text = getattr(cls, "summary", "") or (cls.__doc__ or "")
    return text.strip().split("\n\n")[0].replace("\n", " ").strip()


class Registry:
    """Estimators by name, imported on first use. Build one with :func:`registry`."""

    def __init__(self) -> None:
        self._plugins: dict[str, PluginInfo] = {}
        self._eps: dict[str, Any] = {}

    def add_entry_point(self, ep: Any) -> None:
        """Register an ``importlib.metadata.EntryPoint`` (or anything with name/value/load)."""
        package, version = entry_point_registry.distribution(ep)
        info = PluginInfo(name=ep.name, value=ep.value, package=package, package_version=version)
        old = self._plugins.get(ep.name)
        if old is not None and (old.value, old.package) != (info.value, info.package):
            old.error = (f"registered twice: by '{old.package or old.value}' and "
                         f"'{info.package or info.value}'; uninstall one of them")
            old.loaded = True
            old.cls = None
            return
        self._plugins[ep.name] = info
        self._eps[ep.name] = ep

    def add(self, cls: type, *, package: str = "") -> None:
        """Register an already imported class under ``cls.name`` (tests, notebooks)."""
        name = getattr(cls, "name", "")
        info = PluginInfo(name=name, value=f"{cls.__module__}:{cls.__qualname__}", package=package,
                          package_version="", cls=cls, loaded=True)
        try:
            check_estimator_class(cls, name)
        except EstimatorError as exc:
            info.error, info.cls = exc.message, None
        self._plugins[name] = info

    def names(self) -> list[str]:
        return sorted(self._plugins)

    def __contains__(self, name: object) -> bool:
        return name in self._plugins

    def info(self, name: str) -> PluginInfo:
        """The entry of ``name``, imported now if not yet. ConfigError when nobody registered it."""
        if name not in self._plugins:
            raise unknown_choice("estimator", name, self.names())
        info = self._plugins[name]
        if not info.loaded:
            info.loaded = True
            try:
                obj = self._eps[name].load()
            except Exception as exc:  # ImportError, SyntaxError, AttributeError, anything at import
                info.error = f"cannot be imported from {info.value}: {type(exc).__name__}: {exc}"
            else:
                try:
                    check_estimator_class(obj, name)
                    info.cls = obj
                except EstimatorError as exc:
                    info.error = exc.message
        return info

    def load(self, name: str) -> type:
        """The estimator class ``name``; EstimatorError naming it and the cause when broken."""
        info = self.info(name)
        if info.error is not None:
            raise EstimatorError(info.error, plugin=name)
        return info.cls

    def all(self) -> list[PluginInfo]:
        """Every registered estimator, each imported (broken ones carry ``error``)."""
        return [self.info(n) for n in self.names()]

    def describe(self) -> list[dict[str, Any]]:
        return [p.describe() for p in self.all()]

    def config(self, name: str, values: Mapping[str, Any] | None = None) -> Any:
        """The config of estimator ``name`` from ``values`` over its defaults (ConfigError names a bad key)."""
        cls = self.load(name)
        return build_config(cls.Config, values, source=f"config of estimator '{name}'")


def _installed_entry_points() -> Iterable[Any]:
    return entry_point_registry.entry_points(GROUP)


def registry(*, entry_points: Iterable[Any] | None = None) -> Registry:
    """A fresh registry of the installed estimators (or of ``entry_points`` when given)."""
    if entry_points is None:
        entry_points = _installed_entry_points()
    reg = Registry()
    for ep in entry_points:
        reg.add_entry_point(ep)
    return reg


# --- calling a plugin -----------------------------------------------------------------------

def api_version(cls: Any) -> Any:
    """The plugin API ``cls`` is written for: its ``api_version``, or 1 when it has none."""
    return getattr(cls, "api_version", LEGACY_API_VERSION)


def _positional_arity(func: Callable) -> int | None:
    """How many positional parameters ``func`` takes (self included); None for ``*args`` or unknown."""
    try:
        params = inspect.signature(func).parameters.values()
    except (TypeError, ValueError):
        return None
    if any(p.kind is p.VAR_POSITIONAL for p in params):
        return None
    return sum(p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) for p in params)


_warned_legacy: set[type] = set()


def legacy_warning(cls: type, name: str) -> str:
    """The deprecation notice of an API-1 plugin: what it is and what to change."""
    return (f"warning: estimator '{name}' ({cls.__module__}.{cls.__qualname__}) uses the deprecated plugin "
            f"API 1, run(self, aligned, robot, config); subclass fusionctl.plugin.Estimator and implement "
            f"run(self, ctx) reading ctx.aligned, ctx.robot and ctx.config (docs/plugins.md)")


def call_estimator(cls: type, ctx: RunContext) -> Any:
    """``cls().run`` on ``ctx`` as the plugin's API version wants it: ``run(ctx)`` (API 2) or
    ``run(ctx.aligned, ctx.robot, ctx.config)`` (API 1, deprecated: one warning on stderr per
    class and process). Returns what ``run`` returns, unchecked (see ``Estimate.validate``)."""
    if api_version(cls) == API_VERSION:
        return cls().run(ctx)
    if cls not in _warned_legacy:
        _warned_legacy.add(cls)
        print(legacy_warning(cls, ctx.plugin or getattr(cls, "name", "?")), file=sys.stderr, flush=True)
    return cls().run(ctx.aligned, ctx.robot, ctx.config)


def config_to_dict(config: Any) -> dict[str, Any]:
    """A config dataclass as a JSON-ready dict (tuples as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config), default=_json_default))


__all__ = ["GROUP", "API_VERSION", "LEGACY_API_VERSION", "AlignedRun", "RobotContext", "RunContext", "Estimate",
           "Estimator", "PluginInfo", "Registry", "registry", "param", "check_estimator_class", "api_version",
           "call_estimator", "legacy_warning", "config_to_dict", "workspace_radius_m", "WORKSPACE_REACHES",
           "DEFAULT_WORKSPACE_M", "QUATERNION_COLUMNS", "RESERVED_COLUMNS"]
