"""The uniform grid of cells of size ``radius`` over a set of points, shared by the grid
neighbour search (plugins/neighbours/grid.py) and the solver's reorder stage: the solver
stores the particles in :func:`cell_order`, the order the search sorts its points into, so
that the search's stencils come out ascending and every pair loop reads its neighbours from
a few contiguous runs, whichever neighbour plugin runs (the storage order, and with it every
result, does not depend on the plugin)."""
from __future__ import annotations

import numba as nb
import numpy as np

from .jit import DEFAULT, Dispatch, kernel

MAX_DIM = 1 << 20  # cells per axis; 2^60 cells in all still fit int64 cell ids
MARGIN = 1e-8  # relative growth of a cell over radius, far above the index rounding
_JIT = dict(cache=True)  # no fastmath: cell indices must round as the search's contract says


def dense_table_limit(n: int) -> int:
    """Largest cell table worth allocating: a few entries per point."""
    return 32 * n + 65536


#: Points a ``prange`` iteration of :func:`bounds` takes; a constant, so the chunks, and with
#: them every result, do not depend on the thread count.
BOUNDS_CHUNK = 4096


@kernel
def bounds(points):
    """Per-axis minimum and maximum, and whether every coordinate is finite.  Each chunk of
    :data:`BOUNDS_CHUNK` points keeps its first smallest (largest) value, as a serial scan
    does, and the chunks are combined in order with the same rule: the serial scan's bits,
    signed zeros included."""
    n = points.shape[0]
    lo = points[0].copy()
    hi = points[0].copy()
    chunks = (n + BOUNDS_CHUNK - 1) // BOUNDS_CHUNK
    part_lo = np.empty((chunks, 3))
    part_hi = np.empty((chunks, 3))
    part_finite = np.empty(chunks, dtype=np.bool_)
    for c in nb.prange(chunks):
        first = c * BOUNDS_CHUNK
        c_lo0, c_lo1, c_lo2 = points[first, 0], points[first, 1], points[first, 2]
        c_hi0, c_hi1, c_hi2 = c_lo0, c_lo1, c_lo2
        finite = True
        for k in range(first, min(n, first + BOUNDS_CHUNK)):
            v0, v1, v2 = points[k, 0], points[k, 1], points[k, 2]
            finite = finite and np.isfinite(v0) and np.isfinite(v1) and np.isfinite(v2)
            c_lo0, c_lo1, c_lo2 = min(c_lo0, v0), min(c_lo1, v1), min(c_lo2, v2)
            c_hi0, c_hi1, c_hi2 = max(c_hi0, v0), max(c_hi1, v1), max(c_hi2, v2)
        part_lo[c, 0], part_lo[c, 1], part_lo[c, 2] = c_lo0, c_lo1, c_lo2
        part_hi[c, 0], part_hi[c, 1], part_hi[c, 2] = c_hi0, c_hi1, c_hi2
        part_finite[c] = finite
    finite = True
    for c in range(chunks):
        finite = finite and part_finite[c]
        for a in range(3):
            lo[a] = min(lo[a], part_lo[c, a])
            hi[a] = max(hi[a], part_hi[c, a])
    return lo, hi, finite


@kernel
def cell_ids(points, lo, cell, dims):
    """Linear cell id of every point (x fastest), coordinates clamped into the grid."""
    n = points.shape[0]
    ids = np.empty(n, dtype=np.int64)
    for k in nb.prange(n):
        cx = min(max(np.int64(np.floor((points[k, 0] - lo[0]) / cell)), 0), dims[0] - 1)
        cy = min(max(np.int64(np.floor((points[k, 1] - lo[1]) / cell)), 0), dims[1] - 1)
        cz = min(max(np.int64(np.floor((points[k, 2] - lo[2]) / cell)), 0), dims[2] - 1)
        ids[k] = cx + dims[0] * (cy + dims[1] * cz)
    return ids


@nb.njit(**_JIT)
def counting_sort(ids, n_cells):
    """Stable order of the points by cell id, and each cell's start in that order."""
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


def geometry(points, radius, dispatch: Dispatch = DEFAULT):
    """The grid over ``points``: its corner, cell size, cells per axis and cell count."""
    lo, hi, finite = bounds(points, dispatch=dispatch)
    if not finite:
        raise ValueError("points must be finite")
    extent = hi - lo
    scale = float(max(np.abs(lo).max(), np.abs(hi).max()))
    cell = radius * (1.0 + MARGIN) + 8.0 * float(np.spacing(scale))
    cell = max(cell, float(extent.max()) / (MAX_DIM - 2))
    dims = (np.floor(extent / cell).astype(np.int64) + 1).clip(1, MAX_DIM)
    n_cells = int(dims[0]) * int(dims[1]) * int(dims[2])  # Python int: no overflow
    return lo, cell, dims, n_cells


def cell_order(points: np.ndarray, radius: float, n_query: int, dispatch: Dispatch = DEFAULT) -> np.ndarray:
    """The order of the first ``n_query`` points by the cell the grid search gives them (stable;
    x fastest), over the grid of all ``points``: points stored in this order come out of the
    search's next call on the same points with ascending stencils, so their rows need no
    sort, and every pair loop over the rows reads its neighbours from a few contiguous runs.
    Speed only."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    n_query = int(n_query)
    if n_query == 0:
        return np.zeros(0, dtype=np.int64)
    lo, cell, dims, n_cells = geometry(points, radius, dispatch)
    ids = cell_ids(points[:n_query], lo, cell, dims, dispatch=dispatch)
    if n_cells <= dense_table_limit(points.shape[0]):
        return counting_sort(ids, n_cells)[0].astype(np.int64)
    return np.argsort(ids, kind="stable")
