"""The grid search's row kernels before the unsigned-index round (plugins/neighbours/grid.py at
e278df4: ``_rows`` and ``_copy_rows``), and its ``find`` written with them; the preliminaries
(geometry, sort by cell, occupied cells, stencils, reservations) are today's, unchanged since.
Only the kernels, serial (``prange`` as ``range``): tests/solver/test_speed_kernels.py checks
that today's search gives the same offsets and indices bit for bit.  Nothing in flamecli/ or
plugins/ imports this file.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from flamecli.sph.cells import cell_ids, counting_sort, dense_table_limit, geometry
from flamecli_plugins.neighbours.grid import (_CELLS_PER_BLOCK, _RANK_SORT_MAX, _block_reservations, _occupied,
                                              _sorted_points, _stencils)


def find(points, radius, n_query, share):
    """``GridNeighbours.find`` at e278df4 (with its scratch guess ``share``): offsets, indices."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    n = points.shape[0]
    lo, cell, dims, n_cells = geometry(points, radius)
    ids = cell_ids(points, lo, cell, dims)
    dense = n_cells <= dense_table_limit(n)
    if dense:
        order, cell_start = counting_sort(ids, n_cells)
    else:
        order = np.argsort(ids, kind="stable").astype(np.int32)
        cell_start = np.zeros(0, dtype=np.int64)
    sx, sy, sz, sid = _sorted_points(points, ids, order)
    occ_key, occ_start, occ_queries = _occupied(sid, order, n_query)
    run_start, run_stop, size = _stencils(occ_key, occ_start, dims, dense, cell_start)
    own = own_positions(occ_start, run_start, run_stop)
    cap = int(size.max())
    r2 = radius * radius
    block_start = _block_reservations(size, occ_queries, share)
    scratch = np.empty(int(block_start[-1]), dtype=np.int32)
    counts = np.zeros(n_query, dtype=np.int64)
    kept_at = np.empty(n_query, dtype=np.int64)
    no_out = np.zeros(0, dtype=np.int32)
    rows(sx, sy, sz, order, r2, n_query, occ_start, run_start, run_stop, size, own, cap,
         False, block_start, scratch, counts, kept_at, counts, no_out)
    offsets = np.zeros(n_query + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    indices = np.empty(int(offsets[-1]), dtype=np.int32)
    copy_rows(scratch, kept_at, offsets, indices)
    if kept_at.min() < 0:
        rows(sx, sy, sz, order, r2, n_query, occ_start, run_start, run_stop, size, own,
             cap, True, block_start, scratch, counts, kept_at, offsets, indices)
    return offsets, indices


def own_positions(occ_start, run_start, run_stop):
    """Where each occupied cell's own first point lands once its stencil's 9 runs are copied
    one after another (the rows before the eighth round excluded j == i by this position;
    today's production stencils no longer return it): the sizes of the runs before the
    cell's own, the middle run (y and z of the cell itself; runs outside the grid are empty),
    plus the cell's offset within that run."""
    before = (run_stop[:, :4] - run_start[:, :4]).sum(axis=1)
    return before + occ_start[:-1] - run_start[:, 4]


@nb.njit(cache=True)
def rows(sx, sy, sz, order, r2, n_query, occ_start, run_start, run_stop, size, own, cap,
          recompute, block_start, scratch, counts, kept_at, offsets, out):
    """Every query's row, block of cells by block, one thread per block.

    ``recompute`` False (pass 1): ``counts[i]`` for every row, and the sorted row kept in
    its block's scratch area while that has room (``kept_at[i]`` its position, else -1).
    ``recompute`` True (pass 2, rare): the rows with ``kept_at[i] < 0`` written straight to
    ``out[offsets[i]:offsets[i + 1]]``.
    """
    n_occ = occ_start.shape[0] - 1
    n_blocks = (n_occ + _CELLS_PER_BLOCK - 1) // _CELLS_PER_BLOCK
    for b in range(n_blocks):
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
        hit = np.empty(cap, dtype=np.bool_)
        row = np.empty(cap, dtype=np.int32)
        pos = block_start[b]
        room = True
        for c in range(first, last):
            if not todo[c - first]:
                continue
            # the stencil's points, copied once for all the cell's queries
            t = 0
            for r in range(9):
                for m in range(run_start[c, r], run_stop[c, r]):
                    buf_x[t] = sx[m]
                    buf_y[t] = sy[m]
                    buf_z[t] = sz[m]
                    buf_j[t] = order[m]
                    t += 1
            n_cand = size[c]
            # Query points stored in the grid's cell order (``cell_order``) copy into a stencil
            # whose query points (j < n_query) are ascending: every compacted row then has its
            # j < n_query ascending already, and only its other points (a floor, after all
            # of them in j) need ranking.
            ascending = True
            last = -1
            for t in range(n_cand):
                j = np.int64(buf_j[t])
                if j < n_query:
                    ascending &= j > last
                    last = j
            for k in range(occ_start[c], occ_start[c + 1]):
                i = order[k]
                if i >= n_query or (recompute and kept_at[i] >= 0):
                    continue
                xi = sx[k]
                yi = sy[k]
                zi = sz[k]
                for t in range(n_cand):  # the contract's expression, in its order
                    dx = xi - buf_x[t]
                    dy = yi - buf_y[t]
                    dz = zi - buf_z[t]
                    hit[t] = dx * dx + dy * dy + dz * dz < r2
                hit[own[c] + k - occ_start[c]] = False  # j != i
                count = 0
                for t in range(n_cand):  # branch-free compaction
                    row[count] = buf_j[t]
                    count += hit[t]
                if recompute:
                    base = offsets[i]
                    dest = out
                else:
                    counts[i] = count
                    room = room and pos + count <= block_start[b + 1]
                    if not room:
                        kept_at[i] = -1
                        continue
                    kept_at[i] = pos
                    base = pos
                    dest = scratch
                    pos += count
                # Ascending j.  Rank sort for short rows (values are distinct and >= 0):
                # at ~30 its branch-free comparisons beat an insertion sort's branches;
                # it is quadratic, so long rows (compressed fluid) take a quicksort.
                if ascending:
                    n_low = 0
                    for a in range(count):
                        n_low += row[a] < n_query
                    low = 0
                    for a in range(count):
                        v = np.int64(row[a])
                        if v < n_query:
                            dest[base + low] = v
                            low += 1
                        else:  # ranked among the others, after every query point
                            rank = n_low
                            for q in range(count):
                                rank += (np.int64(row[q]) < v) & (row[q] >= n_query)
                            dest[base + rank] = v
                elif count <= _RANK_SORT_MAX:
                    for a in range(count):
                        v = np.int64(row[a])
                        rank = 0
                        for q in range(count):
                            rank -= (np.int64(row[q]) - v) >> 63  # 1 where row[q] < v
                        dest[base + rank] = v
                else:
                    row[:count].sort()
                    dest[base : base + count] = row[:count]


@nb.njit(cache=True)
def copy_rows(scratch, kept_at, offsets, out):
    """Pass 2: the kept rows from the scratch to their final place, in row order."""
    for i in range(kept_at.shape[0]):
        src = kept_at[i]
        if src >= 0:
            base = offsets[i]
            count = offsets[i + 1] - base
            out[base : base + count] = scratch[src : src + count]
