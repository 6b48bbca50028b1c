"""Uniform-grid neighbour search (cell size = radius, 27-cell stencil), compiled with numba.

1. Cells of size ``radius`` over the occupied bounding box of the points, plus a margin
   (1e-8 relative, and a few ulps of the coordinates) so that rounding in a cell index can
   never put two points closer than ``radius`` more than one cell apart.  An axis has at
   most 2^20 cells (cells grow beyond ``radius`` past that), so cell ids fit int64.
2. Points sorted by cell id (x fastest), stably: a counting sort over a dense table of
   cells, or, for a huge sparse box, a merge sort, with binary searches over the occupied
   cells in place of the table (no allocation proportional to the box's volume).
3. Rows, cell by cell: the points of a cell's 27-cell stencil (9 runs, since cells x-1..x+1
   are adjacent in the sorted order) are copied once into a small contiguous buffer; each
   query of the cell tests the whole buffer in one vectorisable loop, compacts its hits and
   ranks them by ascending j.
4. Two passes with a prefix sum between them.  Pass 1 counts every row exactly and also
   keeps the sorted row in a scratch area reserved per block of cells (its size is a
   guess); pass 2 copies each row to its final place, and recomputes the rows of any block
   whose guess was too small.  The guess only changes speed, never the result.

No atomics, no shared appends: each row is computed by one thread from data fixed before
the pass, so the arrays are bit-identical for any thread count.  Membership is the shared
contract ``d2 < radius * radius`` of ``neighbours_brute``; rows are by ascending j.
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
_CELLS_PER_BLOCK = 16  # a unit of parallel work and of scratch reservation
_JIT = dict(cache=True)


def _dense_table_limit(n: int) -> int:
    """Largest cell table worth allocating: a few entries per point."""
    return 32 * n + 65536


# --------------------------------------------------------------------------- sorting by cell
@nb.njit(**_JIT)
def _cell_ids(points, lo, cell, dims):
    """Linear cell id of every point (x fastest), coordinates clamped into the grid."""
    n = points.shape[0]
    ids = np.empty(n, dtype=np.int64)
    for k in range(n):
        cx = min(max(np.int64(np.floor((points[k, 0] - lo[0]) / cell)), 0), dims[0] - 1)
        cy = min(max(np.int64(np.floor((points[k, 1] - lo[1]) / cell)), 0), dims[1] - 1)
        cz = min(max(np.int64(np.floor((points[k, 2] - lo[2]) / cell)), 0), dims[2] - 1)
        ids[k] = cx + dims[0] * (cy + dims[1] * cz)
    return ids


@nb.njit(**_JIT)
def _counting_sort(ids, n_cells):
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


@nb.njit(**_JIT)
def _sorted_points(points, ids, order):
    """Coordinates (one array per axis) and cell ids in sorted order."""
    n = order.shape[0]
    sx = np.empty(n)
    sy = np.empty(n)
    sz = np.empty(n)
    sid = np.empty(n, dtype=np.int64)
    for k in range(n):
        src = order[k]
        sx[k] = points[src, 0]
        sy[k] = points[src, 1]
        sz[k] = points[src, 2]
        sid[k] = ids[src]
    return sx, sy, sz, sid


@nb.njit(**_JIT)
def _occupied(sid, order, n_query):
    """Occupied cells in sorted order: ids, starts (n_occ + 1) and query counts."""
    n = sid.shape[0]
    n_occ = 1
    for k in range(1, n):
        n_occ += sid[k] != sid[k - 1]
    occ_key = np.empty(n_occ, dtype=np.int64)
    occ_start = np.empty(n_occ + 1, dtype=np.int64)
    occ_queries = np.zeros(n_occ, dtype=np.int64)
    c = -1
    for k in range(n):
        if k == 0 or sid[k] != sid[k - 1]:
            c += 1
            occ_key[c] = sid[k]
            occ_start[c] = k
        occ_queries[c] += order[k] < n_query
    occ_start[n_occ] = n
    return occ_key, occ_start, occ_queries


# --------------------------------------------------------------------------- stencils
@nb.njit(inline="always", **_JIT)
def _first_at_least(key, dense, cell_start, occ_key, occ_start):
    """First sorted position whose cell id is >= key."""
    if dense:
        return cell_start[key]
    lo = 0
    hi = occ_key.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if occ_key[mid] < key:
            lo = mid + 1
        else:
            hi = mid
    return occ_start[lo]


@nb.njit(inline="always", **_JIT)
def _stencil_runs(c, dims, occ_key, occ_start, dense, cell_start, run_start, run_stop):
    """The (up to 9) sorted runs [start, stop) of cell c's 27-cell stencil.

    Returns the number of runs, the number of points in them, and the buffer position of
    cell c's own first point once the runs are copied one after another.
    """
    key = occ_key[c]
    cx = key % dims[0]
    cy = (key // dims[0]) % dims[1]
    cz = key // (dims[0] * dims[1])
    x_lo = max(cx - 1, 0)
    x_hi = min(cx + 1, dims[0] - 1)
    n_runs = 0
    size = 0
    own = 0
    for zz in range(max(cz - 1, 0), min(cz + 2, dims[2])):
        for yy in range(max(cy - 1, 0), min(cy + 2, dims[1])):
            row = dims[0] * (yy + dims[1] * zz)
            start = _first_at_least(row + x_lo, dense, cell_start, occ_key, occ_start)
            stop = _first_at_least(row + x_hi + 1, dense, cell_start, occ_key, occ_start)
            if yy == cy and zz == cz:
                own = size + occ_start[c] - start
            run_start[n_runs] = start
            run_stop[n_runs] = stop
            n_runs += 1
            size += stop - start
    return n_runs, size, own


@nb.njit(**_JIT)
def _stencil_sizes(dims, occ_key, occ_start, dense, cell_start):
    """Points in each occupied cell's stencil."""
    n_occ = occ_key.shape[0]
    sizes = np.empty(n_occ, dtype=np.int64)
    run_start = np.empty(9, dtype=np.int64)
    run_stop = np.empty(9, dtype=np.int64)
    for c in range(n_occ):
        sizes[c] = _stencil_runs(c, dims, occ_key, occ_start, dense, cell_start, run_start, run_stop)[1]
    return sizes


