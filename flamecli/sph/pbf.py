"""Position Based Fluids and the velocity-level stages, as numba kernels over arrays
(thesis section 2.3, Macklin & Mueller 2013; eqs. 2.12-2.17, 2.26, 2.33-2.38).

Conventions shared by every kernel:
- ``pts`` holds all points: fluid particles ``[0, n)`` followed by fixed floor boundary
  particles ``[n, len(pts))``; only fluid particles are updated.
- Neighbour lists are compressed rows (``offsets``, ``indices``) for the ``n`` fluid
  particles, over all points.
- ``psi`` is the boundary particles' mass ``rho0 V_b`` (Akinci 2012, eq. 2.17).

Every loop over particles is a ``prange`` whose iterations write only their own row, so
results are bit-identical for any thread count.

The kernels here are the direct forms, each computing its kernel weights; the solver runs the
forms of :mod:`flamecli.sph.pairs`, which keep the weights per pair and reuse them (re-exported
here for the callers that name them ``pbf.*_pairs``).
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .jit import kernel
from .kernels import poly6, poly6_c, poly6_coef, spiky_coef, spiky_grad_scale_c
from .pairs import (PairBuffers, confinement_pairs, constraint_delta_pairs,  # noqa: F401 (re-exported)
                    constraint_lambda_pairs, density_pairs, vorticity_pairs, xsph_pairs)

_SER = dict(cache=True, fastmath=False)


# --------------------------------------------------------------------------- boundary
@nb.njit(**_SER)
def boundary_volumes(bpts: np.ndarray, h: float) -> np.ndarray:
    """eq. 2.17 (Akinci 2012): V_b = m_b / sum_b' m_b' W(r_bb', h); equal boundary masses
    cancel, so V_b = 1 / sum_b' W (the sum includes b itself).  O(nb^2), run once."""
    nb_ = bpts.shape[0]
    vol = np.empty(nb_)
    h2 = h * h
    for b in range(nb_):
        s = 0.0
        for c in range(nb_):
            dx = bpts[b, 0] - bpts[c, 0]
            dy = bpts[b, 1] - bpts[c, 1]
            dz = bpts[b, 2] - bpts[c, 2]
            r2 = dx * dx + dy * dy + dz * dz
            if r2 < h2:
                s += poly6(r2, h)
        vol[b] = 1.0 / s
    return vol


# --------------------------------------------------------------------------- forces
@kernel
def external_force(v, T, rho, dt, gravity, alpha, beta, T_amb, rho0, use_sph_density):
    """eq. 2.12: F_ext = alpha rho g - beta (T - T_amb) g with g = (0, -|g|, 0), divided by
    the density to give an acceleration.  The force per volume's density is rho0 by
    default (decision, METHOD.md section 9 item 4); with ``use_sph_density`` the particle's
    SPH density (rho0 for particles that have none yet)."""
    n = v.shape[0]
    for i in nb.prange(n):
        d = rho0
        if use_sph_density and rho[i] > 0.0:
            d = rho[i]
        ay = -alpha * gravity + beta * (T[i] - T_amb) * gravity / d
        v[i, 1] += dt * ay


@kernel
def predict(x, v, dt, x_prev, pts):
    """Predicted positions p* = x + dt v (PBF step 1), written into the fluid block of ``pts``;
    the floor y = 0 is a non-penetration clamp."""
    n = x.shape[0]
    for i in nb.prange(n):
        for a in range(3):
            x_prev[i, a] = x[i, a]
            pts[i, a] = x[i, a] + dt * v[i, a]
        if pts[i, 1] < 0.0:
            pts[i, 1] = 0.0


# --------------------------------------------------------------------------- density constraint
@kernel
def density(pts, n, offsets, indices, mass, psi, h, rho_out):
    """eq. 2.2: rho_i = sum_j m_j W(x_i - x_j, h), self included; boundary particles count
    with mass psi_b = rho0 V_b."""
    h2 = h * h
    wc = poly6_coef(h)
    w0 = poly6_c(0.0, h2, wc)
    for i in nb.prange(n):
        s = mass * w0
        for e in range(offsets[i], offsets[i + 1]):
            j = indices[e]
            dx = pts[i, 0] - pts[j, 0]
            dy = pts[i, 1] - pts[j, 1]
            dz = pts[i, 2] - pts[j, 2]
            w = poly6_c(dx * dx + dy * dy + dz * dz, h2, wc)
            s += (mass if j < n else psi[j - n]) * w
        rho_out[i] = s


@kernel
def constraint_lambda(pts, n, offsets, indices, mass, psi, h, rho0, eps, rho_out, lam_out, c_out):
    """eqs. 2.33-2.35 in the mass-consistent form: C_i = rho_i / rho0 - 1,
    grad_{p_k} C_i = (m_k / rho0) grad W (k = i: the sum over j; k = j: minus one term),
    lambda_i = -C_i / (sum_k |grad_k C_i|^2 + eps).  Fixed boundary particles enter the
    density and the gradient at i, but not the sum over movable k."""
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
            s += mj * poly6_c(r2, h2, wc)
            g = spiky_grad_scale_c(math.sqrt(r2), h, sc) * mj * inv_rho0
            gx += g * dx
            gy += g * dy
            gz += g * dz
            if j < n:
                sum_sq += g * g * r2
        rho_out[i] = s
        c = s / rho0 - 1.0
        c_out[i] = c
        lam_out[i] = -c / (sum_sq + gx * gx + gy * gy + gz * gz + eps)


@kernel
def constraint_delta(pts, n, offsets, indices, mass, psi, h, rho0, lam, relaxation,
                     scorr_k, scorr_w, dp):
    """eq. 2.36: dp_i = omega (1/rho0) sum_j m_j (lambda_i + lambda_j + s_corr) grad W(p_i - p_j),
    omega the named relaxation factor (0.001 = thesis-literal unit-mass form; 1 =
    mass-consistent).  Boundary particles have no lambda of their own: their term uses
    lambda_i.  s_corr = -k (W(r) / W(dq))^4 (Macklin's tensile term, off at k = 0)."""
    h2 = h * h
    wc = poly6_coef(h)
    sc = spiky_coef(h)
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
            r2 = dx * dx + dy * dy + dz * dz
            if j < n:
                coef = lam[i] + lam[j]
                mj = mass
            else:
                coef = lam[i]
                mj = psi[j - n]
            if scorr_k > 0.0:
                q = poly6_c(r2, h2, wc) / scorr_w
                coef -= scorr_k * q * q * q * q
            g = spiky_grad_scale_c(math.sqrt(r2), h, sc) * coef * mj * inv_rho0
            ax += g * dx
            ay += g * dy
            az += g * dz
        dp[i, 0] = relaxation * ax
        dp[i, 1] = relaxation * ay
        dp[i, 2] = relaxation * az


@kernel
def apply_delta(pts, n, dp):
    """p* += dp (Jacobi update), then the floor clamp."""
    for i in nb.prange(n):
        for a in range(3):
            pts[i, a] += dp[i, a]
        if pts[i, 1] < 0.0:
            pts[i, 1] = 0.0


@kernel
def velocity_update(x, v, pts, dt):
    """eq. 2.26: v = (p* - x) / dt; then x = p*."""
    n = x.shape[0]
    inv = 1.0 / dt
    for i in nb.prange(n):
        for a in range(3):
            v[i, a] = (pts[i, a] - x[i, a]) * inv
            x[i, a] = pts[i, a]


# --------------------------------------------------------------------------- velocity stages
@kernel
def xsph(x, v, n, offsets, indices, h, c, v_out):
    """eq. 2.13: v_i += eps_visc sum_j (v_j - v_i) W(x_i - x_j, h), over fluid neighbours, in
    the thesis-literal form (no m/rho weight; METHOD.md section 9 item 6)."""
    h2 = h * h
    wc = poly6_coef(h)
    for i in nb.prange(n):
        sx = 0.0
        sy = 0.0
        sz = 0.0
        for e in range(offsets[i], offsets[i + 1]):
            j = indices[e]
            if j >= n:
                continue
            dx = x[i, 0] - x[j, 0]
            dy = x[i, 1] - x[j, 1]
            dz = x[i, 2] - x[j, 2]
            w = poly6_c(dx * dx + dy * dy + dz * dz, h2, wc)
            sx += (v[j, 0] - v[i, 0]) * w
            sy += (v[j, 1] - v[i, 1]) * w
            sz += (v[j, 2] - v[i, 2]) * w
        v_out[i, 0] = v[i, 0] + c * sx
        v_out[i, 1] = v[i, 1] + c * sy
        v_out[i, 2] = v[i, 2] + c * sz


@kernel
def vorticity(x, v, n, offsets, indices, h, omega):
    """eq. 2.37: omega_i = sum_j v_ij x grad_{p_j} W(p_i - p_j), v_ij = v_j - v_i, over fluid
    neighbours (thesis-literal form, no m/rho)."""
    sc = spiky_coef(h)
    for i in nb.prange(n):
        ox = 0.0
        oy = 0.0
        oz = 0.0
        for e in range(offsets[i], offsets[i + 1]):
            j = indices[e]
            if j >= n:
                continue
            dx = x[i, 0] - x[j, 0]
            dy = x[i, 1] - x[j, 1]
            dz = x[i, 2] - x[j, 2]
            s = -spiky_grad_scale_c(math.sqrt(dx * dx + dy * dy + dz * dz), h, sc)  # grad_{p_j}
            gx = s * dx
            gy = s * dy
            gz = s * dz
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
def confinement(x, v, n, offsets, indices, h, omega, eps_vort, dt):
    """eq. 2.38: eta = grad |omega| (SPH gradient sum_j (|w_j| - |w_i|) grad W; its scale
    does not matter since only N = eta / |eta| is used), F = eps_vort (N x omega_i),
    applied as an acceleration (decision, METHOD.md section 9 item 6)."""
    sc = spiky_coef(h)
    for i in nb.prange(n):
        wi = math.sqrt(omega[i, 0] ** 2 + omega[i, 1] ** 2 + omega[i, 2] ** 2)
        ex = 0.0
        ey = 0.0
        ez = 0.0
        for e in range(offsets[i], offsets[i + 1]):
            j = indices[e]
            if j >= n:
                continue
            dx = x[i, 0] - x[j, 0]
            dy = x[i, 1] - x[j, 1]
            dz = x[i, 2] - x[j, 2]
            wj = math.sqrt(omega[j, 0] ** 2 + omega[j, 1] ** 2 + omega[j, 2] ** 2)
            s = spiky_grad_scale_c(math.sqrt(dx * dx + dy * dy + dz * dz), h, sc) * (wj - wi)
            ex += s * dx
            ey += s * dy
            ez += s * dz
        norm = math.sqrt(ex * ex + ey * ey + ez * ez)
        if norm <= 1e-12 * (wi + 1e-300):
            continue
        nx = ex / norm
        ny = ey / norm
        nz = ez / norm
        v[i, 0] += dt * eps_vort * (ny * omega[i, 2] - nz * omega[i, 1])
        v[i, 1] += dt * eps_vort * (nz * omega[i, 0] - nx * omega[i, 2])
        v[i, 2] += dt * eps_vort * (nx * omega[i, 1] - ny * omega[i, 0])


# --------------------------------------------------------------------------- helpers
@nb.njit(**_SER)
def fluid_neighbour_counts(offsets, indices, n):
    """Fluid neighbours of each fluid particle (self and boundary excluded)."""
    counts = np.zeros(n, np.int64)
    for i in range(n):
        c = 0
        for e in range(offsets[i], offsets[i + 1]):
            if indices[e] < n:
                c += 1
        counts[i] = c
    return counts


@nb.njit(**_SER)
def all_finite(a):
    flat = a.ravel()
    for i in range(flat.size):
        if not math.isfinite(flat[i]):
            return False
    return True
