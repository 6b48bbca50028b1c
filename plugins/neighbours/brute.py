"""Brute-force neighbour search: every query against every point, in plain numpy.

O(n_query * n); the reference the other searches are tested against, and only meant
for small clouds.  The contract every search shares (``d2 < radius * radius``, ascending
``j``) is stated in :mod:`flamecli.interfaces`.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from flamecli.interfaces import NeighbourList, check_query, empty_list, reject_settings
from flamecli.config.params import Param

# Rows per block, so that a block's distance matrix stays near this many entries.
_BLOCK_ENTRIES = 1 << 22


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
