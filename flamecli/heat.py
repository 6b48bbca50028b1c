"""Heat diffusion between flame particles, thesis eqs. 2.39-2.46 (Hochstetter 2017).

eq. 2.39, per-particle conductivity k, viscosity-kernel Laplacian (eq. 2.16)::

    dT_p/dt = 1/(rho_p c) sum_q 4 k_p k_q/(k_p + k_q) m/rho_q (T_q - T_p) lapW(|x_p - x_q|, h)

Both time discretisations are written with one dt-scaled operator ``L`` (rows sum to zero):

* explicit, eq. 2.40-2.41:        T^{n+1} = (I - L) T^n
* backward Euler, eqs. 2.42-2.46: (I + L) T^{n+1} = T^n   (the thesis's ``A = I - D``, ``D = -L``)

with ``L_pq = -a_pq``, ``L_pp = sum_q a_pq`` and ``a_pq`` of eq. 2.44.  All particles share one
mass, so ``a_pq = a_qp`` and ``m (I + L)`` is symmetric positive definite: the form CG and AMG
solve.  This module assembles ``L`` and holds the small deterministic numba kernels the thermal
plugins share (Jacobi-preconditioned CG, the Gershgorin bound, power iteration).

Every kernel is compiled twice by :func:`flamecli.jit.kernel` (serial below
``jit.PARALLEL_MIN`` rows, parallel above), and keeps all its ``prange`` loops in its own
body, so that the serial compilation never starts numba's thread team.  Determinism: every
parallel loop writes disjoint rows, and every reduction (dot product, norm) is summed in
fixed chunks of :data:`CHUNK` rows whose partial sums are then added serially, so results
are bit-identical whatever the thread count, schedule or threshold.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np
import scipy.sparse as sp

from .jit import kernel
from .kernels import viscosity_laplacian
from .plugins import HeatProblem, NeighbourList

#: Reductions are summed in chunks of this many rows (then serially over the chunks); a
#: constant, so the summation order, and with it every result, is independent of threads.
CHUNK = 256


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
    (``problem.T_old = T[:n_fluid]``); the solvers check its length.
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
    )
    L = sp.csr_matrix((data, indices, indptr), shape=(n, n))
    L.has_canonical_format = True  # sorted, no duplicates: true by construction, not re-checked
    T = np.empty(0) if T_old is None else np.asarray(T_old, dtype=np.float64)
    return HeatProblem(L=L, weights=np.full(n, float(mass)), T_old=T, dt=float(dt))


@kernel
def assemble_csr(x, rho, k, mass, c, h, dt, offsets, nbr_indices, n_fluid):
    """CSR arrays ``(data, indices, indptr)`` of ``L`` (see :func:`assemble`), rows in parallel.

    eq. 2.44 with the thesis's typos read as intended (``Delta`` is dt, ``C`` is c)::

        a_pq = dt/(rho_p c) * 4 k_p k_q/(k_p + k_q) * m/rho_q * lapW(|x_p - x_q|, h)

    evaluated as ``(dt m / c) * hk * lapW * (1/rho_p * 1/rho_q)`` with
    ``hk = 4 (k_p k_q)/(k_p + k_q)``: every product is commutative in p and q, so
    ``a_pq == a_qp`` holds bit for bit and ``m (I + L)`` is exactly symmetric.
    """
    n = n_fluid
    inv_rho = np.empty(n)
    # pass 1: row lengths (fluid neighbours + the diagonal)
    length = np.empty(n, dtype=np.int32)
    for p in nb.prange(n):
        inv_rho[p] = 1.0 / rho[p]
        count = 1
        for jj in range(offsets[p], offsets[p + 1]):
            if nbr_indices[jj] < n:
                count += 1
        length[p] = count
    indptr = np.empty(n + 1, dtype=np.int32)
    indptr[0] = 0
    for p in range(n):
        indptr[p + 1] = indptr[p] + length[p]
    nnz = indptr[n]
    indices = np.empty(nnz, dtype=np.int32)
    data = np.empty(nnz, dtype=np.float64)
    coef = dt * mass / c
    # pass 2: columns (sorted), then values in column order
    for p in nb.prange(n):
        start = indptr[p]
        m = start
        indices[m] = p
        m += 1
        for jj in range(offsets[p], offsets[p + 1]):
            q = nbr_indices[jj]
            if q < n:  # boundary neighbours skipped: adiabatic floor
                # insertion sort: neighbour rows are short (~30-40) and often already sorted
                pos = m
                while pos > start and indices[pos - 1] > q:
                    indices[pos] = indices[pos - 1]
                    pos -= 1
                indices[pos] = q
                m += 1
        kp = k[p]
        xp, yp, zp = x[p, 0], x[p, 1], x[p, 2]
        # unsigned entry and column indices: no wraparound checks (see _row_dot)
        diag_at = np.uint64(start)
        diag = 0.0
        for jj in range(np.uint64(start), np.uint64(indptr[p + 1])):
            q = np.uint64(indices[jj])
            if q == p:
                diag_at = jj
                continue
            dx = xp - x[q, 0]
            dy = yp - x[q, 1]
            dz = zp - x[q, 2]
            r = math.sqrt(dx * dx + dy * dy + dz * dz)
            kq = k[q]
            ksum = kp + kq
            a = 0.0
            if ksum != 0.0:
                hk = 4.0 * (kp * kq) / ksum  # harmonic-mean conductivity of eq. 2.39
                a = coef * hk * viscosity_laplacian(r, h) * (inv_rho[p] * inv_rho[q])  # eq. 2.44
            data[jj] = -a
            diag += a
        data[diag_at] = diag
    return data, indices, indptr


# --------------------------------------------------------------------------- helpers
@nb.njit(cache=True, inline="always")
def _chunk_sum(partial):
    total = 0.0
    for c in range(partial.shape[0]):
        total += partial[c]
    return total


@nb.njit(cache=True, inline="always")
def _row_dot(indptr, indices, data, v, p):
    """``sum_q L_pq v_q`` over row p of a CSR matrix.

    The indices are read as unsigned so that numba drops its negative-index wraparound
    check, which halves the cost of this gather loop (measured 3.4 -> 1.8 ms for a
    2.6M-entry product, on par with scipy's C++ kernel).
    """
    s = 0.0
    for jj in range(np.uint64(indptr[p]), np.uint64(indptr[p + 1])):
        s += data[jj] * v[np.uint64(indices[jj])]
    return s


@nb.njit(cache=True, inline="always")
def _chunk_rows(c, n):
    """Rows of reduction chunk c, as unsigned bounds (no wraparound checks, see _row_dot)."""
    return np.uint64(c * CHUNK), np.uint64(min(n, (c + 1) * CHUNK))


# --------------------------------------------------------------------------- Jacobi PCG
@kernel
def pcg_heat(indptr, indices, data, w, T_old, rtol, maxiter):
    """Solve ``W (I + L) T = W T_old`` (eqs. 2.45-2.46) by Jacobi-preconditioned CG.

    Warm-started from ``T_old``.  ``S = W (I + L)`` is applied from the CSR arrays of ``L``
    directly, so neither ``S`` nor its diagonal is formed.  Stops when
    ``||b - S T|| <= rtol ||b||`` (``b = W T_old``, 2-norms, the recursively updated
    residual) or after ``maxiter`` iterations.  Returns ``(T, iterations,
    relative_residual)``; never raises: a breakdown (``p . S p <= 0``, impossible for an SPD
    system) simply ends the iteration.
    """
    n = T_old.shape[0]
    nchunks = (n + CHUNK - 1) // CHUNK
    part_a = np.zeros(nchunks)
    part_b = np.zeros(nchunks)
    part_c = np.zeros(nchunks)
    T = T_old.copy()
    r = np.empty(n)
    z = np.empty(n)
    p_dir = np.empty(n)
    q = np.empty(n)
    minv = np.empty(n)
    # r0 = b - S T_old = -W L T_old (warm start); Jacobi preconditioner 1 / (w_p (1 + L_pp))
    for c in nb.prange(nchunks):
        rz = 0.0
        rr = 0.0
        bb = 0.0
        lo, hi = _chunk_rows(c, n)
        for p in range(lo, hi):
            s = _row_dot(indptr, indices, data, T, p)
            d = 0.0
            for jj in range(indptr[p], indptr[p + 1]):
                if indices[jj] == p:
                    d += data[jj]
            rp = -w[p] * s
            mi = 1.0 / (w[p] * (1.0 + d))
            minv[p] = mi
            r[p] = rp
            zp = mi * rp
            z[p] = zp
            p_dir[p] = zp
            rz += rp * zp
            rr += rp * rp
            bp = w[p] * T_old[p]
            bb += bp * bp
        part_a[c] = rz
        part_b[c] = rr
        part_c[c] = bb
    rz = _chunk_sum(part_a)
    norm_r = math.sqrt(_chunk_sum(part_b))
    norm_b = math.sqrt(_chunk_sum(part_c))
    if norm_b == 0.0:
        norm_b = 1.0  # b = 0: the tolerance becomes absolute
    target = rtol * norm_b
    it = 0
    while norm_r > target and it < maxiter:
        # q = S p and p . q
        for c in nb.prange(nchunks):
            pq_c = 0.0
            lo, hi = _chunk_rows(c, n)
            for p in range(lo, hi):
                y = w[p] * (p_dir[p] + _row_dot(indptr, indices, data, p_dir, p))
                q[p] = y
                pq_c += p_dir[p] * y
            part_a[c] = pq_c
        pq = _chunk_sum(part_a)
        if not pq > 0.0:
            break
        alpha = rz / pq
        for c in nb.prange(nchunks):
            rz_c = 0.0
            rr_c = 0.0
            lo, hi = _chunk_rows(c, n)
            for p in range(lo, hi):
                T[p] += alpha * p_dir[p]
                rp = r[p] - alpha * q[p]
                r[p] = rp
                zp = minv[p] * rp
                z[p] = zp
                rz_c += rp * zp
                rr_c += rp * rp
            part_a[c] = rz_c
            part_b[c] = rr_c
        rz_new = _chunk_sum(part_a)
        norm_r = math.sqrt(_chunk_sum(part_b))
        it += 1
        if norm_r <= target:
            break
        beta = rz_new / rz
        rz = rz_new
        for c in nb.prange(nchunks):
            lo, hi = _chunk_rows(c, n)
            for p in range(lo, hi):
                p_dir[p] = z[p] + beta * p_dir[p]
    return T, it, norm_r / norm_b


# --------------------------------------------------------------------------- stability
@kernel
def gershgorin_max(indptr, indices, data):
    """Upper bound on the eigenvalues of ``L``: ``max_p (L_pp + sum_{q != p} |L_pq|)``.

    With rows summing to zero this is ``2 max_p L_pp``.
    """
    n = indptr.shape[0] - 1
    bound = np.zeros(n)
    for p in nb.prange(n):
        s = 0.0
        for jj in range(indptr[p], indptr[p + 1]):
            if indices[jj] == p:
                s += data[jj]
            else:
                s += abs(data[jj])
        bound[p] = s
    return bound.max() if n > 0 else 0.0


@kernel
def power_lambda_max(indptr, indices, data, w, iterations):
    """Largest eigenvalue of ``L`` by power iteration on ``B = W^{1/2} L W^{-1/2}``.

    ``B`` is symmetric positive semi-definite (``W L`` is symmetric), so the Rayleigh
    quotient converges to ``lambda_max`` from below.  The start vector is a fixed
    pseudo-random sequence (splitmix64, no RNG state), so the estimate is deterministic.
    """
    n = w.shape[0]
    if n == 0:
        return 0.0
    nchunks = (n + CHUNK - 1) // CHUNK
    part_a = np.zeros(nchunks)
    part_b = np.zeros(nchunks)
    sqrt_w = np.sqrt(w)
    v = np.empty(n)  # v holds W^{-1/2} times the unit iterate, ready for L
    y = np.empty(n)
    state = np.uint64(12345)
    for i in range(n):
        state = state + np.uint64(0x9E3779B97F4A7C15)
        bits = state
        bits = (bits ^ (bits >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        bits = (bits ^ (bits >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        bits = bits ^ (bits >> np.uint64(31))
        y[i] = (bits >> np.uint64(11)) * (2.0 / 9007199254740992.0) - 1.0  # [-1, 1)
    norm = 0.0
    for i in range(n):
        norm += y[i] * y[i]
    norm = math.sqrt(norm)
    for i in range(n):
        v[i] = y[i] / norm / sqrt_w[i]
    lam = 0.0
    for _ in range(iterations):
        # y = B u with u = W^{1/2} v (unit); lam = u . y; |y|^2
        for c in nb.prange(nchunks):
            uy = 0.0
            yy = 0.0
            lo, hi = _chunk_rows(c, n)
            for p in range(lo, hi):
                yp = sqrt_w[p] * _row_dot(indptr, indices, data, v, p)
                y[p] = yp
                uy += sqrt_w[p] * v[p] * yp
                yy += yp * yp
            part_a[c] = uy
            part_b[c] = yy
        lam = _chunk_sum(part_a)
        norm = math.sqrt(_chunk_sum(part_b))
        if norm == 0.0:
            return 0.0
        for c in nb.prange(nchunks):
            lo, hi = _chunk_rows(c, n)
            for p in range(lo, hi):
                v[p] = y[p] / norm / sqrt_w[p]
    return lam
