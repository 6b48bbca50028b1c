"""Uniform-grid neighbour search (cell size = radius, 27-cell stencil), compiled with numba.

1. Cells of size ``radius`` over the occupied bounding box of the points, plus a margin
   (1e-8 relative, and a few ulps of the coordinates) so that rounding in a cell index can
   never put two points closer than ``radius`` more than one cell apart.  An axis has at
   most 2^20 cells (cells grow beyond ``radius`` past that), so cell ids fit int64.
2. Points sorted by cell id (x fastest), stably: a counting sort over a dense table of
   cells, or, for a huge sparse box, a stable argsort, with binary searches over the
   occupied cells in place of the table (no allocation proportional to the box's volume).
3. Rows, cell by cell: the points of a cell's 27-cell stencil (9 runs, since cells x-1..x+1
   are adjacent in the sorted order) are copied once into a small contiguous buffer, less
   those that no query of the cell can reach (farther than the radius, with a margin, from
   the box of its queries); each query of the cell tests the whole buffer in one
   vectorisable loop, compacts its hits and ranks them by ascending j.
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

from flamecli.sph import cells
from flamecli.sph.cells import cell_ids as _cell_ids, counting_sort as _counting_sort
from flamecli.sph.cells import dense_table_limit as _dense_table_limit, geometry as _geometry
from flamecli.sph.jit import DEFAULT, kernel
from flamecli.config.params import Param
from flamecli.interfaces import NeighbourList, check_query, empty_list, reject_settings


_CELLS_PER_BLOCK = 16  # a unit of parallel work and of scratch reservation
_RANK_SORT_MAX = 256  # longest row sorted by ranks (measured crossover with quicksort ~300)
_BLOCKS_PER_CHUNK = 4  # blocks a thread takes at a time (dynamic scheduling: balance)
_JIT = dict(cache=True)  # no fastmath: the distance test must round as the contract says
_U0 = np.uint64(0)
_U1 = np.uint64(1)



# Numba note: the hot loops below are written out inside a few kernels on purpose.  A helper
# that takes arrays and contains a loop costs reference-count traffic on every call, which
# measured 10-40x slower here than the same code written in place.

# --------------------------------------------------------------------------- sorting by cell
@kernel(size_arg=2)
def _sorted_points(points, ids, order):
    """Coordinates (one array per axis) and cell ids in sorted order."""
    n = order.shape[0]
    sx = np.empty(n)
    sy = np.empty(n)
    sz = np.empty(n)
    sid = np.empty(n, dtype=np.int64)
    for k in nb.prange(n):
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
@kernel
def _stencils(occ_key, occ_start, dims, dense, cell_start):
    """The 9 sorted runs [start, stop) of each occupied cell's 27-cell stencil.

    A run is one (y, z) row of cells x-1..x+1, adjacent in the sorted order; rows outside
    the grid are empty runs.  Also returns each stencil's size.  ``dense`` looks a cell up
    in ``cell_start``; otherwise by binary search over the occupied cells.
    """
    n_occ = occ_key.shape[0]
    run_start = np.zeros((n_occ, 9), dtype=np.int64)
    run_stop = np.zeros((n_occ, 9), dtype=np.int64)
    size = np.zeros(n_occ, dtype=np.int64)
    for c in nb.prange(n_occ):  # each cell writes its own rows
        key = occ_key[c]
        cx = key % dims[0]
        cy = (key // dims[0]) % dims[1]
        cz = key // (dims[0] * dims[1])
        x_lo = max(cx - 1, 0)
        x_hi = min(cx + 1, dims[0] - 1)
        r = 0
        for zz in range(cz - 1, cz + 2):
            for yy in range(cy - 1, cy + 2):
                if 0 <= yy < dims[1] and 0 <= zz < dims[2]:
                    row = dims[0] * (yy + dims[1] * zz)
                    for e in range(2):
                        bound = row + x_lo if e == 0 else row + x_hi + 1
                        if dense:
                            found = cell_start[bound]
                        else:  # the first occupied cell with id >= bound
                            lo = 0
                            hi = n_occ
                            while lo < hi:
                                mid = (lo + hi) >> 1
                                if occ_key[mid] < bound:
                                    lo = mid + 1
                                else:
                                    hi = mid
                            found = occ_start[lo]
                        if e == 0:
                            run_start[c, r] = found
                        else:
                            run_stop[c, r] = found
                    size[c] += run_stop[c, r] - run_start[c, r]
                r += 1
    return run_start, run_stop, size


@nb.njit(**_JIT)
def _block_reservations(size, occ_queries, share):
    """Scratch start of each block of cells: its queries times a guessed share of their
    stencils (never more than a stencil holds)."""
    n_occ = size.shape[0]
    n_blocks = (n_occ + _CELLS_PER_BLOCK - 1) // _CELLS_PER_BLOCK
    block_start = np.zeros(n_blocks + 1, dtype=np.int64)
    for c in range(n_occ):
        guess = min(size[c] - 1, np.int64(share * size[c]) + 4)
        block_start[c // _CELLS_PER_BLOCK + 1] += occ_queries[c] * guess
    for b in range(n_blocks):
        block_start[b + 1] += block_start[b]
    return block_start


# --------------------------------------------------------------------------- rows
@kernel
def _rows(sx, sy, sz, order, r2, n_query, occ_start, run_start, run_stop, size, cap,
          recompute, block_start, scratch, counts, kept_at, offsets, out):
    """Every query's row, block of cells by block, one thread per block.

    ``recompute`` False (pass 1): ``counts[i]`` for every row, and the sorted row kept in
    its block's scratch area while that has room (``kept_at[i]`` its position, else -1).
    ``recompute`` True (pass 2, rare): the rows with ``kept_at[i] < 0`` written straight to
    ``out[offsets[i]:offsets[i + 1]]``.
    """
    n_occ = occ_start.shape[0] - 1
    n_blocks = (n_occ + _CELLS_PER_BLOCK - 1) // _CELLS_PER_BLOCK
    r2_far = r2 * (1.0 + 1e-6)  # the stencil's pruning radius^2 (see below)
    for b in nb.prange(n_blocks):
        first = b * _CELLS_PER_BLOCK
        last = min(n_occ, first + _CELLS_PER_BLOCK)
        todo = np.zeros(last - first, dtype=np.bool_)  # cells with rows to compute
        for c in range(first, last):
            for k in range(occ_start[c], occ_start[c + 1]):
                i = order[k]
                todo[c - first] |= i < n_query and not (recompute and kept_at[i] >= 0)
        if not todo.any():
            continue
        buf_x = np.empty(cap)
        buf_y = np.empty(cap)
        buf_z = np.empty(cap)
        buf_j = np.empty(cap, dtype=np.int32)
        hit = np.empty(cap, dtype=np.uint64)
        row = np.empty(cap, dtype=np.int32)
        fl = np.empty(cap, dtype=np.int32)  # a row's floor points, to rank among themselves
        pos = block_start[b]
        room = True
        # Unsigned indices in the loops over a stencil: numba checks a signed index for
        # wrap-around (a negative index counts from the end), which keeps LLVM from
        # vectorising these short loops; nothing here is negative.
        for c in range(first, last):
            if not todo[c - first]:
                continue
            # The stencil's points, copied once for all the cell's queries, less those farther
            # than the radius (by a margin, r2_far) from the box of the cell's queries: no
            # query of the cell can take them (about 40% of a flame's candidates), and the
            # order of the rest is kept, so every row is the same (docs/speed.md, eighth
            # round).  Conservative: for a query q in the box, each |x_q - x_j| >= the box's
            # gap on that axis, and the test's roundings move its r^2 by ~1e-16 relative, far
            # inside the margin.
            qlx = np.inf
            qly = np.inf
            qlz = np.inf
            qhx = -np.inf
            qhy = -np.inf
            qhz = -np.inf
            for k in range(occ_start[c], occ_start[c + 1]):
                if order[k] < n_query:
                    qlx = min(qlx, sx[k])
                    qhx = max(qhx, sx[k])
                    qly = min(qly, sy[k])
                    qhy = max(qhy, sy[k])
                    qlz = min(qlz, sz[k])
                    qhz = max(qhz, sz[k])
            t = _U0
            for r in range(9):
                for m in range(np.uint64(run_start[c, r]), np.uint64(run_stop[c, r])):
                    px = sx[m]
                    py = sy[m]
                    pz = sz[m]
                    buf_x[t] = px
                    buf_y[t] = py
                    buf_z[t] = pz
                    buf_j[t] = order[m]
                    gx = max(max(qlx - px, px - qhx), 0.0)
                    gy = max(max(qly - py, py - qhy), 0.0)
                    gz = max(max(qlz - pz, pz - qhz), 0.0)
                    t += np.uint64(gx * gx + gy * gy + gz * gz < r2_far)  # kept: the next one goes after it
            n_cand = t
            # Query points stored in the grid's cell order (``cell_order``) copy into a stencil
            # whose query points (j < n_query) are ascending: every compacted row then has its
            # j < n_query ascending already, and only its other points (a floor, after all
            # of them in j) need ranking, among themselves.
            ascending = True
            floor = False
            last_j = -1
            for t in range(n_cand):
                j = np.int64(buf_j[t])
                if j < n_query:
                    ascending &= j > last_j
                    last_j = j
                else:
                    floor = True
            for k in range(occ_start[c], occ_start[c + 1]):
                i = order[k]
                if i >= n_query or (recompute and kept_at[i] >= 0):
                    continue
                xi = sx[k]
                yi = sy[k]
                zi = sz[k]
                for t in range(n_cand):  # the contract's expression, in its order; j != i
                    dx = xi - buf_x[t]
                    dy = yi - buf_y[t]
                    dz = zi - buf_z[t]
                    hit[t] = np.uint64(dx * dx + dy * dy + dz * dz < r2) & np.uint64(buf_j[t] != i)
                count = _U0
                for t in range(n_cand):  # branch-free compaction
                    row[count] = buf_j[t]
                    count += hit[t]
                if recompute:
                    base = np.uint64(offsets[i])
                    dest = out
                else:
                    counts[i] = np.int64(count)
                    room = room and pos + np.int64(count) <= block_start[b + 1]
                    if not room:
                        kept_at[i] = -1
                        continue
                    kept_at[i] = pos
                    base = np.uint64(pos)
                    dest = scratch
                    pos += np.int64(count)
                # Ascending j.  Rank sort for short rows (values are distinct and >= 0):
                # at ~30 its branch-free comparisons beat an insertion sort's branches;
                # it is quadratic, so long rows (compressed fluid) take a quicksort.
                if ascending and not floor:  # sorted as it stands
                    for a in range(count):
                        dest[base + a] = row[a]
                elif ascending:
                    low = _U0
                    n_floor = _U0
                    for a in range(count):
                        v = row[a]
                        if v < n_query:
                            dest[base + low] = v
                            low += _U1
                        else:
                            fl[n_floor] = v
                            n_floor += _U1
                    for a in range(n_floor):  # ranked among the floor points, after every query point
                        v = fl[a]
                        rank = low
                        for q in range(n_floor):
                            rank += np.uint64(fl[q] < v)
                        dest[base + rank] = v
                elif count <= _RANK_SORT_MAX:
                    for a in range(count):
                        v = np.int64(row[a])
                        rank = 0
                        for q in range(count):
                            rank -= (np.int64(row[q]) - v) >> 63  # 1 where row[q] < v
                        dest[base + np.uint64(rank)] = v
                else:
                    row[:count].sort()
                    dest[base : base + count] = row[:count]


@kernel(size_arg=1)
def _copy_rows(scratch, kept_at, offsets, out):
    """Pass 2: the kept rows from the scratch to their final place, in row order."""
    for i in nb.prange(kept_at.shape[0]):
        src = kept_at[i]
        if src >= 0:
            base = np.uint64(offsets[i])
            from_ = np.uint64(src)
            for a in range(np.uint64(offsets[i + 1]) - base):  # unsigned: no wrap-around checks
                out[base + a] = scratch[from_ + a]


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
        # serial or parallel compilations, by size: the host's policy (Simulation hands it)
        self.dispatch = DEFAULT

    def cell_order(self, points: np.ndarray, radius: float, n_query: int) -> np.ndarray:
        """:func:`flamecli.sph.cells.cell_order`: the order the solver stores its particles in."""
        points, radius, n_query = check_query(points, radius, n_query)
        return cells.cell_order(points, radius, n_query, self.dispatch)

    def find(self, points: np.ndarray, radius: float, n_query: int) -> NeighbourList:
        points, radius, n_query = check_query(points, radius, n_query)
        n = points.shape[0]
        if n_query == 0 or n == 0:
            return empty_list(n_query)
        d = self.dispatch
        lo, cell, dims, n_cells = _geometry(points, radius, d)
        ids = _cell_ids(points, lo, cell, dims, dispatch=d)
        dense = n_cells <= _dense_table_limit(n)
        if dense:
            order, cell_start = _counting_sort(ids, n_cells)
        else:
            order = np.argsort(ids, kind="stable").astype(np.int32)
            cell_start = np.zeros(0, dtype=np.int64)
        sx, sy, sz, sid = _sorted_points(points, ids, order, dispatch=d)
        occ_key, occ_start, occ_queries = _occupied(sid, order, n_query)
        run_start, run_stop, size = _stencils(occ_key, occ_start, dims, dense, cell_start, dispatch=d)
        cap = int(size.max())

        # pass 1: count every row (and keep it, sorted, where the scratch has room)
        r2 = radius * radius
        block_start = _block_reservations(size, occ_queries, self._share)
        scratch = np.empty(int(block_start[-1]), dtype=np.int32)
        counts = np.zeros(n_query, dtype=np.int64)
        kept_at = np.empty(n_query, dtype=np.int64)
        no_out = np.zeros(0, dtype=np.int32)
        # blocks differ in work: threads take a few at a time, not a fixed half each
        with nb.parallel_chunksize(_BLOCKS_PER_CHUNK):
            _rows(sx, sy, sz, order, r2, n_query, occ_start, run_start, run_stop, size, cap,
                  False, block_start, scratch, counts, kept_at, counts, no_out, dispatch=self.dispatch)
        offsets = np.zeros(n_query + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        # pass 2: every row to its place
        indices = np.empty(int(offsets[-1]), dtype=np.int32)
        _copy_rows(scratch, kept_at, offsets, indices, dispatch=self.dispatch)
        if kept_at.min() < 0:
            with nb.parallel_chunksize(_BLOCKS_PER_CHUNK):
                _rows(sx, sy, sz, order, r2, n_query, occ_start, run_start, run_stop, size,
                      cap, True, block_start, scratch, counts, kept_at, offsets, indices, dispatch=self.dispatch)

        candidates = float(np.dot(size - 1, occ_queries))
        if candidates > 0:
            self._share = min(1.0, 1.2 * indices.shape[0] / candidates + 0.02)
        return NeighbourList(offsets, indices)
