"""Measuring a flame (thesis 2.5.1): the axis-aligned bounding box of the particles that
are not strays, normalised by the domain size.

A stray has fewer than 10% of ``N_max`` fluid neighbours; the particle itself and the
floor boundary particles do not count (decision, METHOD.md section 9 item 10: "10% of
N_max" is then 3 neighbours at the default N_max = 30).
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
