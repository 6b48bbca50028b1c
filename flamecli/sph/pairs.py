"""The PBF and velocity stages from per-pair kernel weights kept within a step (thesis eqs.
2.2, 2.13, 2.33-2.38): the forms the solver runs.  The direct forms they replace, which
recompute every weight, are in :mod:`flamecli.sph.pbf`; tests/sph/test_speed.py checks the two
bit for bit.  Conventions (``pts``, compressed neighbour rows, ``psi``) as in :mod:`~flamecli.sph.pbf`.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .jit import kernel
from .kernels import poly6_c, poly6_coef, spiky_coef, spiky_grad_scale_v


# --------------------------------------------------------------------------- per-pair geometry
# The pair loops are bound by the square root and division of the spiky gradient and by
# gathering x_j, not by their other arithmetic.  Where several loops visit the same pairs at
# the same positions, the kernel weights are computed once, stored per entry e of the
# neighbour list, and the later loops read them back as a stream (the offsets x_i - x_j are
# recomputed: storing them measured slower than gathering x_j again; docs/speed.md).  Every
# stored value is the very expression the direct kernel evaluates, used in the same order, so
# the results are bit-identical to the direct kernels of :mod:`flamecli.sph.pbf` (tests/sph/test_speed.py checks it).
#
# The loops index by unsigned integers (``np.uint64`` of an entry e and of a neighbour j, both
# never negative) and keep particle i's own values in locals: numba checks every signed index
# for wrap-around (a negative index counts from the end), a compare and a select per load
# that LLVM cannot drop, and it reloads x_i on every pair because the stores to the pair
# buffers might alias it.  Neither changes a value or the order of a sum (docs/speed.md).
class PairBuffers:
    """The solver's per-pair working arrays for one neighbour list: the Poly6 weight ``w``
    (eq. 2.14) and the spiky gradient scale ``gs`` (eq. 2.15: grad W = gs (x_i - x_j)) of
    every entry.  Grown geometrically, reused from step to step."""

    FIELDS = ("w", "gs")

    def __init__(self) -> None:
        self._store = np.zeros((len(self.FIELDS), 0))
        self._r = np.zeros(0)

    def take(self, pairs: int) -> tuple[np.ndarray, np.ndarray]:
        """Views ``(w, gs)`` of ``pairs`` entries (contents undefined until written)."""
        if self._store.shape[1] < pairs:
            self._store = np.empty((len(self.FIELDS), max(pairs, int(1.25 * self._store.shape[1]))))
        return self._store[0, :pairs], self._store[1, :pairs]

    def take_distances(self, pairs: int) -> np.ndarray:
        """A view of ``pairs`` entries for each pair's distance |x_i - x_j| (the density stage
        keeps them for the heat assembly where heat runs; allocated on first use)."""
        if self._r.shape[0] < pairs:
            self._r = np.empty(max(pairs, int(1.25 * self._r.shape[0])))
        return self._r[:pairs]

    @property
    def nbytes(self) -> int:
        return int(self._store.nbytes + self._r.nbytes)


#: Rows a ``prange`` iteration of the row-buffered kernels takes: their row buffers are
#: allocated once a block, not once a row.  Speed only: every row is computed alike.
ROW_BLOCK = 64


@kernel
def constraint_lambda_pairs(pts, n, offsets, indices, mass, psi, h, rho0, eps, rho_out, lam_out,
                            c_out, keep_w, w_out, gs_out):
    """:func:`constraint_lambda` (eqs. 2.33-2.35), also keeping each pair's spiky scale (and,
    with ``keep_w``, its Poly6 weight) for :func:`constraint_delta_pairs` at the same
    positions (``w_out`` is not written without ``keep_w``)."""
    h2 = h * h
    wc = poly6_coef(h)
    sc = spiky_coef(h)
    inv_rho0 = 1.0 / rho0
    w0 = poly6_c(0.0, h2, wc)
    blocks = (n + ROW_BLOCK - 1) // ROW_BLOCK
    for b in nb.prange(blocks):
        lo = b * ROW_BLOCK
        hi = min(n, lo + ROW_BLOCK)
        cap = 0
        for i in range(lo, hi):
            cap = max(cap, offsets[i + 1] - offsets[i])
        # a row's offsets x_i - x_j, r^2, Poly6 weights and spiky scales, kept in L1 for
        # its sums (the sums gathered x_j a second time: docs/speed.md, eighth round)
        bx = np.empty(cap)
        by = np.empty(cap)
        bz = np.empty(cap)
        br = np.empty(cap)
        bw = np.empty(cap)
        bs = np.empty(cap)
        for i in range(lo, hi):
            xi = pts[i, 0]
            yi = pts[i, 1]
            zi = pts[i, 2]
            first = np.uint64(offsets[i])
            count = np.uint64(offsets[i + 1]) - first
            # Three passes over the row: the offsets and r^2 of each pair (the gathers), then
            # both kernel weights over the row in one loop that LLVM vectorises (the square
            # root and the division, the pass's dearest operations, several pairs at a time),
            # then the sums in the row's order.  Each value is the same expression as in one
            # pass, so the same bits.
            for t in range(count):
                ju = np.uint64(indices[first + t])
                dx = xi - pts[ju, 0]
                dy = yi - pts[ju, 1]
                dz = zi - pts[ju, 2]
                bx[t] = dx
                by[t] = dy
                bz[t] = dz
                br[t] = dx * dx + dy * dy + dz * dz
            for t in range(count):
                r2 = br[t]
                bw[t] = poly6_c(r2, h2, wc)
                bs[t] = spiky_grad_scale_v(math.sqrt(r2), h, sc)
            for t in range(count):
                gs_out[first + t] = bs[t]
            if keep_w:
                for t in range(count):
                    w_out[first + t] = bw[t]
            s = mass * w0
            gx = 0.0
            gy = 0.0
            gz = 0.0
            sum_sq = 0.0
            for t in range(count):
                j = indices[first + t]
                mj = mass if j < n else psi[np.uint64(j - n)]
                s += mj * bw[t]  # eq. 2.2
                g = bs[t] * mj * inv_rho0  # eq. 2.34
                gx += g * bx[t]
                gy += g * by[t]
                gz += g * bz[t]
                if j < n:
                    sum_sq += g * g * br[t]
            rho_out[i] = s
            c = s / rho0 - 1.0  # eq. 2.33
            c_out[i] = c
            lam_out[i] = -c / (sum_sq + gx * gx + gy * gy + gz * gz + eps)  # eq. 2.35


@kernel
def constraint_delta_pairs(pts, n, offsets, indices, mass, psi, rho0, lam, relaxation, scorr_k,
                           scorr_w, w, gs, dp):
    """:func:`constraint_delta` (eq. 2.36) from the weights :func:`constraint_lambda_pairs`
    kept at the same positions (``w`` is read only when ``scorr_k > 0``)."""
    inv_rho0 = 1.0 / rho0
    for i in nb.prange(n):
        ax = 0.0
        ay = 0.0
        az = 0.0
        lam_i = lam[i]
        xi = pts[i, 0]
        yi = pts[i, 1]
        zi = pts[i, 2]
        for e in range(np.uint64(offsets[i]), np.uint64(offsets[i + 1])):
            j = indices[e]
            ju = np.uint64(j)
            dx = xi - pts[ju, 0]
            dy = yi - pts[ju, 1]
            dz = zi - pts[ju, 2]
            if j < n:
                coef = lam_i + lam[ju]
                mj = mass
            else:
                coef = lam_i
                mj = psi[np.uint64(j - n)]
            if scorr_k > 0.0:
                q = w[e] / scorr_w
                coef -= scorr_k * q * q * q * q
            g = gs[e] * coef * mj * inv_rho0
            ax += g * dx
            ay += g * dy
            az += g * dz
        dp[i, 0] = relaxation * ax
        dp[i, 1] = relaxation * ay
        dp[i, 2] = relaxation * az


@kernel
def density_pairs(pts, n, offsets, indices, mass, psi, h, rho_out, w_out, gs_out, r_out=None):
    """:func:`density` (eq. 2.2), also keeping each pair's Poly6 weight and spiky scale for
    the velocity stages at the same positions (:func:`xsph_pairs`, :func:`vorticity_pairs`,
    :func:`confinement_pairs`), and, given ``r_out``, each pair's distance |x_i - x_j| for the
    heat assembly at these positions (:func:`flamecli.sph.heat.assemble`'s ``r_pairs``)."""
    h2 = h * h
    wc = poly6_coef(h)
    sc = spiky_coef(h)
    w0 = poly6_c(0.0, h2, wc)
    for i in nb.prange(n):
        xi = pts[i, 0]
        yi = pts[i, 1]
        zi = pts[i, 2]
        first = np.uint64(offsets[i])
        stop = np.uint64(offsets[i + 1])
        # as in constraint_lambda_pairs: r^2, then the weights vectorised, then the sum
        for e in range(first, stop):
            ju = np.uint64(indices[e])
            dx = xi - pts[ju, 0]
            dy = yi - pts[ju, 1]
            dz = zi - pts[ju, 2]
            gs_out[e] = dx * dx + dy * dy + dz * dz  # r^2, for the next loop
        for e in range(first, stop):
            r2 = gs_out[e]
            r = math.sqrt(r2)
            w_out[e] = poly6_c(r2, h2, wc)
            gs_out[e] = spiky_grad_scale_v(r, h, sc)
            if r_out is not None:
                r_out[e] = r
        s = mass * w0
        for e in range(first, stop):
            j = indices[e]
            s += (mass if j < n else psi[np.uint64(j - n)]) * w_out[e]
        rho_out[i] = s


@kernel
def xsph_pairs(v, n, offsets, indices, w, c, v_out):
    """:func:`xsph` (eq. 2.13) from the weights :func:`density_pairs` kept."""
    for i in nb.prange(n):
        sx = 0.0
        sy = 0.0
        sz = 0.0
        vx = v[i, 0]
        vy = v[i, 1]
        vz = v[i, 2]
        for e in range(np.uint64(offsets[i]), np.uint64(offsets[i + 1])):
            j = indices[e]
            ju = np.uint64(j)
            if j >= n:
                continue
            we = w[e]
            sx += (v[ju, 0] - vx) * we
            sy += (v[ju, 1] - vy) * we
            sz += (v[ju, 2] - vz) * we
        v_out[i, 0] = vx + c * sx
        v_out[i, 1] = vy + c * sy
        v_out[i, 2] = vz + c * sz


@kernel
def vorticity_pairs(x, v, n, offsets, indices, gs, omega):
    """:func:`vorticity` (eq. 2.37) from the spiky scales :func:`density_pairs` kept."""
    for i in nb.prange(n):
        ox = 0.0
        oy = 0.0
        oz = 0.0
        xi = x[i, 0]
        yi = x[i, 1]
        zi = x[i, 2]
        vx = v[i, 0]
        vy = v[i, 1]
        vz = v[i, 2]
        for e in range(np.uint64(offsets[i]), np.uint64(offsets[i + 1])):
            j = indices[e]
            ju = np.uint64(j)
            if j >= n:
                continue
            s = -gs[e]  # grad_{p_j}
            gx = s * (xi - x[ju, 0])
            gy = s * (yi - x[ju, 1])
            gz = s * (zi - x[ju, 2])
            ux = v[ju, 0] - vx
            uy = v[ju, 1] - vy
            uz = v[ju, 2] - vz
            ox += uy * gz - uz * gy
            oy += uz * gx - ux * gz
            oz += ux * gy - uy * gx
        omega[i, 0] = ox
        omega[i, 1] = oy
        omega[i, 2] = oz


@kernel
def confinement_pairs(x, v, n, offsets, indices, gs, omega, eps_vort, dt):
    """:func:`confinement` (eq. 2.38) from the spiky scales :func:`density_pairs` kept."""
    norm_omega = np.empty(n)  # |omega_j|, once a particle rather than once a pair
    for i in nb.prange(n):
        norm_omega[i] = math.sqrt(omega[i, 0] ** 2 + omega[i, 1] ** 2 + omega[i, 2] ** 2)
    for i in nb.prange(n):
        wi = norm_omega[i]
        ex = 0.0
        ey = 0.0
        ez = 0.0
        xi = x[i, 0]
        yi = x[i, 1]
        zi = x[i, 2]
        for e in range(np.uint64(offsets[i]), np.uint64(offsets[i + 1])):
            j = indices[e]
            ju = np.uint64(j)
            if j >= n:
                continue
            s = gs[e] * (norm_omega[ju] - wi)
            ex += s * (xi - x[ju, 0])
            ey += s * (yi - x[ju, 1])
            ez += s * (zi - x[ju, 2])
        norm = math.sqrt(ex * ex + ey * ey + ez * ez)
        if norm <= 1e-12 * (wi + 1e-300):
            continue
        nx = ex / norm
        ny = ey / norm
        nz = ez / norm
        v[i, 0] += dt * eps_vort * (ny * omega[i, 2] - nz * omega[i, 1])
        v[i, 1] += dt * eps_vort * (nz * omega[i, 0] - nx * omega[i, 2])
        v[i, 2] += dt * eps_vort * (nx * omega[i, 1] - ny * omega[i, 0])
