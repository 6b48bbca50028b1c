"""Heat diffusion between flame particles, thesis eqs. 2.39-2.46 (Hochstetter 2017).

eq. 2.39, per-particle conductivity k, viscosity-kernel Laplacian (eq. 2.16)::

    dT_p/dt = 1/(rho_p c) sum_q 4 k_p k_q/(k_p + k_q) m/rho_q (T_q - T_p) lapW(|x_p - x_q|, h)

Both time discretisations are written with one dt-scaled operator ``L`` (rows sum to zero):

* explicit, eq. 2.40-2.41:        T^{n+1} = (I - L) T^n
* backward Euler, eqs. 2.42-2.46: (I + L) T^{n+1} = T^n   (the thesis's ``A = I - D``, ``D = -L``)

with ``L_pq = -a_pq``, ``L_pp = sum_q a_pq`` and ``a_pq`` of eq. 2.44.  All particles share one
mass, so ``a_pq = a_qp`` and ``m (I + L)`` is symmetric positive definite: the form CG and AMG
solve.  This module assembles ``L`` (the host's part: it knows the particles); the thermal
plugins own the numerics that solve with it (plugins/thermal/kernels.py: Jacobi-preconditioned
CG, the Gershgorin bound, power iteration).

The assembly kernel is compiled twice by :func:`flamecli.sph.jit.kernel` (serial below
a :class:`~flamecli.sph.jit.Dispatch`'s ``parallel_min`` rows, parallel above) and writes disjoint rows, so results are
bit-identical whatever the thread count, schedule or threshold.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np
import scipy.sparse as sp

from .jit import DEFAULT, Dispatch, kernel
from .kernels import viscosity_coef, viscosity_laplacian_c
from ..interfaces import HeatProblem, NeighbourList

_U1 = np.uint64(1)



# --------------------------------------------------------------------------- assembly
def assemble(
    x: np.ndarray,
    rho: np.ndarray,
    k: np.ndarray | float,
    mass: float,
    heat_capacity: float,
    h: float,
    dt: float,
    nbrs: NeighbourList,
    n_fluid: int,
    T_old: np.ndarray | None = None,
    dispatch: Dispatch = DEFAULT,
    r_pairs: np.ndarray | None = None,
) -> HeatProblem:
    """The backward-Euler heat problem of the ``n_fluid`` fluid particles (eqs. 2.42-2.46).

    ``x``, ``rho`` and ``k`` (an array or one value) cover at least the fluid particles
    (positions, SPH densities, conductivities); ``nbrs`` lists, for at least the first
    ``n_fluid`` points, neighbours over all points, fluid first and then floor boundary
    particles (indices >= n_fluid).  Boundary entries are never read, so ``x`` may hold the
    fluid particles only.  All particles share one ``mass``.

    **The floor is adiabatic** (a project decision; the thesis is silent): boundary neighbours
    (``j >= n_fluid``) are skipped, so the boundary neither has nor exchanges heat and
    ``sum_p m c T_p`` is conserved exactly by the implicit step.

    Returns ``HeatProblem(L, weights, T_old, dt)`` with ``L`` an ``n_fluid x n_fluid``
    ``scipy.sparse.csr_matrix`` in canonical form (sorted columns, diagonal stored in every
    row, int32 indices) and ``weights = mass * ones``.  ``T_old`` is stored as given; when it
    is omitted it is an empty array and must be set before solving
    (``problem.T_old = T[:n_fluid]``); the solvers check its length.  ``dispatch`` picks the
    kernel's serial or parallel compilation (:class:`~flamecli.sph.jit.Dispatch`).

    ``r_pairs`` (optional, one entry per entry of ``nbrs.indices``): each listed pair's
    distance ``sqrt(dx*dx + dy*dy + dz*dz)`` with ``dx = x[i, 0] - x[j, 0]`` at exactly these
    positions, as :func:`flamecli.sph.pairs.density_pairs` keeps it; the assembly then reads
    it instead of gathering ``x_q`` and taking the square root (the same values, so the same
    matrix, bit for bit).  The caller vouches that the distances are of these positions.
    """
    n = int(n_fluid)
    if nbrs.n_query < n:
        raise ValueError(f"neighbour list covers {nbrs.n_query} points, fewer than n_fluid = {n}")
    if len(x) < n or len(rho) < n:
        raise ValueError(f"x ({len(x)}) and rho ({len(rho)}) must cover the {n} fluid particles")
    if not (dt > 0.0 and mass > 0.0 and heat_capacity > 0.0 and h > 0.0):
        raise ValueError("dt, mass, heat_capacity and h must be positive")
    k_arr = np.broadcast_to(np.asarray(k, dtype=np.float64), (n,)) if np.ndim(k) == 0 else k
    if len(k_arr) < n:
        raise ValueError(f"k ({len(k_arr)}) must cover the {n} fluid particles")
    if int(nbrs.offsets[n]) + n > np.iinfo(np.int32).max:
        raise ValueError("heat operator too large for int32 CSR indices")
    if r_pairs is not None and len(r_pairs) < int(nbrs.offsets[n]):
        raise ValueError(f"r_pairs ({len(r_pairs)}) must cover the {int(nbrs.offsets[n])} listed pairs")
    # Every particle of the flames has the one conductivity the emitter gives it: then the
    # harmonic mean of eq. 2.39 is the same for every pair and is evaluated once, not per
    # pair (the same expression, so the same bits; the general path reads k_p, k_q).
    k_fluid = k_arr[:n]
    uniform = n > 0 and bool(k_fluid.min() == k_fluid.max())
    data, indices, indptr = assemble_csr(
        np.ascontiguousarray(x, dtype=np.float64),
        np.ascontiguousarray(rho, dtype=np.float64),
        np.ascontiguousarray(k_arr, dtype=np.float64),
        float(mass),
        float(heat_capacity),
        float(h),
        float(dt),
        nbrs.offsets,
        nbrs.indices,
        n,
        uniform,
        r_pairs,
        dispatch=dispatch,
    )
    L = sp.csr_matrix((data, indices, indptr), shape=(n, n))
    L.has_canonical_format = True  # sorted, no duplicates: true by construction, not re-checked
    T = np.empty(0) if T_old is None else np.asarray(T_old, dtype=np.float64)
    return HeatProblem(L=L, weights=np.full(n, float(mass)), T_old=T, dt=float(dt))


@nb.njit(cache=True)
def _merged_row(nbr_indices, first, stop, n, p, indices, start, end):
    """Row p of the heat operator's columns from a neighbour row that does not ascend (no
    search gives one; the assembly accepts it): p merged in at its place where the fluid
    neighbours ascend, else every column sorted by insertion.  Returns the diagonal's
    position.  (The assembly's form before the eighth round, for these rows.)"""
    m = start
    diag_at = start
    placed = False
    ascending = True
    last = -1
    for jj in range(first, stop):
        q = nbr_indices[jj]
        if q < n:  # boundary neighbours skipped: adiabatic floor
            ascending &= q > last
            last = q
            if q > p and not placed:
                diag_at = m
                indices[m] = p
                m += _U1
                placed = True
            indices[m] = q
            m += _U1
    if not placed:
        diag_at = m
        indices[m] = p
    if not ascending:
        m = start
        indices[m] = p
        m += _U1
        for jj in range(first, stop):
            q = nbr_indices[jj]
            if q < n:
                # insertion sort: neighbour rows are short (~30-40)
                pos = m
                while pos > start and indices[pos - _U1] > q:
                    indices[pos] = indices[pos - _U1]
                    pos -= _U1
                indices[pos] = q
                m += _U1
        for jj in range(start, end):
            if indices[jj] == p:
                diag_at = jj
    return diag_at


@kernel
def assemble_csr(x, rho, k, mass, c, h, dt, offsets, nbr_indices, n_fluid, uniform_k=False, r_pairs=None):
    """CSR arrays ``(data, indices, indptr)`` of ``L`` (see :func:`assemble`), rows in parallel.

    eq. 2.44 with the thesis's typos read as intended (``Delta`` is dt, ``C`` is c)::

        a_pq = dt/(rho_p c) * 4 k_p k_q/(k_p + k_q) * m/rho_q * lapW(|x_p - x_q|, h)

    evaluated as ``(dt m / c) * hk * lapW * (1/rho_p * 1/rho_q)`` with
    ``hk = 4 (k_p k_q)/(k_p + k_q)``: every product is commutative in p and q, so
    ``a_pq == a_qp`` holds bit for bit and ``m (I + L)`` is exactly symmetric.

    ``uniform_k``: the caller asserts that ``k`` holds one value for all ``n_fluid``
    particles; ``(dt m / c) * hk`` is then evaluated once with ``k_p = k_q = k[0]``, the same
    operations in the same order as per pair, so the same bits, without the per-pair division
    and the gather of ``k_q`` (docs/speed.md).

    ``r_pairs``: the listed pairs' distances at these positions (see :func:`assemble`), read
    by the rows that ascend in place of gathering ``x_q``.
    """
    n = n_fluid
    inv_rho = np.empty(n)
    # pass 1: row lengths (fluid neighbours + the diagonal); also, for a row that ascends in
    # j (the search's contract), how many of its neighbours precede p: its fluid neighbours
    # are then its first entries (a floor point's j exceeds every fluid one) and pass 2
    # copies them in two runs around the diagonal.  Reductions that LLVM vectorises, where
    # pass 2 merged entry by entry (docs/speed.md, eighth round).
    length = np.empty(n, dtype=np.int32)
    below = np.empty(n, dtype=np.int64)  # -1: the row does not ascend (pass 2 merges it)
    for p in nb.prange(n):
        inv_rho[p] = 1.0 / rho[p]
        first = np.uint64(offsets[p])
        stop = np.uint64(offsets[p + 1])
        count = 1
        before = 0
        rises = 0
        for jj in range(first, stop):  # unsigned: see below
            q = nbr_indices[jj]
            count += q < n
            before += q < p
        for jj in range(first + _U1, stop):
            rises += nbr_indices[jj] > nbr_indices[jj - _U1]
        length[p] = count
        below[p] = before if rises + 1 >= np.int64(stop - first) else -1
    indptr = np.empty(n + 1, dtype=np.int32)
    indptr[0] = 0
    for p in range(n):
        indptr[p + 1] = indptr[p] + length[p]
    nnz = indptr[n]
    indices = np.empty(nnz, dtype=np.int32)
    data = np.empty(nnz, dtype=np.float64)
    coef = dt * mass / c
    lap_c = viscosity_coef(h)  # eq. 2.16's constant, once (not per pair)
    coef_hk = 0.0  # (dt m / c) * hk, once, where k is uniform
    conducting = True  # k_p + k_q != 0, for every pair, where k is uniform
    if uniform_k and n > 0:
        k0 = k[0]
        ksum0 = k0 + k0
        conducting = ksum0 != 0.0
        if conducting:
            coef_hk = coef * (4.0 * (k0 * k0) / ksum0)
    # pass 2: columns (sorted), then values in column order.  Unsigned entry and column
    # indices throughout: numba checks a signed index for wrap-around (a negative index counts
    # from the end), a compare and a select per load (see _row_dot in plugins/thermal/kernels.py).
    for p in nb.prange(n):
        start = np.uint64(indptr[p])
        stop = np.uint64(indptr[p + 1])
        if below[p] >= 0:  # an ascending row: its fluid entries, then p at its place
            src = np.uint64(offsets[p])
            n_below = np.uint64(below[p])
            diag_at = start + n_below
            for t in range(n_below):
                indices[start + t] = nbr_indices[src + t]
            indices[diag_at] = p
            for t in range(n_below, stop - start - _U1):
                indices[start + t + _U1] = nbr_indices[src + t]
        else:
            diag_at = _merged_row(nbr_indices, np.uint64(offsets[p]), np.uint64(offsets[p + 1]), n, p,
                                  indices, start, stop)
        kp = k[p]
        xp, yp, zp = x[p, 0], x[p, 1], x[p, 2]
        inv_rho_p = inv_rho[p]
        # Three passes over the row, as in sph/pairs.py's lambda pass: r^2 of each entry
        # (the gathers), then eq. 2.16's Laplacian over the row in a loop LLVM vectorises
        # (the square root, four entries at a time), then the entries and the diagonal's sum
        # in column order.  The same expressions, so the same bits.
        if r_pairs is not None and below[p] >= 0:
            # the distances the density stage kept at these positions (the same bits): an
            # ascending row's entries are its neighbour row's around the diagonal, whose own
            # value the loop below never reads
            src = np.uint64(offsets[p])
            n_below = np.uint64(below[p])
            for t in range(n_below):
                r = r_pairs[src + t]
                data[start + t] = 0.0 if r >= h else lap_c * (h - r)
            for t in range(n_below, stop - start - _U1):
                r = r_pairs[src + t]
                data[start + t + _U1] = 0.0 if r >= h else lap_c * (h - r)
        else:
            for jj in range(start, stop):
                q = np.uint64(indices[jj])
                dx = xp - x[q, 0]
                dy = yp - x[q, 1]
                dz = zp - x[q, 2]
                data[jj] = dx * dx + dy * dy + dz * dz
            for jj in range(start, stop):
                r = math.sqrt(data[jj])
                data[jj] = 0.0 if r >= h else lap_c * (h - r)  # viscosity_laplacian_c, branch-free
        diag = 0.0
        for half in range(2):  # the entries before the diagonal, then those after it
            lo = start if half == 0 else diag_at + _U1
            hi = diag_at if half == 0 else stop
            for jj in range(lo, hi):
                q = np.uint64(indices[jj])
                a = 0.0
                if uniform_k:
                    if conducting:
                        a = coef_hk * data[jj] * (inv_rho_p * inv_rho[q])  # eq. 2.44
                else:
                    kq = k[q]
                    ksum = kp + kq
                    if ksum != 0.0:
                        hk = 4.0 * (kp * kq) / ksum  # harmonic-mean conductivity of eq. 2.39
                        a = coef * hk * data[jj] * (inv_rho_p * inv_rho[q])  # eq. 2.44
                data[jj] = -a
                diag += a
        data[diag_at] = diag
    return data, indices, indptr