@nb.njit(inline="always", **_JIT)
def _load_stencil(c, sx, sy, sz, order, dims, occ_key, occ_start, dense, cell_start, buf_x, buf_y, buf_z, buf_j):
    """Copy cell c's stencil points into the buffers; returns (size, own position)."""
    run_start = np.empty(9, dtype=np.int64)
    run_stop = np.empty(9, dtype=np.int64)
    n_runs, size, own = _stencil_runs(c, dims, occ_key, occ_start, dense, cell_start, run_start, run_stop)
    t = 0
    for r in range(n_runs):
        for m in range(run_start[r], run_stop[r]):
            buf_x[t] = sx[m]
            buf_y[t] = sy[m]
            buf_z[t] = sz[m]
            buf_j[t] = order[m]
            t += 1
    return size, own


@nb.njit(inline="always", **_JIT)
def _row(xi, yi, zi, self_at, size, r2, buf_x, buf_y, buf_z, buf_j, hit, row):
    """Neighbours of one query among the loaded stencil, unsorted, into ``row``; count."""
    for t in range(size):  # the contract's expression, in its order
        dx = xi - buf_x[t]
        dy = yi - buf_y[t]
        dz = zi - buf_z[t]
        hit[t] = dx * dx + dy * dy + dz * dz < r2
    hit[self_at] = False  # j != i
    count = 0
    for t in range(size):  # branch-free compaction
        row[count] = buf_j[t]
        count += hit[t]
    return count


@nb.njit(inline="always", **_JIT)
def _rank_into(row, count, out, base):
    """Write ``row[:count]`` (distinct values) to ``out[base:]`` in ascending order.

    Rank sort: for rows of ~30 the branch-free O(count^2) comparisons beat an insertion
    sort's mispredicted branches.
    """
    for a in range(count):
        v = row[a]
        rank = 0
        for b in range(count):
            rank += row[b] < v
        out[base + rank] = v


# --------------------------------------------------------------------------- the two passes
@nb.njit(parallel=True, **_JIT)
def _pass_count(sx, sy, sz, order, dims, r2, n_query, occ_key, occ_start, dense, cell_start,
                cap, block_start, scratch, counts, kept_at):
    """Pass 1: exact count of every row; sorted rows kept in their block's scratch area
    while it has room (``kept_at[i]`` = position, or -1)."""
    n_occ = occ_key.shape[0]
    n_blocks = block_start.shape[0] - 1
    for b in nb.prange(n_blocks):
        buf_x = np.empty(cap)
        buf_y = np.empty(cap)
        buf_z = np.empty(cap)
        buf_j = np.empty(cap, dtype=np.int32)
        hit = np.empty(cap, dtype=np.bool_)
        row = np.empty(cap, dtype=np.int32)
        pos = block_start[b]
        room = True
        for c in range(b * _CELLS_PER_BLOCK, min(n_occ, (b + 1) * _CELLS_PER_BLOCK)):
            size, own = _load_stencil(c, sx, sy, sz, order, dims, occ_key, occ_start, dense,
                                      cell_start, buf_x, buf_y, buf_z, buf_j)
            for k in range(occ_start[c], occ_start[c + 1]):
                i = order[k]
                if i >= n_query:
                    continue
                self_at = own + k - occ_start[c]
                count = _row(sx[k], sy[k], sz[k], self_at, size, r2, buf_x, buf_y, buf_z, buf_j, hit, row)
                counts[i] = count
                room = room and pos + count <= block_start[b + 1]
                if room:
                    _rank_into(row, count, scratch, pos)
                    kept_at[i] = pos
                    pos += count
                else:
                    kept_at[i] = -1


