"""The heat assembly's kernel before the unsigned-index round (flamecli/sph/heat.py at 6e89a37:
``assemble_csr``, with its insertion sort of every row), kept as the reference:
tests/solver/test_speed_kernels.py checks that today's kernel gives the same CSR arrays bit for
bit, serial and parallel.  Nothing in flamecli/ imports this file.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from flamecli.sph.jit import kernel
from flamecli.sph.kernels import viscosity_coef, viscosity_laplacian_c


@kernel
def assemble_csr(x, rho, k, mass, c, h, dt, offsets, nbr_indices, n_fluid, uniform_k=False):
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
    lap_c = viscosity_coef(h)  # eq. 2.16's constant, once (not per pair)
    coef_hk = 0.0  # (dt m / c) * hk, once, where k is uniform
    conducting = True  # k_p + k_q != 0, for every pair, where k is uniform
    if uniform_k and n > 0:
        k0 = k[0]
        ksum0 = k0 + k0
        conducting = ksum0 != 0.0
        if conducting:
            coef_hk = coef * (4.0 * (k0 * k0) / ksum0)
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
            a = 0.0
            if uniform_k:
                if conducting:
                    a = coef_hk * viscosity_laplacian_c(r, h, lap_c) * (inv_rho[p] * inv_rho[q])  # eq. 2.44
            else:
                kq = k[q]
                ksum = kp + kq
                if ksum != 0.0:
                    hk = 4.0 * (kp * kq) / ksum  # harmonic-mean conductivity of eq. 2.39
                    a = coef * hk * viscosity_laplacian_c(r, h, lap_c) * (inv_rho[p] * inv_rho[q])  # eq. 2.44
            data[jj] = -a
            diag += a
        data[diag_at] = diag
    return data, indices, indptr
