"""Plugin kinds, their typed interfaces, and discovery through entry points.

Every plugin, built-in or third-party, is a class registered under an entry-point group
``flamecli.<kind>``.  The class has a ``name``, a tuple ``params`` of
:class:`~flamecli.params.Param` (its own keys, addressed as ``NAME.KEY``) and the
methods of its kind's Protocol.  A plugin that fails to load is reported by name with
its error; the others still work.
"""
from __future__ import annotations

import functools
import importlib.metadata as md
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Protocol, runtime_checkable

import numpy as np

from .params import BadInput, Param, ParamSpace

KINDS = ("neighbours", "thermal", "mapper", "renderer", "observer")


# --------------------------------------------------------------------------- interfaces
@dataclass
class NeighbourList:
    """Compressed rows: the neighbours of query ``i`` are ``indices[offsets[i]:offsets[i+1]]``.

    Neighbours of i are all j != i with |x_i - x_j| < h, over *all* points (fluid and
    boundary); only the first ``n_query`` points are queried.
    """

    offsets: np.ndarray  # int64, (n_query + 1,)
    indices: np.ndarray  # int32, (offsets[-1],)

    @property
    def n_query(self) -> int:
        return len(self.offsets) - 1

    def row(self, i: int) -> np.ndarray:
        return self.indices[self.offsets[i] : self.offsets[i + 1]]


@runtime_checkable
class NeighbourSearch(Protocol):
    name: str
    params: tuple[Param, ...]

    def __init__(self, **settings: Any) -> None: ...

    def find(self, points: np.ndarray, radius: float, n_query: int) -> NeighbourList:
        """Neighbours within ``radius`` of each of ``points[:n_query]`` among all ``points``."""
        ...


@dataclass
class HeatProblem:
    """One heat step (eqs. 2.39-2.46): ``A T_new = T_old`` with ``A = I + L``.

    ``L`` is the dt-scaled diffusion operator (rows sum to zero): ``L_pp = sum_q a_pq``,
    ``L_pq = -a_pq`` with ``a_pq`` of eq. 2.44.  ``weights`` (particle masses) make
    ``diag(weights) @ A`` symmetric positive definite, the form CG and AMG solve.
    """

    L: Any  # scipy.sparse.csr_matrix
    weights: np.ndarray
    T_old: np.ndarray
    dt: float

    def symmetric_system(self):
        """``(S, b)`` with ``S = W (I + L)`` SPD and ``b = W T_old``."""
        import scipy.sparse as sp

        W = sp.diags(self.weights)
        S = (W + W @ self.L).tocsr()
        return S, self.weights * self.T_old


@dataclass
class HeatResult:
    T: np.ndarray
    iterations: int = 0
    residual: float = 0.0
    dt_lambda_max: float | None = None  # reported by explicit schemes


@runtime_checkable
class ThermalSolver(Protocol):
    name: str
    params: tuple[Param, ...]
    implicit: bool

    def __init__(self, **settings: Any) -> None: ...

    def solve(self, problem: HeatProblem) -> HeatResult: ...


@runtime_checkable
class Mapper(Protocol):
    """Maps the four visual parameters (each 0..1) to physical parameters."""

    name: str
    params: tuple[Param, ...]

    def __init__(self, **settings: Any) -> None: ...

    def physical(self, knobs: Mapping[str, float], fixed: Mapping[str, Any]) -> dict[str, Any]:
        """Physical parameter values (declared names) derived from ``knobs``."""
        ...


@runtime_checkable
class Renderer(Protocol):
    """Draws a voxel volume (:class:`flamecli.render.Volume`) through a camera
    (:class:`flamecli.render.Camera`, resolved) and a transfer function
    (:class:`flamecli.render.Transfer`) at ``size = (width, height)``.

    Returns premultiplied, linear-light RGBA float32 of shape ``(height, width, 4)``, row 0 at
    the top, transparent background; the caller converts it to 8-bit sRGB with straight
    alpha.  Every renderer must draw the same picture for the same inputs (the
    emission-absorption model of :mod:`flamecli.render.colour`); only speed and the
    discretisation error, set by the plugin's own quality parameters, may differ.
    Renderers only read the volume: they never drive the simulation."""

    name: str
    params: tuple[Param, ...]

    def __init__(self, **settings: Any) -> None: ...

    def render(self, volume: Any, camera: Any, transfer: Any, size: tuple[int, int]) -> np.ndarray: ...

    def close(self) -> None:
        """Release contexts and buffers (the renderer may not be used afterwards)."""
        ...


@runtime_checkable
class Observer(Protocol):
    """Watches a running :class:`flamecli.solver.Simulation` from outside its step (the
    feedback controller of ``--control``): ``prepare`` may set the run's ``params`` before
    the floor and the particle store are built; ``observe`` is called after every step and
    may change the parameters named in ``adjusts`` (their stages then stay enabled); it
    never changes the particles.  ``report`` goes into the run's report under ``name``."""

    name: str
    params: tuple[Param, ...]
    adjusts: tuple[str, ...]

    def prepare(self, params: dict[str, Any], knobs: Mapping[str, float]) -> None: ...

    def observe(self, sim: Any) -> None: ...

    def report(self) -> dict[str, Any]: ...


PROTOCOLS: dict[str, type] = {
    "neighbours": NeighbourSearch,
    "thermal": ThermalSolver,
    "mapper": Mapper,
    "renderer": Renderer,
    "observer": Observer,
}

_REQUIRED_METHODS = {
    "neighbours": ("find",),
    "thermal": ("solve",),
    "mapper": ("physical",),
    "renderer": ("render",),
    "observer": ("prepare", "observe", "report"),
}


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
        """Instantiate plugin ``name`` with its own settings (keys without the prefix)."""
        info = self.get(kind, name)
        own = {p.name: p.default for p in getattr(info.cls, "params", ())}
        own.update(settings or {})
        return info.cls(**own)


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
