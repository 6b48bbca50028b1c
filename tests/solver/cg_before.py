"""The thermal plugin's Jacobi-preconditioned CG (plugins/thermal/kernels.py) before the
eighth speed round, which found the diagonal in its set-up by a second loop over each row:
the reference ``pcg_heat`` must equal bit for bit (test_speed_kernels.py)."""
import math

import numba as nb
import numpy as np

from flamecli.sph.jit import kernel

CHUNK = 256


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
