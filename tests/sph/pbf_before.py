"""The direct PBF and velocity kernels the solver ran before the pair-cache forms of
:mod:`flamecli.sph.pairs` replaced them (flamecli/sph/pbf.py at 785f30d: ``constraint_lambda``,
``constraint_delta``, ``xsph``, ``vorticity``, ``confinement``), each computing every kernel
weight itself.  Only the kernels, serial (``prange`` runs as ``range`` without
``parallel=True``): tests/sph/test_speed.py checks that today's pair kernels equal them bit
for bit.  Nothing in flamecli/ imports this file; the equations themselves are checked on the
production kernels by tests/physics/test_equations.py.
"""
from __future__ import annotations

import math

import numba as nb

from flamecli.sph.kernels import poly6_c, poly6_coef, spiky_coef, spiky_grad_scale_c


@nb.njit(cache=True, fastmath=False)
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


@nb.njit(cache=True, fastmath=False)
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


@nb.njit(cache=True, fastmath=False)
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


@nb.njit(cache=True, fastmath=False)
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


@nb.njit(cache=True, fastmath=False)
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
