"""The thermal plugins' numerics (eqs. 2.40-2.46): Jacobi-preconditioned CG for the backward
Euler step, and the Gershgorin bound and power iteration for the explicit step's stability.

Every kernel is compiled twice by :func:`flamecli.sph.jit.kernel` (serial below
a :class:`~flamecli.sph.jit.Dispatch`'s ``parallel_min`` rows, parallel above; the host's
policy, handed to the solver plugins as their ``dispatch``), and keeps all its ``prange`` loops in its own
body, so that the serial compilation never starts numba's thread team.  Determinism: every
parallel loop writes disjoint rows, and every reduction (dot product, norm) is summed in
fixed chunks of :data:`CHUNK` rows whose partial sums are then added serially, so results
are bit-identical whatever the thread count, schedule or threshold.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from flamecli.sph.jit import kernel

#: Reductions are summed in chunks of this many rows (then serially over the chunks); a
#: constant, so the summation order, and with it every result, is independent of threads.
CHUNK = 256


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
            # (L T)_p and L_pp in one pass over the row (the diagonal was found by a second
            # loop over it; docs/speed.md, eighth round): the same sums, so the same bits
            s = 0.0
            d = 0.0
            for jj in range(np.uint64(indptr[p]), np.uint64(indptr[p + 1])):
                col = indices[jj]
                a = data[jj]
                s += a * T[np.uint64(col)]
                if col == p:
                    d += a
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
