"""Neighbour search with scipy's ``cKDTree``.

The tree finds candidate pairs within a radius widened by a few parts in 10^9 (its own
test is ``<=`` on its own rounding of the distance); every candidate is then kept or
dropped by the shared contract ``d2 < radius * radius`` (see ``neighbours_brute``), so
this search returns the same sets as the others bit for bit.  Rows are by ascending j.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from flamecli.config.params import Param
from flamecli.interfaces import NeighbourList, check_query, empty_list, reject_settings


# Widening of the tree's search radius, far above the tree's rounding of a distance.
_WIDEN = 1e-9


class KDTreeNeighbours:
    """cKDTree pairs, filtered exactly and sorted into rows of ascending j."""

    name = "kdtree"
    params: tuple[Param, ...] = ()

    def __init__(self, **settings: Any) -> None:
        reject_settings(self.name, settings)

    def find(self, points: np.ndarray, radius: float, n_query: int) -> NeighbourList:
        points, radius, n_query = check_query(points, radius, n_query)
        n = points.shape[0]
        if n_query == 0 or n == 0:
            return empty_list(n_query)
        search = radius * (1.0 + _WIDEN)
        tree = cKDTree(points, balanced_tree=False, compact_nodes=False)
        if n_query == n:
            # Every pair once (i < j), then both directions: half the tree work.
            pairs = tree.query_pairs(search, output_type="ndarray")
            rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
            cols = np.concatenate([pairs[:, 1], pairs[:, 0]])
        else:
            # Boundary points (beyond n_query) are candidates only, never queried.
            queries = cKDTree(points[:n_query], balanced_tree=False, compact_nodes=False)
            coo = queries.sparse_distance_matrix(tree, search, output_type="ndarray")
            rows = coo["i"].astype(np.int64)
            cols = coo["j"].astype(np.int64)
            keep = rows != cols
            rows, cols = rows[keep], cols[keep]
        diff = points[rows] - points[cols]
        d2 = diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1] + diff[:, 2] * diff[:, 2]
        keep = d2 < radius * radius  # the shared contract: strict, on squares
        rows, cols = rows[keep], cols[keep]
        order = np.argsort(rows * n + cols)  # row-major, ascending j within a row
        counts = np.bincount(rows, minlength=n_query)
        offsets = np.zeros(n_query + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        return NeighbourList(offsets, cols[order].astype(np.int32))
