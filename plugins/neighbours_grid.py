"""Uniform-grid neighbour search (cell size = radius, 27-cell stencil), compiled with numba.

1. Cells over the occupied bounding box of the points, of size ``radius`` (plus a margin
   of 1e-8 relative and a few ulps of the coordinates, so that rounding in the cell index
   can never put two points closer than ``radius`` more than one cell apart).
2. Points sorted by cell id (x fastest), stably: a counting sort over a dense cell table,
   or, for a huge sparse box, a merge sort with binary searches in place of the table.
   Each axis has at most 2^20 cells (cells grow beyond ``radius`` past that), so ids fit
   int64 and a sparse box never allocates a table of its cells.
3. Two passes over the queries, each row on its own: count, prefix sum, fill.  The three
   cells x-1..x+1 of a stencil row are adjacent in the sorted order, so a query scans
   9 contiguous runs.  Each row is then sorted by ascending j.

No atomics and no shared appends: every row is written by one thread from data fixed
before the pass, so the result is bit-identical for any thread count.  Membership uses
the shared contract ``d2 < radius * radius`` (see ``neighbours_brute``).
"""
from __future__ import annotations

from typing import Any

import numba as nb
import numpy as np

from flamecli.params import Param
from flamecli.plugins import NeighbourList

from .neighbours_brute import check_query, empty_list, reject_settings

_MAX_DIM = 1 << 20  # cells per axis; 2^60 cells in all still fit int64 cell ids
_MARGIN = 1e-8  # relative growth of a cell over radius, far above the index rounding


def _dense_table_limit(n: int) -> int:
    """Largest cell table worth allocating: a few entries per point."""
    return 32 * n + 65536


@nb.njit(cache=True, parallel=True)
def _cell_ids(points, lo, cell, dims):
    """Integer cell coordinates (clamped into the grid) and linear ids, x fastest."""
    n = points.shape[0]
    coords = np.empty((n, 3), dtype=np.int64)
    ids = np.empty(n, dtype=np.int64)
    for k in nb.prange(n):
        for a in range(3):
            c = np.int64(np.floor((points[k, a] - lo[a]) / cell))
            coords[k, a] = min(max(c, 0), dims[a] - 1)
        ids[k] = coords[k, 0] + dims[0] * (coords[k, 1] + dims[1] * coords[k, 2])
    return coords, ids


@nb.njit(cache=True)
def _counting_sort(ids, n_cells):
    """Stable order of points by cell id, and each cell's start in that order."""
    n = ids.shape[0]
    cell_start = np.zeros(n_cells + 1, dtype=np.int64)
    for k in range(n):
        cell_start[ids[k] + 1] += 1
    for c in range(n_cells):
        cell_start[c + 1] += cell_start[c]
    fill = cell_start[:-1].copy()
    order = np.empty(n, dtype=np.int32)
    for k in range(n):
        c = ids[k]
        order[fill[c]] = k
        fill[c] += 1
    return order, cell_start


@nb.njit(cache=True)
def _lower_bound(sorted_ids, value):
    """First position whose id is >= value."""
    lo = 0
    hi = sorted_ids.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if sorted_ids[mid] < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@nb.njit(cache=True, parallel=True)
def _gather(points, coords, order):
    """Points and cell coordinates in sorted order, for contiguous scans."""
    n = order.shape[0]
    spoints = np.empty((n, 3), dtype=np.float64)
    scoords = np.empty((n, 3), dtype=np.int64)
    for k in nb.prange(n):
        src = order[k]
        for a in range(3):
            spoints[k, a] = points[src, a]
            scoords[k, a] = coords[src, a]
    return spoints, scoords


@nb.njit(cache=True, inline="always")
def _run(k_lo, k_hi, dense, cell_start, sorted_ids):
    """Sorted positions [start, stop) of the points in cells k_lo..k_hi (one stencil row)."""
    if dense:
        return cell_start[k_lo], cell_start[k_hi + 1]
    return _lower_bound(sorted_ids, k_lo), _lower_bound(sorted_ids, k_hi + 1)


