"""Position Based Fluids and the velocity-level stages, as numba kernels over arrays
(thesis section 2.3, Macklin & Mueller 2013; eqs. 2.2, 2.12, 2.17, 2.26, PBF steps 1 and 3).

Conventions shared by every kernel:
- ``pts`` holds all points: fluid particles ``[0, n)`` followed by fixed floor boundary
  particles ``[n, len(pts))``; only fluid particles are updated.
- Neighbour lists are compressed rows (``offsets``, ``indices``) for the ``n`` fluid
  particles, over all points.
- ``psi`` is the boundary particles' mass ``rho0 V_b`` (Akinci 2012, eq. 2.17).

Every loop over particles is a ``prange`` whose iterations write only their own row, so
results are bit-identical for any thread count.

The density constraint and the velocity stages (eqs. 2.13, 2.33-2.38) are in
:mod:`flamecli.sph.pairs`, which keeps the kernel weights per pair and reuses them (re-exported
here, those that flamecli/lab/bench.py names ``pbf.*``).
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .jit import kernel
from .kernels import poly6, poly6_c, poly6_coef
from .pairs import PairBuffers, constraint_delta_pairs, constraint_lambda_pairs  # noqa: F401 (re-exported)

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
def limit_delta(dp, n, cap):
    """Each particle's correction shortened to at most ``cap`` (a length), its direction kept
    (beyond the thesis: ``pbf_max_correction``; docs/look.md, decision 19)."""
    cap2 = cap * cap
    for i in nb.prange(n):
        d2 = dp[i, 0] * dp[i, 0] + dp[i, 1] * dp[i, 1] + dp[i, 2] * dp[i, 2]
        if d2 > cap2:
            s = cap / math.sqrt(d2)
            for a in range(3):
                dp[i, a] *= s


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
    """Whether every value is finite: an AND over all of them, with no early exit, which LLVM
    vectorises (the checks after velocity update, vorticity and heat; 0.07 -> 0.02 ms for
    a 98k-particle field, docs/speed.md, eighth round)."""
    flat = a.ravel()
    ok = True
    for i in range(flat.size):
        ok &= math.isfinite(flat[i])
    return ok
