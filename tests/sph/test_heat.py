"""Heat diffusion (thesis eqs. 2.39-2.46): the operator of flamecli.sph.heat and the thermal plugins.

Tiers: the operator against a direct evaluation of eq. 2.44; properties over every implicit
plugin in the registry (heat conservation, maximum principle, agreement with a dense solve);
physics (first-order convergence of backward Euler to the exact solution of the same spatially
discrete system, spreading of a Gaussian at the continuum diffusivity, explicit instability).

Neighbour lists are built by brute force here, independently of the neighbour plugins.
"""
from __future__ import annotations

import math
import re

import numba
import numpy as np
import pytest
import scipy.linalg
from scipy.sparse.linalg import expm_multiply

from flamecli.sph import heat, jit
from flamecli.errors import Unstable
from flamecli.sph.kernels import rest_spacing, support_radius
from flamecli.interfaces import HeatProblem, NeighbourList, ThermalSolver
from flamecli.plugins import registry

MASS = 0.001  # kg, table 3.2
RHO0 = 1.0  # kg/m^3
C = 1.0  # J/K
H = support_radius(MASS, RHO0, 30)  # N_max = 30: h ~ 0.193 m
SPACING = rest_spacing(MASS, RHO0)  # 0.1 m


# --------------------------------------------------------------------------- helpers
def brute_neighbours(x: np.ndarray, h: float, n_query: int | None = None,
                     seed: int = 0) -> NeighbourList:
    """All j != i with |x_i - x_j| < h, rows in random order (the assembly must sort them)."""
    n_query = len(x) if n_query is None else n_query
    rng = np.random.default_rng(seed)
    rows_i, rows_j = [], []
    for start in range(0, n_query, 256):
        stop = min(n_query, start + 256)
        d2 = ((x[start:stop, None, :] - x[None, :, :]) ** 2).sum(-1)
        d2[np.arange(stop - start), np.arange(start, stop)] = np.inf  # j != i
        i, j = np.nonzero(d2 < h * h)
        rows_i.append(i + start)
        rows_j.append(j)
    i, j = np.concatenate(rows_i), np.concatenate(rows_j)
    order = np.lexsort((rng.random(len(i)), i))  # by row, shuffled within each row
    offsets = np.zeros(n_query + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(np.bincount(i, minlength=n_query))
    return NeighbourList(offsets, j[order].astype(np.int32))


def poly6_np(r2: np.ndarray, h: float) -> np.ndarray:
    """eq. 2.14, vectorised."""
    d = np.clip(h * h - r2, 0.0, None)
    return np.where(r2 < h * h, 315.0 / (64.0 * math.pi * h**9) * d**3, 0.0)


def lap_visc_np(r: np.ndarray, h: float) -> np.ndarray:
    """eq. 2.16, vectorised."""
    return np.where(r < h, 45.0 / (math.pi * h**6) * (h - r), 0.0)


def sph_density(x: np.ndarray, nbrs: NeighbourList, n: int) -> np.ndarray:
    """eq. 2.2 over the neighbour list, the particle itself included."""
    counts = np.diff(nbrs.offsets[: n + 1])
    i = np.repeat(np.arange(n), counts)
    j = nbrs.indices[: nbrs.offsets[n]]
    r2 = ((x[i] - x[j]) ** 2).sum(1)
    return MASS * (poly6_np(np.zeros(n), H) + np.bincount(i, poly6_np(r2, H), minlength=n))


def lattice(nside: int, jitter: float = 0.0, seed: int = 0) -> np.ndarray:
    """A cubic lattice at rest spacing (m / rho0)^(1/3), optionally jittered by a fraction of it."""
    g = np.arange(nside) * SPACING
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    if jitter:
        x = x + np.random.default_rng(seed).uniform(-jitter, jitter, x.shape) * SPACING
    return x


def random_cloud(n: int, seed: int, n_floor: int = 0):
    """Uniform random fluid particles at about rest density, plus a row of floor particles below
    them (indices >= n).  Returns (x, nbrs, rho) with rho the fluid SPH densities."""
    rng = np.random.default_rng(seed)
    side = (n * MASS / RHO0) ** (1.0 / 3.0)
    x = rng.uniform(0.0, side, (n, 3))
    if n_floor:
        floor = np.column_stack(
            [rng.uniform(0, side, n_floor), np.full(n_floor, -0.3 * H),
             rng.uniform(0, side, n_floor)]
        )
        x = np.vstack([x, floor])
    nbrs = brute_neighbours(x, H, n_query=n, seed=seed)
    return x, nbrs, sph_density(x, nbrs, n)


def implicit_solvers() -> list[str]:
    reg = registry()
    return [name for name in reg.names("thermal") if reg.get("thermal", name).cls.implicit]


def solver(name: str, **settings) -> ThermalSolver:
    return registry().create("thermal", name, settings)


def dense_backward_euler(problem: HeatProblem) -> np.ndarray:
    A = np.eye(problem.L.shape[0]) + problem.L.toarray()  # eq. 2.45: A = I - D, D = -L
    return np.linalg.solve(A, problem.T_old)


# --------------------------------------------------------------------------- registry
def test_thermal_plugins_load_through_the_registry():
    cg = registry().create("thermal", "cg", {"rtol": 1e-10})
    assert isinstance(cg, ThermalSolver)
    assert cg.rtol == 1e-10 and cg.maxiter == 500
    names = ("none", "explicit", "cg", "amg")
    flags = {name: registry().get("thermal", name).cls.implicit for name in names}
    assert flags == {"none": False, "explicit": False, "cg": True, "amg": True}
    assert {"cg", "amg"} <= set(implicit_solvers())
    space = registry().param_space()
    assert "cg.rtol" in space and "amg.maxiter" in space and "explicit.allow_unstable" in space


def test_none_returns_old_temperatures():
    x, nbrs, rho = random_cloud(200, seed=1)
    T = np.random.default_rng(1).uniform(300, 1000, 200)
    problem = heat.assemble(x, rho, 0.5, MASS, C, H, 0.001, nbrs, 200, T)
    result = solver("none").solve(problem)
    np.testing.assert_array_equal(result.T, T)
    assert result.T is not T


@pytest.mark.parametrize("name", ["none", "explicit", "cg", "amg"])
@pytest.mark.parametrize("n", [0, 1])
def test_empty_and_single_particle(name, n):
    """The host may call with no fluid particles at all (before the first emission)."""
    x = np.zeros((n, 3))
    nbrs = NeighbourList(np.zeros(n + 1, dtype=np.int64), np.zeros(0, dtype=np.int32))
    T = np.full(n, 1000.0)
    problem = heat.assemble(x, np.ones(n), 0.5, MASS, C, H, 0.001, nbrs, n, T)
    np.testing.assert_allclose(solver(name).solve(problem).T, T)


# --------------------------------------------------------------------------- operator
def test_operator_is_eq_2_44():
    """L against a direct dense evaluation of eq. 2.44, with per-particle k (some zero) and
    floor particles, which must not take part (adiabatic floor)."""
    n = 300
    x, nbrs, rho = random_cloud(n, seed=2, n_floor=60)
    rng = np.random.default_rng(2)
    k = rng.uniform(0.01, 3.0, n)
    k[:20] = 0.0  # k_p + k_q = 0 for pairs among these: a_pq = 0
    dt = 0.004
    L = heat.assemble(x, rho, k, MASS, C, H, dt, nbrs, n).L

    assert L.shape == (n, n) and L.has_canonical_format
    for p in range(n):  # sorted columns, diagonal stored
        cols = L.indices[L.indptr[p] : L.indptr[p + 1]]
        assert np.all(np.diff(cols) > 0) and p in cols

    r = np.linalg.norm(x[:n, None, :] - x[None, :n, :], axis=-1)
    ksum = k[:, None] + k[None, :]
    hk = np.divide(4 * k[:, None] * k[None, :], ksum, out=np.zeros((n, n)), where=ksum > 0)
    a = dt / (rho[:, None] * C) * hk * MASS / rho[None, :] * lap_visc_np(r, H)  # eq. 2.44
    np.fill_diagonal(a, 0.0)
    expected = np.diag(a.sum(1)) - a
    np.testing.assert_allclose(L.toarray(), expected, rtol=1e-12, atol=1e-15)
    assert np.array_equal(L.toarray(), L.toarray().T)  # equal masses: W L symmetric, bit for bit


def test_missing_temperatures_are_reported():
    x, nbrs, rho = random_cloud(50, seed=3)
    problem = heat.assemble(x, rho, 0.5, MASS, C, H, 0.001, nbrs, 50)
    with pytest.raises(ValueError, match="T_old"):
        solver("cg").solve(problem)


# --------------------------------------------------------------------------- implicit solvers
@pytest.mark.parametrize("name", implicit_solvers())
def test_implicit_conserves_heat(name):
    """sum(m c T) is conserved: the columns of W L sum to zero, so the heat lost equals the sum
    of the solver's residual, |sum r| <= sqrt(n) ||r|| <= sqrt(n) rtol ||b||."""
    n = 800
    x, nbrs, rho = random_cloud(n, seed=4, n_floor=100)
    rng = np.random.default_rng(4)
    T = rng.uniform(300.0, 1000.0, n)
    k = rng.uniform(0.1, 3.0, n)
    rtol = 1e-10
    problem = heat.assemble(x, rho, k, MASS, C, H, 0.01, nbrs, n, T)
    result = solver(name, rtol=rtol).solve(problem)
    assert result.residual <= rtol
    heat_old = np.sum(MASS * C * T)
    heat_new = np.sum(MASS * C * result.T)
    bound = math.sqrt(n) * rtol * np.linalg.norm(MASS * C * T) * 1.01 + 1e-12 * heat_old
    assert abs(heat_new - heat_old) <= bound
    assert np.std(result.T) < 0.9 * np.std(T)  # heat did diffuse


@pytest.mark.parametrize("name", implicit_solvers())
@pytest.mark.parametrize("k", [0.01, 0.5, 3.0, 30.0])
@pytest.mark.parametrize("dt", [0.0005, 0.001, 0.01])
def test_discrete_maximum_principle(name, k, dt):
    """I + L is an M-matrix with unit row sums: T_new is a convex combination of T_old."""
    n = 400
    x, nbrs, rho = random_cloud(n, seed=5)
    T = np.random.default_rng(5).uniform(300.0, 1000.0, n)
    problem = heat.assemble(x, rho, k, MASS, C, H, dt, nbrs, n, T)
    result = solver(name, rtol=1e-10).solve(problem)
    tol = 1e-6 * (T.max() - T.min())
    assert result.T.min() >= T.min() - tol
    assert result.T.max() <= T.max() + tol
    assert np.ptp(result.T) < np.ptp(T)


@pytest.mark.parametrize("name", implicit_solvers())
@pytest.mark.parametrize("k, dt", [(0.5, 0.001), (3.0, 0.01)])
def test_implicit_agrees_with_dense_solve(name, k, dt):
    n = 700
    x, nbrs, rho = random_cloud(n, seed=6)
    rng = np.random.default_rng(6)
    T = rng.uniform(300.0, 1000.0, n)
    k_p = k * rng.uniform(0.5, 1.5, n)
    problem = heat.assemble(x, rho, k_p, MASS, C, H, dt, nbrs, n, T)
    result = solver(name, rtol=1e-10).solve(problem)
    exact = dense_backward_euler(problem)
    assert np.max(np.abs(result.T - exact)) <= 1e-6 * np.max(np.abs(exact))
    assert result.iterations >= 1
    np.testing.assert_array_equal(problem.T_old, T)  # the input is not modified


def test_cg_is_deterministic_and_reports_non_convergence():
    """Serial and parallel compilations, at any thread count, give bit-identical results:
    rows are written independently and reductions are summed in fixed chunks."""
    n = 1000
    x, nbrs, rho = random_cloud(n, seed=7)
    T = np.random.default_rng(7).uniform(300.0, 1000.0, n)
    problem = heat.assemble(x, rho, 3.0, MASS, C, H, 0.01, nbrs, n, T)
    a = solver("cg").solve(problem)
    threads = numba.get_num_threads()
    runs = []
    try:
        for count in sorted({1, threads}):
            numba.set_num_threads(count)
            parallel = heat.assemble(x, rho, 3.0, MASS, C, H, 0.01, nbrs, n, T, dispatch=jit.PARALLEL)
            cg = solver("cg")
            cg.dispatch = jit.PARALLEL  # the parallel compilation
            runs.append((parallel, cg.solve(parallel)))
    finally:
        numba.set_num_threads(threads)
    for parallel, b in runs:
        assert (parallel.L != problem.L).nnz == 0
        np.testing.assert_array_equal(a.T, b.T)
        assert a.iterations == b.iterations and a.residual <= 1e-8
    capped = solver("cg", maxiter=2).solve(problem)  # returns, does not raise
    assert capped.iterations == 2 and capped.residual > 1e-8
    assert capped.residual < 1.0  # but it did improve on the warm start's residual


# --------------------------------------------------------------------------- physics
def _lattice_problem(nside: int, k: float, dt: float):
    """A lattice, its neighbours and SPH densities, and its heat operator at this dt."""
    x = lattice(nside)
    nbrs = brute_neighbours(x, H)
    rho = sph_density(x, nbrs, len(x))
    return x, nbrs, rho, heat.assemble(x, rho, k, MASS, C, H, dt, nbrs, len(x))


def _gaussian_bump(x: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    centre = 0.5 * (x.min(0) + x.max(0))
    r2 = ((x - centre) ** 2).sum(1)
    return 300.0 + 700.0 * np.exp(-r2 / (2 * sigma**2)), centre


def test_backward_euler_converges_at_first_order():
    """Against the exact solution of the same spatially discrete system, T(t) = exp(-t K) T0
    with K = L/dt (symmetric here, so by eigendecomposition), halving dt halves the error."""
    k, t_end = 0.5, 0.04
    x, nbrs, rho, probe = _lattice_problem(9, k, 1.0)  # dt = 1: L is K itself
    T0, _ = _gaussian_bump(x, 0.15)
    lam, V = scipy.linalg.eigh(probe.L.toarray())
    exact = V @ (np.exp(-t_end * lam) * (V.T @ T0))
    assert np.ptp(exact) < 0.5 * np.ptp(T0)  # diffusion has done real work by t_end

    cg = solver("cg", rtol=1e-13)
    errors = []
    for steps in (5, 10, 20, 40):
        dt = t_end / steps
        problem = heat.assemble(x, rho, k, MASS, C, H, dt, nbrs, len(x), T0)
        T = T0
        for _ in range(steps):
            problem.T_old = T
            T = cg.solve(problem).T
        errors.append(np.max(np.abs(T - exact)))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    # observed orders: 1.057, 1.036, 1.020 (approaching 1 as dt shrinks)
    assert np.all((orders > 0.8) & (orders < 1.2)), orders


def test_gaussian_spreads_at_the_continuum_diffusivity():
    """eq. 2.39 with uniform k is dT/dt = 2k/(rho c) sum_q m/rho_q (T_q - T_p) lapW, and
    sum_q V_q (T_q - T_p) lapW_visc -> laplacian(T) as the integral int r^2 lapW dV / 3 / 2 = 1:
    so D = 2k/(rho c) and the excess heat's second moment grows as d<r^2>/dt = 6 D in 3D.

    The lattice sum replaces that integral by a quadrature on 26 neighbours (h = 1.93 spacings);
    on this lattice the quadrature alone is 1.0487 (m/rho sum_q |r|^2 lapW / 6), and the
    observed growth rates were 1.0487, 1.0482, 1.0446 x 6D over [0, 0.005, 0.01, 0.02] s
    (the last as the bump starts to feel the lattice's edge): we allow 10%.
    """
    k, sigma = 0.5, 0.2
    x, _, rho, probe = _lattice_problem(21, k, 1.0)  # 9,261 particles; dt = 1: L = K
    T0, centre = _gaussian_bump(x, sigma)
    rho_centre = rho[np.argmin(((x - centre) ** 2).sum(1))]
    D = 2.0 * k / (rho_centre * C)
    r2 = ((x - centre) ** 2).sum(1)

    def second_moment(T):
        excess = T - 300.0
        return np.sum(excess * r2) / np.sum(excess)

    times = np.array([0.0, 0.005, 0.01, 0.02])
    moments = [second_moment(expm_multiply(-t * probe.L, T0) if t else T0) for t in times]
    rates = np.diff(moments) / np.diff(times)
    ratio = rates / (6.0 * D)
    assert np.all(np.abs(ratio - 1.0) < 0.10), ratio
    assert np.ptp(ratio) < 0.01  # the rate is constant in time, as continuum diffusion predicts


# --------------------------------------------------------------------------- explicit
def test_explicit_raises_when_unstable_and_diverges_when_allowed():
    x, nbrs, rho = random_cloud(600, seed=8)
    T = np.random.default_rng(8).uniform(300.0, 1000.0, 600)
    problem = heat.assemble(x, rho, 3.0, MASS, C, H, 0.01, nbrs, 600, T)
    lam_true = scipy.linalg.eigvalsh(problem.L.toarray())[-1]
    assert lam_true > 2.0

    with pytest.raises(Unstable) as info:
        solver("explicit").solve(problem)
    message = str(info.value)
    reported = float(re.search(r"dt\*lambda_max = ([0-9.eE+-]+) > 2", message).group(1))
    assert 0.9 * lam_true <= reported <= 1.001 * lam_true, (reported, lam_true)
    assert "implicit" in message

    loose = solver("explicit", allow_unstable=True)
    spread = [np.max(np.abs(T - T.mean()))]
    for _ in range(4):
        result = loose.solve(problem)
        problem.T_old = result.T
        spread.append(np.max(np.abs(result.T - T.mean())))
    assert result.dt_lambda_max > 2.0
    assert spread[-1] > 100.0 * spread[0]  # amplification ~ |1 - dt*lambda_max| per step
    assert np.all(np.diff(spread[1:]) > 0)


def test_explicit_matches_backward_euler_at_small_dt():
    """Both schemes are first order: over a fixed time their difference is O(dt)."""
    n, k, t_end = 500, 0.1, 0.004
    x, nbrs, rho = random_cloud(n, seed=9)
    T0 = np.random.default_rng(9).uniform(300.0, 1000.0, n)
    explicit, implicit = solver("explicit"), solver("cg", rtol=1e-13)
    differences = []
    for steps in (4, 8, 16):
        problem = heat.assemble(x, rho, k, MASS, C, H, t_end / steps, nbrs, n, T0)
        lam_true = scipy.linalg.eigvalsh(problem.L.toarray())[-1]
        T_exp, T_imp = T0, T0
        for _ in range(steps):
            problem.T_old = T_exp
            result = explicit.solve(problem)
            T_exp = result.T
            problem.T_old = T_imp
            T_imp = implicit.solve(problem).T
        assert lam_true < 0.5
        assert lam_true * (1 - 1e-9) <= result.dt_lambda_max <= 2.0  # Gershgorin: an upper bound
        differences.append(np.max(np.abs(T_exp - T_imp)))
    ratios = np.array(differences[:-1]) / np.array(differences[1:])
    assert np.all((ratios > 1.7) & (ratios < 2.3)), ratios  # observed 2.006, 2.001
    assert differences[-1] < 0.05 * np.max(np.abs(T_imp - T0))


def test_amg_is_reproducible_whatever_numpy_global_random_state():
    """pyamg seeds its set-up from numpy's global random state; the plugin pins it for the
    set-up, so the same problem gives the same temperatures bit for bit, and the caller's
    global state is left as it was."""
    n = 600
    x, nbrs, rho = random_cloud(n, seed=7, n_floor=50)
    T = np.random.default_rng(7).uniform(300.0, 1000.0, n)
    problem = heat.assemble(x, rho, np.full(n, 3.0), MASS, C, H, 0.01, nbrs, n, T)
    results = []
    for seed in (1, 2):
        np.random.seed(seed)
        results.append(solver("amg", rtol=1e-6).solve(problem).T)
        assert np.random.get_state()[1][0] == np.random.RandomState(seed).get_state()[1][0]
    assert np.array_equal(results[0], results[1])