@nb.njit(cache=True, parallel=True)
def _scan(spoints, scoords, order, dims, r2, n_query, dense, cell_start, sorted_ids, offsets, out):
    """One pass over the queries: count neighbours into ``offsets[i + 1]`` when ``out`` is
    empty, else write row i into ``out[offsets[i]:offsets[i + 1]]`` and sort it."""
    n = spoints.shape[0]
    fill = out.shape[0] > 0
    for k in nb.prange(n):  # sorted order: queries that share cells run together
        i = order[k]
        if i >= n_query:
            continue
        xi = spoints[k, 0]
        yi = spoints[k, 1]
        zi = spoints[k, 2]
        cx = scoords[k, 0]
        x_lo = max(cx - 1, 0)
        x_hi = min(cx + 1, dims[0] - 1)
        base = offsets[i] if fill else 0
        count = 0
        for cz in range(max(scoords[k, 2] - 1, 0), min(scoords[k, 2] + 2, dims[2])):
            for cy in range(max(scoords[k, 1] - 1, 0), min(scoords[k, 1] + 2, dims[1])):
                row_id = dims[0] * (cy + dims[1] * cz)
                start, stop = _run(row_id + x_lo, row_id + x_hi, dense, cell_start, sorted_ids)
                for m in range(start, stop):
                    dx = xi - spoints[m, 0]
                    dy = yi - spoints[m, 1]
                    dz = zi - spoints[m, 2]
                    if dx * dx + dy * dy + dz * dz < r2 and m != k:
                        if fill:
                            out[base + count] = order[m]
                        count += 1
        if fill:
            # Insertion sort: rows are short (~30) and arrive partly ordered.
            for a in range(base + 1, base + count):
                v = out[a]
                b = a - 1
                while b >= base and out[b] > v:
                    out[b + 1] = out[b]
                    b -= 1
                out[b + 1] = v
        else:
            offsets[i + 1] = count


class GridNeighbours:
    """Uniform grid of cell size ``radius``; rows by ascending j, deterministic."""

    name = "grid"
    params: tuple[Param, ...] = ()

    def __init__(self, **settings: Any) -> None:
        reject_settings(self.name, settings)

    def find(self, points: np.ndarray, radius: float, n_query: int) -> NeighbourList:
        points, radius, n_query = check_query(points, radius, n_query)
        n = points.shape[0]
        if n_query == 0 or n == 0:
            return empty_list(n_query)
        lo = points.min(axis=0)
        hi = points.max(axis=0)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError("points must be finite")
        extent = hi - lo
        scale = float(np.max(np.maximum(np.abs(lo), np.abs(hi))))
        cell = radius * (1.0 + _MARGIN) + 8.0 * float(np.spacing(scale))
        cell = max(cell, float(extent.max()) / (_MAX_DIM - 2))
        dims = (np.floor(extent / cell).astype(np.int64) + 1).clip(1, _MAX_DIM)
        n_cells = int(dims[0]) * int(dims[1]) * int(dims[2])  # Python int: no overflow

        coords, ids = _cell_ids(points, lo, cell, dims)
        dense = n_cells <= _dense_table_limit(n)
        if dense:
            order, cell_start = _counting_sort(ids, n_cells)
            sorted_ids = np.zeros(0, dtype=np.int64)
        else:
            order = np.argsort(ids, kind="stable").astype(np.int32)
            sorted_ids = ids[order]
            cell_start = np.zeros(0, dtype=np.int64)
        spoints, scoords = _gather(points, coords, order)

        r2 = radius * radius
        offsets = np.zeros(n_query + 1, dtype=np.int64)
        none = np.zeros(0, dtype=np.int32)
        _scan(spoints, scoords, order, dims, r2, n_query, dense, cell_start, sorted_ids, offsets, none)
        np.cumsum(offsets, out=offsets)
        indices = np.empty(int(offsets[-1]), dtype=np.int32)
        if indices.shape[0] > 0:
            _scan(spoints, scoords, order, dims, r2, n_query, dense, cell_start, sorted_ids, offsets, indices)
        return NeighbourList(offsets, indices)
