"""The pair kernels of flamecli/sph/pairs.py before the unsigned-index round (at 5e7a9b2; one pass
a row), kept as the reference: tests/solver/test_speed_kernels.py checks that today's kernels
(unsigned indices, the lambda and density kernels in three passes a row) equal them bit for
bit, serial and parallel.  Nothing in flamecli/ imports this file.  Its docstring then:

The PBF and velocity stages from per-pair kernel weights kept within a step (thesis eqs.
2.2, 2.13, 2.33-2.38): the forms the solver runs.  The direct forms they replace, which
recompute every weight, are in :mod:`flamecli.sph.pbf`; tests/sph/test_speed.py checks the two
bit for bit.  Conventions (``pts``, compressed neighbour rows, ``psi``) as in :mod:`~flamecli.sph.pbf`.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from flamecli.sph.jit import kernel
from flamecli.sph.kernels import poly6_c, poly6_coef, spiky_coef, spiky_grad_scale_c


# --------------------------------------------------------------------------- per-pair geometry
# The pair loops are bound by the square root and division of the spiky gradient and by
# gathering x_j, not by their other arithmetic.  Where several loops visit the same pairs at
# the same positions, the kernel weights are computed once, stored per entry e of the
# neighbour list, and the later loops read them back as a stream (the offsets x_i - x_j are
# recomputed: storing them measured slower than gathering x_j again; docs/speed.md).  Every
# stored value is the very expression the direct kernel evaluates, used in the same order, so
# the results are bit-identical to the direct kernels of :mod:`flamecli.sph.pbf` (tests/sph/test_speed.py checks it).
class PairBuffers:
    """The solver's per-pair working arrays for one neighbour list: the Poly6 weight ``w``
    (eq. 2.14) and the spiky gradient scale ``gs`` (eq. 2.15: grad W = gs (x_i - x_j)) of
    every entry.  Grown geometrically, reused from step to step."""

    FIELDS = ("w", "gs")

    def __init__(self) -> None:
        self._store = np.zeros((len(self.FIELDS), 0))

    def take(self, pairs: int) -> tuple[np.ndarray, np.ndarray]:
        """Views ``(w, gs)`` of ``pairs`` entries (contents undefined until written)."""
        if self._store.shape[1] < pairs:
            self._store = np.empty((len(self.FIELDS), max(pairs, int(1.25 * self._store.shape[1]))))
        return self._store[0, :pairs], self._store[1, :pairs]

    @property
    def nbytes(self) -> int:
        return int(self._store.nbytes)


@kernel
def constraint_lambda_pairs(pts, n, offsets, indices, mass, psi, h, rho0, eps, rho_out, lam_out,
                            c_out, keep_w, w_out, gs_out):
    """:func:`constraint_lambda` (eqs. 2.33-2.35), also keeping each pair's spiky scale (and,
    with ``keep_w``, its Poly6 weight) for :func:`constraint_delta_pairs` at the same
    positions."""
    h2 = h * h
    wc = poly6_coef(h)
    sc = spiky_coef(h)
    inv_rho0 = 1.0 / rho0
    w0 = poly6_c(0.0, h2, wc)
    for i in nb.prange(n):
        s = mass * w0
        gx = 0.0
        gy = 0.0
        gz = 0.0
        sum_sq = 0.0
        for e in range(offsets[i], offsets[i + 1]):
            j = indices[e]
            dx = pts[i, 0] - pts[j, 0]
            dy = pts[i, 1] - pts[j, 1]
            dz = pts[i, 2] - pts[j, 2]
            r2 = dx * dx + dy * dy + dz * dz
            mj = mass if j < n else psi[j - n]
            w = poly6_c(r2, h2, wc)
            gsc = spiky_grad_scale_c(math.sqrt(r2), h, sc)
            gs_out[e] = gsc
            if keep_w:
                w_out[e] = w
            s += mj * w  # eq. 2.2
            g = gsc * mj * inv_rho0  # eq. 2.34
            gx += g * dx
            gy += g * dy
            gz += g * dz
            if j < n:
                sum_sq += g * g * r2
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
        for e in range(offsets[i], offsets[i + 1]):
            j = indices[e]
            dx = pts[i, 0] - pts[j, 0]
            dy = pts[i, 1] - pts[j, 1]
            dz = pts[i, 2] - pts[j, 2]
            if j < n:
                coef = lam[i] + lam[j]
                mj = mass
            else:
                coef = lam[i]
                mj = psi[j - n]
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
def density_pairs(pts, n, offsets, indices, mass, psi, h, rho_out, w_out, gs_out):
    """:func:`density` (eq. 2.2), also keeping each pair's Poly6 weight and spiky scale for
    the velocity stages at the same positions (:func:`xsph_pairs`, :func:`vorticity_pairs`,
    :func:`confinement_pairs`)."""
    h2 = h * h
    wc = poly6_coef(h)
    sc = spiky_coef(h)
    w0 = poly6_c(0.0, h2, wc)
    for i in nb.prange(n):
        s = mass * w0
        for e in range(offsets[i], offsets[i + 1]):
            j = indices[e]
            dx = pts[i, 0] - pts[j, 0]
            dy = pts[i, 1] - pts[j, 1]
            dz = pts[i, 2] - pts[j, 2]
            r2 = dx * dx + dy * dy + dz * dz
            w = poly6_c(r2, h2, wc)
            w_out[e] = w
            gs_out[e] = spiky_grad_scale_c(math.sqrt(r2), h, sc)
            s += (mass if j < n else psi[j - n]) * w
        rho_out[i] = s


@kernel
def xsph_pairs(v, n, offsets, indices, w, c, v_out):
    """:func:`xsph` (eq. 2.13) from the weights :func:`density_pairs` kept."""
    for i in nb.prange(n):
        sx = 0.0
        sy = 0.0
        sz = 0.0
        for e in range(offsets[i], offsets[i + 1]):
            j = indices[e]
            if j >= n:
                continue
            we = w[e]
            sx += (v[j, 0] - v[i, 0]) * we
            sy += (v[j, 1] - v[i, 1]) * we
            sz += (v[j, 2] - v[i, 2]) * we
        v_out[i, 0] = v[i, 0] + c * sx
        v_out[i, 1] = v[i, 1] + c * sy
        v_out[i, 2] = v[i, 2] + c * sz


@kernel
def vorticity_pairs(x, v, n, offsets, indices, gs, omega):
    """:func:`vorticity` (eq. 2.37) from the spiky scales :func:`density_pairs` kept."""
    for i in nb.prange(n):
        ox = 0.0
        oy = 0.0
        oz = 0.0
        for e in range(offsets[i], offsets[i + 1]):
            j = indices[e]
            if j >= n:
                continue
            s = -gs[e]  # grad_{p_j}
            gx = s * (x[i, 0] - x[j, 0])
            gy = s * (x[i, 1] - x[j, 1])
            gz = s * (x[i, 2] - x[j, 2])
            ux = v[j, 0] - v[i, 0]
            uy = v[j, 1] - v[i, 1]
            uz = v[j, 2] - v[i, 2]
            ox += uy * gz - uz * gy
            oy += uz * gx - ux * gz
            oz += ux * gy - uy * gx
        omega[i, 0] = ox
        omega[i, 1] = oy
        omega[i, 2] = oz


@kernel
def confinement_pairs(x, v, n, offsets, indices, gs, omega, eps_vort, dt):
    """:func:`confinement` (eq. 2.38) from the spiky scales :func:`density_pairs` kept."""
    for i in nb.prange(n):
        wi = math.sqrt(omega[i, 0] ** 2 + omega[i, 1] ** 2 + omega[i, 2] ** 2)
        ex = 0.0
        ey = 0.0
        ez = 0.0
        for e in range(offsets[i], offsets[i + 1]):
            j = indices[e]
            if j >= n:
                continue
            wj = math.sqrt(omega[j, 0] ** 2 + omega[j, 1] ** 2 + omega[j, 2] ** 2)
            s = gs[e] * (wj - wi)
            ex += s * (x[i, 0] - x[j, 0])
            ey += s * (x[i, 1] - x[j, 1])
            ez += s * (x[i, 2] - x[j, 2])
        norm = math.sqrt(ex * ex + ey * ey + ez * ez)
        if norm <= 1e-12 * (wi + 1e-300):
            continue
        nx = ex / norm
        ny = ey / norm
        nz = ez / norm
        v[i, 0] += dt * eps_vort * (ny * omega[i, 2] - nz * omega[i, 1])
        v[i, 1] += dt * eps_vort * (nz * omega[i, 0] - nx * omega[i, 2])
        v[i, 2] += dt * eps_vort * (nx * omega[i, 1] - ny * omega[i, 0])