@nb.njit(parallel=True, **_JIT)
def _pass_fill(sx, sy, sz, order, dims, r2, n_query, occ_key, occ_start, dense, cell_start,
               cap, n_blocks, scratch, kept_at, offsets, out):
    """Pass 2: every row to ``out[offsets[i]:offsets[i+1]]``, copied or recomputed."""
    n_occ = occ_key.shape[0]
    for b in nb.prange(n_blocks):
        buf_x = np.empty(0)
        buf_y = np.empty(0)
        buf_z = np.empty(0)
        buf_j = np.empty(0, dtype=np.int32)
        hit = np.empty(0, dtype=np.bool_)
        row = np.empty(0, dtype=np.int32)
        for c in range(b * _CELLS_PER_BLOCK, min(n_occ, (b + 1) * _CELLS_PER_BLOCK)):
            loaded = False
            size = 0
            own = 0
            for k in range(occ_start[c], occ_start[c + 1]):
                i = order[k]
                if i >= n_query:
                    continue
                base = offsets[i]
                count = offsets[i + 1] - base
                src = kept_at[i]
                if src >= 0:
                    for a in range(count):
                        out[base + a] = scratch[src + a]
                    continue
                if not loaded:  # a block whose scratch guess was too small
                    if buf_x.shape[0] == 0:
                        buf_x = np.empty(cap)
                        buf_y = np.empty(cap)
                        buf_z = np.empty(cap)
                        buf_j = np.empty(cap, dtype=np.int32)
                        hit = np.empty(cap, dtype=np.bool_)
                        row = np.empty(cap, dtype=np.int32)
                    size, own = _load_stencil(c, sx, sy, sz, order, dims, occ_key, occ_start, dense,
                                              cell_start, buf_x, buf_y, buf_z, buf_j)
                    loaded = True
                self_at = own + k - occ_start[c]
                _row(sx[k], sy[k], sz[k], self_at, size, r2, buf_x, buf_y, buf_z, buf_j, hit, row)
                _rank_into(row, count, out, base)


@nb.njit(**_JIT)
def _block_reservations(sizes, occ_queries, share):
    """Scratch start of each block: its queries times a guessed share of their stencils."""
    n_occ = sizes.shape[0]
    n_blocks = (n_occ + _CELLS_PER_BLOCK - 1) // _CELLS_PER_BLOCK
    block_start = np.zeros(n_blocks + 1, dtype=np.int64)
    for c in range(n_occ):
        guess = min(sizes[c] - 1, np.int64(share * sizes[c]) + 4)
        block_start[c // _CELLS_PER_BLOCK + 1] += occ_queries[c] * guess
    for b in range(n_blocks):
        block_start[b + 1] += block_start[b]
    return block_start


# --------------------------------------------------------------------------- the plugin
class GridNeighbours:
    """Uniform grid of cell size ``radius``; rows by ascending j, deterministic."""

    name = "grid"
    params: tuple[Param, ...] = ()

    def __init__(self, **settings: Any) -> None:
        reject_settings(self.name, settings)
        # Guessed share of a stencil's points that are neighbours (a sphere fills 4.19/27 of
        # the 3x3x3 cells at uniform density); learnt from the last call.  Speed only.
        self._share = 0.25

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

        ids = _cell_ids(points, lo, cell, dims)
        dense = n_cells <= _dense_table_limit(n)
        if dense:
            order, cell_start = _counting_sort(ids, n_cells)
        else:
            order = np.argsort(ids, kind="stable").astype(np.int32)
            cell_start = np.zeros(0, dtype=np.int64)
        sx, sy, sz, sid = _sorted_points(points, ids, order)
        occ_key, occ_start, occ_queries = _occupied(sid, order, n_query)
        sizes = _stencil_sizes(dims, occ_key, occ_start, dense, cell_start)
        cap = int(sizes.max())

        r2 = radius * radius
        block_start = _block_reservations(sizes, occ_queries, self._share)
        scratch = np.empty(int(block_start[-1]), dtype=np.int32)
        counts = np.zeros(n_query, dtype=np.int64)
        kept_at = np.empty(n_query, dtype=np.int64)
        _pass_count(sx, sy, sz, order, dims, r2, n_query, occ_key, occ_start, dense, cell_start,
                    cap, block_start, scratch, counts, kept_at)
        offsets = np.zeros(n_query + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        indices = np.empty(int(offsets[-1]), dtype=np.int32)
        if indices.shape[0] > 0:
            _pass_fill(sx, sy, sz, order, dims, r2, n_query, occ_key, occ_start, dense, cell_start,
                       cap, len(block_start) - 1, scratch, kept_at, offsets, indices)
        candidates = float(np.dot(sizes - 1, occ_queries))
        if candidates > 0:
            self._share = min(1.0, 1.2 * indices.shape[0] / candidates + 0.02)
        return NeighbourList(offsets, indices)
