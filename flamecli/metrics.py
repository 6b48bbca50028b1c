"""What a flame looks like now, from its particles (thesis 2.5.1): the filtered bounding box,
the swirl, a particle's lifetime and the snapshot of all of them.

A stray has fewer than 10% of ``N_max`` fluid neighbours; the particle itself and the
floor boundary particles do not count (decision, METHOD.md section 9 item 10: "10% of
N_max" is then 3 neighbours at the default N_max = 30).  Pure functions of arrays and
parameters (``snapshot`` reads a running simulation's ``state`` and ``params``): the solver,
the controller and the measurement runs of :mod:`flamecli.lab.measure` all read them, and this
module imports none of them.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

STRAY_FRACTION = 0.1


def min_neighbours(n_max: int) -> int:
    return int(math.ceil(STRAY_FRACTION * n_max - 1e-9))


def filtered_aabb(x: np.ndarray, neighbour_counts: np.ndarray, n_max: int) -> np.ndarray:
    """(l_x, l_y, l_z) in metres of the particles with at least 10% of N_max neighbours;
    zeros when none qualifies."""
    keep = neighbour_counts >= min_neighbours(n_max)
    if not keep.any():
        return np.zeros(3)
    pts = x[keep]
    return pts.max(axis=0) - pts.min(axis=0)


def size_from_extent(extent: np.ndarray, params: Mapping[str, Any]) -> dict[str, float]:
    """The ``size`` object: l_x, l_y, l_z normalised by the domain, ``width = (l_x + l_z)/2``
    and ``spread = width - 2R`` (R normalised too; table 3.6)."""
    L = params["domain_size"]
    lx, ly, lz = (float(v) / L for v in extent)
    width = 0.5 * (lx + lz)
    return {"lx": lx, "ly": ly, "lz": lz, "width": width,
            "spread": width - 2.0 * params["emitter_radius"] / L}


def flame_size(x: np.ndarray, neighbour_counts: np.ndarray, params: Mapping[str, Any]) -> dict[str, float]:
    return size_from_extent(filtered_aabb(x, neighbour_counts, params["n_max"]), params)


# --------------------------------------------------------------------------- turbulence metric
def swirl(x: np.ndarray, v: np.ndarray, keep: np.ndarray | None = None) -> float:
    """The turbulence metric: RMS azimuthal velocity (m/s) about the flame's vertical axis
    through the emitter centre, over the non-stray particles.

    A perfectly axisymmetric, laminar flame has none (its mean flow is upward and radial),
    so it measures disorder rather than spreading; vorticity confinement (eq. 2.38) raises
    it steeply (thesis preset, eps_vort 0 / 0.01 / 0.02: about 0.72 / 0.98 / 1.48 m/s)."""
    if keep is not None:
        x, v = x[keep], v[keep]
    if len(x) == 0:
        return 0.0
    r = np.hypot(x[:, 0], x[:, 2])
    ok = r > 1e-9
    if not ok.any():
        return 0.0
    vt = (x[ok, 0] * v[ok, 2] - x[ok, 2] * v[ok, 0]) / r[ok]
    return float(np.sqrt(np.mean(vt * vt)))



def lifetime(params: Mapping[str, Any]) -> float:
    """Seconds a particle takes to cool from T0 to T_min by the cooling rate alone (diffusion
    only shortens the hottest particles' lives a little)."""
    rate = params["cooling_rate"]
    if rate <= 0:
        return math.inf
    return (params["emit_temperature"] - params["burnout_temperature"]) / rate


def snapshot(sim) -> dict[str, float]:
    """The flame now: the ``size`` object plus ``turbulence_metric``, over the non-strays."""
    counts = sim.fluid_neighbour_counts()
    keep = counts >= min_neighbours(sim.params["n_max"])
    size = size_from_extent(filtered_aabb(sim.state.x, counts, sim.params["n_max"]), sim.params)
    # in the thesis's time units (m per thesis second), so one calibration serves every time scale
    scale = float(sim.params.get("time_scale", 1.0))
    return {**size, "turbulence_metric": scale * swirl(sim.state.x, sim.state.v, keep)}
