"""SPH smoothing kernels (Mueller et al. 2003), thesis eqs. 2.14-2.16.

Pure functions, compiled with numba so the solver's kernels can inline them; they also
accept plain floats from Python (tests call them directly).
"""
from __future__ import annotations

import math

import numba as nb

_JIT = dict(cache=True, fastmath=False, inline="always")


@nb.njit(**_JIT)
def poly6_coef(h: float) -> float:
    return 315.0 / (64.0 * math.pi * h ** 9)


@nb.njit(**_JIT)
def poly6_c(r2: float, h2: float, coef: float) -> float:
    """Poly6 with its constants precomputed (``h2 = h^2``, ``coef = poly6_coef(h)``): the form
    the solver's loops use, so the constant is not recomputed for every pair."""
    if r2 >= h2:
        return 0.0
    d = h2 - r2
    return coef * d * d * d


@nb.njit(**_JIT)
def poly6(r2: float, h: float) -> float:
    """eq. 2.14: W(r, h) = 315 / (64 pi h^9) (h^2 - |r|^2)^3, for |r| < h; takes |r|^2."""
    return poly6_c(r2, h * h, poly6_coef(h))


@nb.njit(**_JIT)
def spiky_coef(h: float) -> float:
    return -45.0 / (math.pi * h ** 6)


@nb.njit(**_JIT)
def spiky_grad_scale_c(r: float, h: float, coef: float) -> float:
    """Spiky gradient scale with its constant precomputed (``coef = spiky_coef(h)``)."""
    if r >= h or r <= 0.0:
        return 0.0
    d = h - r
    return coef * d * d / r


@nb.njit(**_JIT)
def spiky_grad_scale_v(r: float, h: float, coef: float) -> float:
    """:func:`spiky_grad_scale_c`, the same value bit for bit (NaN included), with no branch
    around its division: numba guards a division by a possible zero with a branch that keeps
    a loop over pairs from vectorising, so the divisor is 1 where the result is 0."""
    outside = r >= h or r <= 0.0
    d = h - r
    s = coef * d * d / (1.0 if outside else r)
    return 0.0 if outside else s


@nb.njit(**_JIT)
def spiky_grad_scale(r: float, h: float) -> float:
    """eq. 2.15 as a scalar: grad W(r, h) = s(|r|) * r with s = -45 / (pi h^6) (h - |r|)^2 / |r|.

    Multiply by the vector r = x_i - x_j.  Zero at r = 0 (the gradient is undefined there and
    its contribution to any sum over neighbours vanishes by symmetry).
    """
    return spiky_grad_scale_c(r, h, spiky_coef(h))


@nb.njit(**_JIT)
def viscosity_coef(h: float) -> float:
    return 45.0 / (math.pi * h ** 6)


@nb.njit(**_JIT)
def viscosity_laplacian_c(r: float, h: float, coef: float) -> float:
    """Viscosity Laplacian with its constant precomputed (``coef = viscosity_coef(h)``): the
    form the heat assembly's loop uses (LLVM did not hoist ``h ** 6`` and the division out of
    that loop: 25% of the assembly at 1k particles; docs/speed.md)."""
    if r >= h:
        return 0.0
    return coef * (h - r)


@nb.njit(**_JIT)
def viscosity_laplacian(r: float, h: float) -> float:
    """eq. 2.16: lap W(r, h) = 45 / (pi h^6) (h - |r|), for |r| < h."""
    return viscosity_laplacian_c(r, h, viscosity_coef(h))


def support_radius(mass: float, rest_density: float, n_max: int) -> float:
    """h = cbrt(3 m N_max / (4 pi rho0)): N_max neighbours in the support sphere at rest."""
    return (3.0 * mass * n_max / (4.0 * math.pi * rest_density)) ** (1.0 / 3.0)


def rest_spacing(mass: float, rest_density: float) -> float:
    """Lattice spacing at rest density: each particle occupies m / rho0."""
    return (mass / rest_density) ** (1.0 / 3.0)
