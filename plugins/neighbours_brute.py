"""Brute-force neighbour search: every query against every point, in plain numpy.

O(n_query * n); the reference the other searches are tested against, and only meant
for small clouds.  It also defines the contract the other searches share:

* ``j`` is a neighbour of query ``i`` when ``j != i`` and ``d2 < radius * radius``,
  with ``d2 = dx*dx + dy*dy + dz*dz`` and ``dx = x_i - x_j`` in float64, summed in
  that order.  Comparing squares (not ``sqrt(d2) < radius``) is what the kernels do
  (``poly6`` takes ``|r|^2``); every search uses exactly this expression, so all of
  them return the same sets bit for bit, even for pairs within an ulp of ``radius``.
* Each row lists its neighbours by ascending ``j``.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from flamecli.params import BadInput, Param
from flamecli.plugins import NeighbourList

# Rows per block, so that a block's distance matrix stays near this many entries.
_BLOCK_ENTRIES = 1 << 22


def check_query(points: np.ndarray, radius: float, n_query: int) -> tuple[np.ndarray, float, int]:
    """The arguments of ``find``, checked and normalised (float64, C-contiguous)."""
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


def reject_settings(plugin: str, settings: dict[str, Any]) -> None:
    """Unknown settings fail loudly, never silently ignored."""
    if settings:
        keys = ", ".join(repr(k) for k in sorted(settings))
        raise BadInput(f"neighbours plugin {plugin!r} takes no parameters, got {keys}")


class BruteNeighbours:
    """All pairs, by blocks of query rows; ascending ``j`` in each row."""

    name = "brute"
    params: tuple[Param, ...] = ()

    def __init__(self, **settings: Any) -> None:
        reject_settings(self.name, settings)

    def find(self, points: np.ndarray, radius: float, n_query: int) -> NeighbourList:
        points, radius, n_query = check_query(points, radius, n_query)
        n = points.shape[0]
        if n_query == 0 or n == 0:
            return empty_list(n_query)
        r2 = radius * radius
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        block = max(1, _BLOCK_ENTRIES // n)
        counts = np.zeros(n_query, dtype=np.int64)
        cols: list[np.ndarray] = []
        for start in range(0, n_query, block):
            stop = min(start + block, n_query)
            dx = x[start:stop, None] - x[None, :]
            dy = y[start:stop, None] - y[None, :]
            dz = z[start:stop, None] - z[None, :]
            d2 = dx * dx + dy * dy + dz * dz  # the contract's expression, in its order
            near = d2 < r2
            rows = np.arange(stop - start)
            near[rows, rows + start] = False  # j != i
            counts[start:stop] = near.sum(axis=1)
            cols.append(np.nonzero(near)[1].astype(np.int32))  # row-major: ascending j
        offsets = np.zeros(n_query + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        return NeighbourList(offsets, np.concatenate(cols))
