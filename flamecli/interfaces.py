"""What a plugin author imports: the plugin kinds' interfaces (``typing.Protocol``), the
data they exchange (:class:`NeighbourList`, :class:`HeatProblem`, :class:`HeatResult`) and
the helpers of the contracts they share.

Every plugin is a class with a ``name``, a tuple ``params`` of
:class:`~flamecli.config.params.Param` (its own keys, addressed as ``NAME.KEY``) and the methods
of its kind's Protocol; the host (:class:`flamecli.plugins.Registry`) builds its settings
from those ``params`` alone and refuses unknown keys with one error for every plugin.

The neighbour-search contract, which every search returns bit for bit:

* ``j`` is a neighbour of query ``i`` when ``j != i`` and ``d2 < radius * radius``, with
  ``d2 = dx*dx + dy*dy + dz*dz`` and ``dx = x_i - x_j`` in float64, summed in that order.
  Comparing squares (not ``sqrt(d2) < radius``) is what the kernels do (``poly6`` takes
  ``|r|^2``); every search uses exactly this expression, so all of them return the same
  sets, even for pairs within an ulp of ``radius``.
* Each row lists its neighbours by ascending ``j``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from .config.params import Param, settings_of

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


# --------------------------------------------------------------------------- contract helpers
def check_query(points: np.ndarray, radius: float, n_query: int) -> tuple[np.ndarray, float, int]:
    """The arguments of a neighbour search's ``find``, checked and normalised (float64,
    C-contiguous)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {points.shape}")
    n = points.shape[0]
    if n >= 2**31 - 1:
        raise ValueError(f"{n} points do not fit int32 neighbour indices")
    radius = float(radius)
    if not (np.isfinite(radius) and radius > 0.0):
        raise ValueError(f"radius must be finite and > 0, got {radius!r}")
    n_query = int(n_query)
    if not 0 <= n_query <= n:
        raise ValueError(f"n_query = {n_query} must lie in [0, {n}] (the number of points)")
    return points, radius, n_query


def empty_list(n_query: int) -> NeighbourList:
    """``n_query`` rows without neighbours."""
    return NeighbourList(np.zeros(n_query + 1, dtype=np.int64), np.zeros(0, dtype=np.int32))


def reject_settings(plugin: str, settings: Mapping[str, Any]) -> None:
    """For a plugin without parameters: any setting is refused, with the error every plugin
    gives for an unknown key (:func:`flamecli.config.params.settings_of`)."""
    settings_of(plugin, (), settings)


_REQUIRED_METHODS = {
    "neighbours": ("find",),
    "thermal": ("solve",),
    "mapper": ("physical",),
    "renderer": ("render",),
    "observer": ("prepare", "observe", "report"),
}
