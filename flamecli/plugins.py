"""Plugin kinds and their discovery through entry points: the :class:`Registry`.

Every plugin, built-in or third-party, is a class registered under an entry-point group
``flamecli.<kind>``; what it must provide is in :mod:`flamecli.interfaces`.  A plugin that
fails to load is reported by name with its error; the others still work.
"""
from __future__ import annotations

import functools
import importlib.metadata as md
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

# the interfaces, also importable from here as before (flamecli.interfaces declares them)
from .interfaces import (_REQUIRED_METHODS, HeatProblem, HeatResult, Mapper, NeighbourList,  # noqa: F401
                         NeighbourSearch, Observer, Renderer, ThermalSolver)
from .config.params import BadInput, Param, ParamSpace, settings_of

KINDS = ("neighbours", "thermal", "mapper", "renderer", "observer")


# --------------------------------------------------------------------------- registry
@dataclass
class PluginInfo:
    kind: str
    name: str
    origin: str  # distribution that registered it
    version: str
    cls: type | None = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.cls is not None


class Registry:
    """All plugins found through entry points, by kind and name."""

    def __init__(self, entries: Iterable[PluginInfo]):
        self._entries = tuple(entries)  # found once; a registry does not change

    @classmethod
    def discover(cls) -> "Registry":
        entries: list[PluginInfo] = []
        for kind in KINDS:
            seen: set[str] = set()
            for ep in sorted(md.entry_points(group=f"flamecli.{kind}"), key=lambda e: e.name):
                if ep.name in seen:  # the same distribution seen twice on sys.path
                    continue
                seen.add(ep.name)
                dist = getattr(ep, "dist", None)
                origin = dist.metadata["Name"] if dist is not None else "?"
                version = dist.version if dist is not None else "?"
                info = PluginInfo(kind, ep.name, origin, version)
                try:
                    plugin_cls = ep.load()
                    _check_interface(kind, ep.name, plugin_cls)
                    info.cls = plugin_cls
                except Exception as exc:  # reported, never fatal for the other plugins
                    info.error = f"{type(exc).__name__}: {exc}"
                entries.append(info)
        return cls(entries)

    def all(self, kind: str | None = None) -> list[PluginInfo]:
        return [e for e in self._entries if kind is None or e.kind == kind]

    def names(self, kind: str) -> list[str]:
        return [e.name for e in self.all(kind) if e.ok]

    def get(self, kind: str, name: str) -> PluginInfo:
        for e in self.all(kind):
            if e.name == name:
                if not e.ok:
                    raise BadInput(f"{kind} plugin {name!r} failed to load: {e.error}")
                return e
        available = ", ".join(self.names(kind)) or "none"
        raise BadInput(f"unknown {kind} plugin {name!r}; available: {available}")

    def param_space(self) -> ParamSpace:
        """Every loaded plugin's parameters, as ``NAME.KEY``."""
        space = ParamSpace()
        for e in self._entries:
            if e.ok:
                for p in getattr(e.cls, "params", ()):
                    space.add(_prefix(p, e.name))
        return space

    def create(self, kind: str, name: str, settings: Mapping[str, Any] | None = None):
        """Instantiate plugin ``name`` with its own settings (keys without the prefix): the
        defaults of its ``params``, overridden by ``settings``; an unknown key is refused
        with the same error for every plugin."""
        info = self.get(kind, name)
        return info.cls(**settings_of(name, getattr(info.cls, "params", ()), settings or {}))


def _prefix(p: Param, plugin: str) -> Param:
    return ParamSpace.of([p], prefix=plugin).params[f"{plugin}.{p.name}"]


def _check_interface(kind: str, name: str, plugin_cls: Any) -> None:
    if not isinstance(plugin_cls, type):
        raise TypeError(f"entry point must name a class, got {type(plugin_cls).__name__}")
    declared = getattr(plugin_cls, "name", None)
    if declared != name:
        raise TypeError(f"class declares name {declared!r} but is registered as {name!r}")
    for attr in ("params",) + _REQUIRED_METHODS[kind]:
        if not hasattr(plugin_cls, attr):
            raise TypeError(f"{kind} plugin lacks {attr!r}")
    for p in plugin_cls.params:
        if not isinstance(p, Param):
            raise TypeError(f"{kind} plugin params must be Param declarations")


@functools.cache
def registry() -> Registry:
    """The default registry: the installed plugins, discovered on first use (not at import)
    and the same immutable object afterwards.  Pass a :class:`Registry` of your own (to
    ``Scene.resolve``, ``Simulation``) to use other plugins."""
    return Registry.discover()
