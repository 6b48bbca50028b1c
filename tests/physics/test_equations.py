"""One test per equation of thesis chapter 2 that the solver implements, each on a small
hand-made case whose answer is known independently of the code: either a physical fact
(the vorticity of a rigid rotation is 2 Omega; a lattice site of the floor sees rho0 from it;
confinement spins a vortex up) or the thesis's equation typed again here from METHOD.md,
never read back from the code.  A wrong sign, a dropped or doubled term, a swapped index
fails at least one of them (``scripts/mutation.py`` checks that, see docs/mutation.md).

The production kernels are called directly: the PBF and velocity stages as the solver runs
them, the pair kernels of :mod:`flamecli.sph.pairs`, through the adapters below, which fill and
read their per-pair buffers in the solver's order; and the solver's own stages are driven
through :class:`~flamecli.solver.Simulation` on scenes of one to a few hundred particles.
Every case is small enough to run with ``NUMBA_DISABLE_JIT=1`` (the mutation check does).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from flamecli.sph import pairs, pbf
from flamecli.sph.kernels import poly6, spiky_grad_scale, support_radius, viscosity_laplacian
from flamecli.interfaces import NeighbourList
from flamecli.config.presets import load_preset
from flamecli.solver import Simulation

M, RHO0 = 0.001, 1.0  # table 3.2
H = support_radius(M, RHO0, 30)  # 0.1928 m
A = 0.1  # rest spacing (m / rho0)^(1/3)
G = 9.8


# --------------------------------------------------------------------------- the equations, typed again
def W(r2, h=H):
    """eq. 2.14 (Poly6) as printed, vectorised."""
    r2 = np.asarray(r2, dtype=float)
    return np.where(r2 < h * h, 315.0 / (64.0 * math.pi * h ** 9) * np.clip(h * h - r2, 0, None) ** 3, 0.0)


def grad_W(d, h=H):
    """eq. 2.15 (Spiky gradient) as printed: -45/(pi h^6) (h - |r|)^2 r/|r|, rows of d = x_i - x_j."""
    d = np.atleast_2d(np.asarray(d, dtype=float))
    r = np.linalg.norm(d, axis=1)
    out = np.zeros_like(d)
    ok = (r > 0) & (r < h)
    out[ok] = (-45.0 / (math.pi * h ** 6) * (h - r[ok]) ** 2 / r[ok])[:, None] * d[ok]
    return out


def W_viscosity(r, h=H):
    """Mueller 2003's viscosity kernel, whose Laplacian eq. 2.16 is meant to be."""
    return 15.0 / (2.0 * math.pi * h ** 3) * (-r ** 3 / (2 * h ** 3) + r ** 2 / h ** 2 + h / (2 * r) - 1.0)


def neighbours(pts, n, h=H):
    """All j != i with |x_i - x_j| < h for the first n points, by plain numpy (no plugin)."""
    d2 = ((pts[:n, None, :] - pts[None, :, :]) ** 2).sum(-1)
    d2[np.arange(n), np.arange(n)] = np.inf
    rows = [np.flatnonzero(d2[i] < h * h) for i in range(n)]
    offsets = np.zeros(n + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(r) for r in rows])
    idx = np.concatenate(rows).astype(np.int32) if rows else np.zeros(0, np.int32)
    return NeighbourList(offsets, idx)


# --------------------------------------------------------------------------- the production pair kernels
# The solver (flamecli/solver.py) runs the PBF and velocity stages as the pair kernels of
# flamecli/sph/pairs.py: a first pass over the neighbour list stores each pair's kernel weights
# in a PairBuffers, and the passes after it at the same positions read them back.  These
# adapters take and fill the buffers exactly as the solver's stages do, and return what the
# stage would write.
def pbf_iteration(pts, n, nb, psi, relaxation, eps=1e-6, rho0=RHO0, h=H, scorr_k=0.0):
    """One Jacobi iteration of ``Simulation._density_constraint`` (eqs. 2.33-2.36), before
    ``apply_delta``: the lambda pass keeps each pair's spiky scale (and, with s_corr, its Poly6
    weight), the delta pass reads them.  Returns (rho, C, lambda, dp)."""
    rho, lam, c, dp = np.empty(n), np.empty(n), np.empty(n), np.empty((n, 3))
    w, gs = pairs.PairBuffers().take(len(nb.indices))
    pairs.constraint_lambda_pairs(pts, n, nb.offsets, nb.indices, M, psi, h, rho0, eps, rho, lam, c,
                                  scorr_k > 0, w, gs)
    pairs.constraint_delta_pairs(pts, n, nb.offsets, nb.indices, M, psi, rho0, lam, relaxation, scorr_k,
                                 poly6((0.2 * h) ** 2, h), w, gs, dp)  # Macklin's dq = 0.2 h
    return rho, c, lam, dp


def pair_weights(pts, n, nb, psi=np.zeros(0), h=H):
    """``Simulation._density`` where XSPH or vorticity run: the density (eq. 2.2) and each
    pair's Poly6 weight and spiky gradient scale at these positions.  Returns (rho, w, gs)."""
    rho = np.empty(n)
    w, gs = pairs.PairBuffers().take(len(nb.indices))
    pairs.density_pairs(pts, n, nb.offsets, nb.indices, M, psi, h, rho, w, gs)
    return rho, w, gs


def xsph(pts, v, n, nb, eps):
    """``Simulation._xsph`` (eq. 2.13) after ``_density``: the new velocities."""
    _, w, _ = pair_weights(pts, n, nb)
    out = np.empty_like(v)
    pairs.xsph_pairs(v, n, nb.offsets, nb.indices, w, eps, out)
    return out


def vorticity(pts, v, n, nb):
    """The first half of ``Simulation._vorticity`` (eq. 2.37) after ``_density``: omega."""
    _, _, gs = pair_weights(pts, n, nb)
    omega = np.empty((n, 3))
    pairs.vorticity_pairs(pts[:n], v, n, nb.offsets, nb.indices, gs, omega)
    return omega


def confinement(pts, v, n, nb, omega, eps_vort, dt):
    """The second half of ``Simulation._vorticity`` (eq. 2.38) after ``_density``, for a given
    omega: v += dt eps_vort (N x omega), in place."""
    _, _, gs = pair_weights(pts, n, nb)
    pairs.confinement_pairs(pts[:n], v, n, nb.offsets, nb.indices, gs, omega, eps_vort, dt)


def _density_direct(pts, n, nb, psi, h):
    rho = np.empty(n)
    pbf.density(pts, n, nb.offsets, nb.indices, M, psi, h, rho)
    return rho


#: Every form of eq. 2.2 the solver runs: ``_density`` without XSPH and vorticity (the direct
#: kernel), ``_density`` with them (keeping the pairs' weights), and the density the PBF lambda
#: pass sums for C (eq. 2.33).
DENSITY_FORMS = {
    "direct": _density_direct,
    "kept-weights": lambda pts, n, nb, psi, h: pair_weights(pts, n, nb, psi, h)[0],
    "pbf-lambda": lambda pts, n, nb, psi, h: pbf_iteration(pts, n, nb, psi, 1.0, h=h)[0],
}


def lattice(side, spacing=A, centre=(0.0, 0.0, 0.0)):
    """A cube of side**3 points centred on ``centre`` (odd side: a point sits at the centre)."""
    t = (np.arange(side) - (side - 1) / 2) * spacing
    g = np.stack(np.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3)
    return g + np.asarray(centre, dtype=float)


def centre_index(pts, centre=(0.0, 0.0, 0.0)):
    return int(np.argmin(((pts - np.asarray(centre)) ** 2).sum(1)))


def tiny_sim(**overrides):
    """The thesis scene with emission and the floor off unless asked: an empty domain for
    hand-placed particles (a small emitter keeps the floor small where it is asked for)."""
    params = {"emission_rate": 0.0, "floor": False, **overrides}
    if params["floor"] and "emitter_radius" not in overrides:
        params["emitter_radius"] = 0.1
    return Simulation(load_preset("thesis").with_changes(overrides=params), warmup=False)


def place(sim, x, v=None, T=None):
    x = np.atleast_2d(np.asarray(x, dtype=float))
    v = np.zeros_like(x) if v is None else np.atleast_2d(np.asarray(v, dtype=float))
    T = sim.params["emit_temperature"] if T is None else T
    sim.state.append(x, v, T, sim.params["conductivity"])


def find_neighbours_at_positions(sim):
    """The stages that follow ``neighbours`` read the predicted points and their lists; a
    zero-dt predict puts the predicted points at the current positions."""
    dt = sim.dt
    sim.dt = 0.0
    try:
        sim._predict()
    finally:
        sim.dt = dt
    sim._neighbours()


# --------------------------------------------------------------------------- kernels, eqs. 2.14-2.16
def test_poly6_matches_eq_2_14_and_an_isolated_particle_has_density_0_22():
    for r2 in (0.0, 0.3 * H * H, 0.99 * H * H, H * H, 2 * H * H):
        assert poly6(r2, H) == pytest.approx(float(W(r2)), rel=1e-13, abs=0)
    # METHOD.md 9.4: an isolated particle has SPH density 0.22 (self term m W(0))
    assert M * poly6(0.0, H) == pytest.approx(0.2188, rel=1e-3)


@pytest.mark.parametrize("h", [0.05, H, 1.0])
def test_spiky_gradient_is_the_3d_gradient_of_the_spiky_kernel(h):
    """eq. 2.15 is grad of W_spiky = 15/(pi h^6) (h - r)^3: central differences in x, y, z."""
    spiky = lambda p: 15.0 / (math.pi * h ** 6) * max(h - np.linalg.norm(p), 0.0) ** 3
    rng = np.random.default_rng(5)
    for _ in range(20):
        d = rng.normal(size=3)
        d *= rng.uniform(0.1, 0.9) * h / np.linalg.norm(d)
        e = 1e-6 * h
        fd = np.array([(spiky(d + e * u) - spiky(d - e * u)) / (2 * e) for u in np.eye(3)])
        got = spiky_grad_scale(float(np.linalg.norm(d)), h) * d
        np.testing.assert_allclose(got, fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max())
        assert np.dot(got, d) < 0  # W falls with distance: the gradient points back to j


@pytest.mark.parametrize("h", [0.05, H, 1.0])
def test_viscosity_laplacian_is_the_laplacian_of_the_viscosity_kernel(h):
    """eq. 2.16 against a 7-point finite-difference Laplacian of Mueller's viscosity kernel
    (itself checked to integrate to one, so the reference is not a retyped eq. 2.16)."""
    total, _ = quad(lambda r: 4 * math.pi * r * r * W_viscosity(r, h), 0.0, h)
    assert total == pytest.approx(1.0, rel=1e-9)
    f = lambda p: W_viscosity(float(np.linalg.norm(p)), h)
    rng = np.random.default_rng(7)
    for _ in range(20):
        d = rng.normal(size=3)
        d *= rng.uniform(0.15, 0.9) * h / np.linalg.norm(d)
        e = 1e-4 * h
        lap = sum(f(d + e * u) + f(d - e * u) - 2 * f(d) for u in np.eye(3)) / (e * e)
        assert viscosity_laplacian(float(np.linalg.norm(d)), h) == pytest.approx(lap, rel=1e-5)
    assert viscosity_laplacian(h, h) == 0.0 and viscosity_laplacian(1.5 * h, h) == 0.0


def test_kernel_gradients_sum_to_zero_over_a_symmetric_neighbourhood():
    """Over a point-symmetric neighbourhood sum_j grad W(x_i - x_j) = 0, and the first moment
    sum_j (x_i - x_j) (x) grad W(x_i - x_j) is a multiple of the identity (on a cubic
    lattice): with the code's kernel, through the solver's own PBF correction (a particle at
    the centre of a symmetric block does not move) and through its vorticity (a uniform flow
    has none)."""
    pts = lattice(5, 0.8 * A)
    c = centre_index(pts)
    d = pts[c] - np.delete(pts, c, axis=0)
    g = np.array([spiky_grad_scale(float(np.linalg.norm(x)), H) * x for x in d])
    assert np.abs(g).sum() > 1.0  # the neighbourhood is not empty
    np.testing.assert_allclose(g.sum(0), 0.0, atol=1e-9 * np.abs(g).sum())
    moment = d.T @ g
    np.testing.assert_allclose(moment, moment[0, 0] * np.eye(3), atol=1e-9 * abs(moment[0, 0]))
    # the PBF correction of the centre particle vanishes (its symmetric partners share lambda)
    n = len(pts)
    nb = neighbours(pts, n)
    _, _, _, dp = pbf_iteration(pts, n, nb, np.zeros(0), 1.0)
    assert np.abs(dp).max() > 1e-3
    np.testing.assert_allclose(dp[c], 0.0, atol=1e-12 * np.abs(dp).max())
    # a uniform flow has no vorticity anywhere
    v = np.tile([0.3, -1.2, 2.0], (n, 1))
    np.testing.assert_allclose(vorticity(pts, v, n, nb), 0.0, atol=1e-9)


# --------------------------------------------------------------------------- density, eqs. 2.2 and 2.17
@pytest.mark.parametrize("form", DENSITY_FORMS)
def test_density_eq_2_2_hand_sum(form):
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.15, 0.15, (12, 3))
    n = len(pts)
    nb = neighbours(pts, n)
    rho = DENSITY_FORMS[form](pts, n, nb, np.zeros(0), H)
    d2 = ((pts[:, None] - pts[None]) ** 2).sum(-1)
    np.testing.assert_allclose(rho, M * W(d2).sum(1), rtol=1e-13)  # self included: W(0)


def floor_layer(half, spacing=A):
    t = np.arange(-half, half + 1) * spacing
    gx, gz = np.meshgrid(t, t, indexing="ij")
    return np.stack([gx.ravel(), np.full(gx.size, -0.5 * spacing), gz.ravel()], 1)


@pytest.mark.parametrize("form", DENSITY_FORMS)
@pytest.mark.parametrize("rho0", [1.0, 2.5])
def test_floor_lattice_site_sees_rest_density_from_the_floor(rho0, form):
    """eq. 2.17 (Akinci 2012): psi_b = rho0 V_b with V_b = 1 / sum_b' W.  A point at the site
    of an interior boundary particle therefore gets exactly rho0 from the floor: its density
    is its own m W(0) plus rho0, whatever the lattice, h or rho0."""
    h = support_radius(M, rho0, 30)
    layer = floor_layer(6, spacing=(M / rho0) ** (1 / 3))
    psi = rho0 * pbf.boundary_volumes(layer, h)
    b0 = centre_index(layer, layer.mean(0))
    pts = np.vstack([layer[b0][None], layer])
    nb = neighbours(pts, 1, h)
    assert nb.offsets[1] == 9  # its boundary neighbours: the coincident one and 8 around it
    rho = DENSITY_FORMS[form](pts, 1, nb, psi, h)
    assert rho[0] - M * float(W(0.0, h)) == pytest.approx(rho0, rel=1e-12)


@pytest.mark.parametrize("rho0", [1.0, 2.0])
def test_simulation_density_with_and_without_the_floor(rho0):
    """The solver's density stage (eq. 2.2 with the floor's psi, eq. 2.17): particles near the
    floor surface at the centre, against a hand sum over an ideal infinite layer half a rest
    spacing below the floor."""
    h = support_radius(M, rho0, 30)
    spacing = (M / rho0) ** (1 / 3)
    spots = np.array([[0.0, 0.0, 0.0], [0.0, 2 * h, 0.0], [0.07, 0.03, -0.04]])
    sim_on, sim_off = tiny_sim(floor=True, rest_density=rho0), tiny_sim(rest_density=rho0)
    for sim in (sim_on, sim_off):
        place(sim, spots)
        find_neighbours_at_positions(sim)
        sim._density()
    d2 = ((spots[:, None] - spots[None]) ** 2).sum(-1)
    fluid = M * W(d2, h).sum(1)
    np.testing.assert_allclose(sim_off.state.rho, fluid, rtol=1e-13)
    layer = floor_layer(20, spacing)  # every boundary particle near the centre is interior
    S0 = W(((layer - layer[centre_index(layer, [0, -0.5 * spacing, 0])]) ** 2).sum(1), h).sum()
    floor = rho0 * np.array([W(((layer - p) ** 2).sum(1), h).sum() for p in spots]) / S0
    assert floor[0] > 0.3 * rho0 and floor[1] == 0.0  # the floor matters at the bottom only
    np.testing.assert_allclose(sim_on.state.rho, fluid + floor, rtol=1e-10)


# --------------------------------------------------------------------------- external force, eq. 2.12
@pytest.mark.parametrize("T,alpha,beta,rho0", [(1000.0, 1.0, 0.3586, 1.0), (300.0, 1.0, 0.3586, 1.0),
                                               (650.0, 2.0, 0.5, 1.0), (1000.0, 1.0, 0.3586, 2.0),
                                               (1000.0, 3.0, 0.0, 1.0)])
def test_external_force_eq_2_12(T, alpha, beta, rho0):
    """F = alpha rho g - beta (T - T_amb) g per volume, g = (0, -9.8, 0): a particle's upward
    acceleration is beta (T - T_amb) |g| / rho0 - alpha |g| (METHOD.md 9.4; at emission about
    2,460 m/s^2); nothing horizontal."""
    dt = 0.001
    sim = tiny_sim(gravity_scale=alpha, buoyancy=beta, rest_density=rho0)
    v0 = np.array([[0.4, 1.0, -0.2]])
    place(sim, [[0.0, 1.0, 0.0]], v0, T=T)
    sim._external_force()
    a = beta * (T - 300.0) * G / rho0 - alpha * G
    np.testing.assert_allclose(sim.state.v, v0 + [[0.0, dt * a, 0.0]], rtol=1e-14)
    if T == 1000.0 and beta == 0.3586 and rho0 == 1.0:
        assert a == pytest.approx(2450.2, rel=1e-4)


def test_external_force_sph_density_option_divides_buoyancy_by_the_particle_density():
    sim = tiny_sim(buoyancy_density="sph")
    place(sim, [[0.0, 1.0, 0.0], [1.0, 1.0, 0.0]], T=800.0)
    sim.state.rho[:] = [0.5, 0.0]  # no SPH density yet: rho0
    sim._external_force()
    a = sim.params["buoyancy"] * 500.0 * G / np.array([0.5, RHO0]) - G
    np.testing.assert_allclose(sim.state.v[:, 1], sim.dt * a, rtol=1e-14)


# --------------------------------------------------------------------------- predict and eq. 2.26
def test_isolated_particle_step_is_symplectic_euler():
    """A lone particle far from the floor: predict (p = x + dt v), PBF (no neighbours: no
    correction), eq. 2.26 v = (p - x)/dt.  One whole step of the solver."""
    sim = tiny_sim(conductivity=0.0, cooling_rate=0.0)
    x0, v0 = np.array([0.3, 2.0, -0.1]), np.array([1.0, 4.0, -2.0])
    place(sim, x0, v0)
    sim.step()
    a = sim.params["buoyancy"] * 700.0 * G - G
    v1 = v0 + [0.0, sim.dt * a, 0.0]
    np.testing.assert_allclose(sim.state.v[0], v1, rtol=1e-12)
    np.testing.assert_allclose(sim.state.x[0], x0 + sim.dt * v1, rtol=1e-14)


@pytest.mark.parametrize("iterations", [0, 3])
def test_floor_clamp_stops_a_falling_particle_at_the_floor(iterations):
    """The floor y = 0 clamps the prediction (PBF step 1) and, when PBF runs, every Jacobi
    update too: either alone stops the particle at the floor."""
    sim = tiny_sim(buoyancy=0.0, conductivity=0.0, cooling_rate=0.0, pbf_iterations=iterations)
    place(sim, [0.0, 0.002, 0.0], [0.0, -5.0, 0.0])
    sim.step()
    assert sim.state.x[0, 1] == 0.0
    assert sim.state.v[0, 1] == pytest.approx(-0.002 / sim.dt, rel=1e-12)  # eq. 2.26 from the clamp


# --------------------------------------------------------------------------- PBF, eqs. 2.33-2.36
def thesis_pbf(pts, n, psi, rho0, eps, mass, unit_mass, scorr_k=0.0):
    """eqs. 2.33-2.36 typed from METHOD.md.  ``unit_mass``: the thesis as printed (Macklin's
    unit-mass gradient, grad_k C_i = (1/rho0) grad W, masses counted in units of the particle
    mass: 1 for a fluid particle, psi_b / m for a boundary one); otherwise every neighbour's
    term carries its mass (m_j or psi_b).  Boundary particles (index >= n) add to rho_i and
    to grad_{p_i} C_i, have no lambda of their own and are not moved.  ``scorr_k``: Macklin &
    Mueller 2013's tensile term in eq. 2.36, s_corr = -k (W(p_i - p_j) / W(dq))^4 with
    dq = 0.2 h, added to every pair's lambda_i + lambda_j (METHOD.md 9.5; not in the thesis)."""
    mj = np.concatenate([np.full(n, mass), psi])
    mj_grad = mj / mass if unit_mass else mj
    lam, C = np.zeros(n), np.zeros(n)
    for i in range(n):
        d = pts[i] - pts
        r2 = (d ** 2).sum(1)
        near = (r2 < H * H)
        near[i] = False
        rho = mass * float(W(0.0)) + (mj[near] * W(r2[near])).sum()  # eq. 2.2
        C[i] = rho / rho0 - 1.0  # eq. 2.33
        g = mj_grad[near, None] * grad_W(d[near]) / rho0  # eq. 2.34, k = j: minus this
        grad_i = g.sum(0)  # eq. 2.34, k = i
        fluid = np.flatnonzero(near) < n
        lam[i] = -C[i] / ((g[fluid] ** 2).sum() + (grad_i ** 2).sum() + eps)  # eq. 2.35
    dp = np.zeros((n, 3))
    for i in range(n):
        d = pts[i] - pts
        r2 = (d ** 2).sum(1)
        near = np.flatnonzero(r2 < H * H)
        near = near[near != i]
        lam_j = np.array([lam[j] if j < n else 0.0 for j in near])
        s_corr = -scorr_k * (W(r2[near]) / W((0.2 * H) ** 2)) ** 4
        dp[i] = ((mj_grad[near] * (lam[i] + lam_j + s_corr))[:, None] * grad_W(d[near])).sum(0) / rho0  # eq. 2.36
    return C, lam, dp


def pbf_case(seed=3, n=30, floor=True):
    rng = np.random.default_rng(seed)
    fluid = rng.uniform([-0.15, 0.0, -0.15], [0.15, 0.2, 0.15], (n, 3))
    layer = floor_layer(4)
    bpts = layer if floor else np.zeros((0, 3))
    psi = RHO0 * pbf.boundary_volumes(bpts, H) if floor else np.zeros(0)
    return np.vstack([fluid, bpts]), n, psi


def code_pbf(pts, n, psi, relaxation, eps=1e-6, rho0=RHO0, scorr_k=0.0):
    rho, c, lam, dp = pbf_iteration(pts, n, neighbours(pts, n), psi, relaxation, eps, rho0, scorr_k=scorr_k)
    return c, lam, dp, rho


@pytest.mark.parametrize("floor", [False, True])
def test_pbf_mass_consistent_lambda_and_correction(floor):
    pts, n, psi = pbf_case(floor=floor)
    C, lam, dp = thesis_pbf(pts, n, psi, RHO0, 1e-6, M, unit_mass=False)
    c_code, lam_code, dp_code, _ = code_pbf(pts, n, psi, 1.0)
    assert np.abs(C).max() > 0.1 and np.abs(dp).max() > 1e-3  # a case where it matters
    np.testing.assert_allclose(c_code, C, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(lam_code, lam, rtol=1e-10)
    np.testing.assert_allclose(dp_code, dp, rtol=1e-9, atol=1e-12 * np.abs(dp).max())


@pytest.mark.parametrize("floor", [False, True])
def test_pbf_thesis_literal_equations_as_printed(floor):
    """METHOD.md 9.2: the thesis's unit-mass eqs. 2.34-2.36 with m = 0.001 are the solver with
    relaxation = m (up to eps, which is 1e-6 against m^2 sum |grad C|^2 ~ 1e3)."""
    pts, n, psi = pbf_case(floor=floor)
    C, lam, dp = thesis_pbf(pts, n, psi, RHO0, 1e-6, M, unit_mass=True)
    c_code, _, dp_code, _ = code_pbf(pts, n, psi, M)
    np.testing.assert_allclose(c_code, C, rtol=1e-12, atol=1e-14)
    assert np.abs(dp).max() > 1e-7
    np.testing.assert_allclose(dp_code, dp, rtol=1e-6, atol=1e-9 * np.abs(dp).max())


def test_pbf_epsilon_and_rest_density_enter_as_printed():
    pts, n, psi = pbf_case(seed=4, n=20, floor=True)
    for eps, rho0 in ((1e3, RHO0), (1e-6, 1.7)):
        C, lam, dp = thesis_pbf(pts, n, psi * rho0, rho0, eps, M, unit_mass=False)
        c_code, lam_code, dp_code, _ = code_pbf(pts, n, psi * rho0, 1.0, eps=eps, rho0=rho0)
        np.testing.assert_allclose(c_code, C, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(lam_code, lam, rtol=1e-10)
        np.testing.assert_allclose(dp_code, dp, rtol=1e-9, atol=1e-12 * np.abs(dp).max())


@pytest.mark.parametrize("floor", [False, True])
def test_pbf_tensile_term_s_corr_enters_the_correction_as_macklin_writes_it(floor):
    """Macklin's s_corr (METHOD.md 9.5, at its usual k = 0.1): the correction of eq. 2.36 with
    lambda_i + lambda_j + s_corr, s_corr = -k (W / W(0.2 h))^4; lambda itself unchanged."""
    pts, n, psi = pbf_case(floor=floor)
    _, lam, dp = thesis_pbf(pts, n, psi, RHO0, 1e-6, M, unit_mass=False, scorr_k=0.1)
    _, _, dp_plain = thesis_pbf(pts, n, psi, RHO0, 1e-6, M, unit_mass=False)
    _, lam_code, dp_code, _ = code_pbf(pts, n, psi, 1.0, scorr_k=0.1)
    assert np.abs(dp - dp_plain).max() > 0.1 * np.abs(dp).max()  # a case where s_corr matters
    np.testing.assert_allclose(lam_code, lam, rtol=1e-10)
    np.testing.assert_allclose(dp_code, dp, rtol=1e-9, atol=1e-12 * np.abs(dp).max())


def test_simulation_density_constraint_stage_moves_by_the_thesis_correction():
    """The solver's stage: one iteration, mass-consistent, on a compressed pair of particles
    above the floor; then the density error it reports is the mean |C| before the move."""
    sim = tiny_sim(pbf_iterations=1, pbf_relaxation=1.0)
    x = np.array([[0.0, 1.0, 0.0], [0.05, 1.0, 0.0], [0.0, 1.04, 0.03]])
    place(sim, x)
    find_neighbours_at_positions(sim)
    sim._density_constraint()
    C, _, dp = thesis_pbf(x, 3, np.zeros(0), RHO0, 1e-6, M, unit_mass=False)
    np.testing.assert_allclose(sim._cur_pts[:3], x + dp, rtol=1e-12, atol=1e-15)
    assert sim.stats.density_error == [pytest.approx(np.abs(C).mean(), rel=1e-12)]
    # isolated particles are under-dense (C < 0): unclamped PBF (Macklin; METHOD.md 9.3) pulls
    # them together; pairwise-antisymmetric corrections keep the centroid
    assert (C < 0).all()
    after = sim._cur_pts[:3]
    dist = lambda p: sum(np.linalg.norm(p[i] - p[j]) for i in range(3) for j in range(i))
    assert dist(after) < dist(x) - 1e-3
    np.testing.assert_allclose(after.mean(0), x.mean(0), rtol=0, atol=1e-15)


# --------------------------------------------------------------------------- XSPH, eq. 2.13
@pytest.mark.parametrize("r", [0.3 * H, 0.8 * H], ids=["0.3h", "0.8h"])
def test_xsph_two_particles_move_towards_each_other_by_the_stated_fraction(r):
    """eq. 2.13, thesis-literal (no m/rho): v_i += eps sum_j (v_j - v_i) W.  Two particles:
    their velocity difference shrinks by the factor 1 - 2 eps W(r), their mean is kept."""
    eps = 1e-4
    x = np.array([[0.0, 1.0, 0.0], [r, 1.0, 0.0], [5.0, 1.0, 0.0]])  # the third is out of reach
    v = np.array([[1.0, 2.0, -3.0], [-0.5, 7.0, 1.0], [9.0, 9.0, 9.0]])
    out = xsph(x, v, 3, neighbours(x, 3), eps)
    f = eps * float(W(r * r))
    assert 1e-4 < f < 0.2
    np.testing.assert_allclose(out[0] - out[1], (1 - 2 * f) * (v[0] - v[1]), rtol=1e-12)
    np.testing.assert_allclose(out[:2].mean(0), v[:2].mean(0), rtol=1e-13)
    np.testing.assert_array_equal(out[2], v[2])


def test_xsph_stage_uses_eps_visc_and_ignores_the_floor():
    sim = tiny_sim(xsph=0.002, floor=True)
    x = np.array([[0.0, 0.0, 0.0], [0.1, 0.02, 0.0]])  # on the floor: boundary neighbours too
    v = np.array([[0.0, 1.0, 0.0], [0.0, 3.0, 0.0]])
    place(sim, x, v)
    find_neighbours_at_positions(sim)
    assert sim._nbrs.offsets[1] > 1  # the floor is among the neighbours
    sim._density()  # the stage before it in the step: it keeps the pairs' weights for XSPH
    sim._xsph()
    f = 0.002 * float(W(((x[0] - x[1]) ** 2).sum()))
    np.testing.assert_allclose(sim.state.v, v + f * (v[::-1] - v), rtol=1e-12)


# --------------------------------------------------------------------------- vorticity, eqs. 2.37-2.38
def rotation(pts, Omega, translation=(0.0, 0.0, 0.0)):
    return np.cross(Omega, pts) + np.asarray(translation)


@pytest.mark.parametrize("Omega", [(0.0, 0.0, 3.0), (1.0, -2.0, 0.5)])
def test_vorticity_of_a_rigid_rotation_is_twice_its_angular_velocity(Omega):
    """eq. 2.37, omega_i = sum_j v_ij x grad_{p_j} W, on a symmetric lattice in rigid rotation
    (plus a translation, which must not matter).  The continuum answer is curl v = 2 Omega;
    the thesis's sum lacks SPH's volume m/rho, so it is 2 Omega times the lattice's gradient
    normalisation K = (1/3) sum_j (x_j - x_i) . grad_i W (K = 1 / V for an exact gradient):
    K omega / K is exactly 2 Omega, and omega m/rho0 is 2 Omega within the lattice's 10%."""
    Omega = np.array(Omega)
    pts = lattice(7, A)
    n = len(pts)
    c = centre_index(pts)
    v = rotation(pts, Omega, (0.5, 2.0, -1.0))
    nb = neighbours(pts, n)
    omega = vorticity(pts, v, n, nb)
    d = np.delete(pts, c, 0) - pts[c]
    K = (d * grad_W(-d)).sum() / 3.0  # grad_i W(x_i - x_j), x_i - x_j = -d
    assert K > 0
    np.testing.assert_allclose(omega[c] / K, 2 * Omega, rtol=1e-10)
    np.testing.assert_allclose(omega[c] * M / RHO0, 2 * Omega, rtol=0.1)


def confinement_case():
    """A lattice in rigid rotation about z, and a vorticity field along +z that is strongest
    on the axis (a vortex core)."""
    pts = lattice(7, A)
    n = len(pts)
    v = rotation(pts, [0.0, 0.0, 2.0])
    rxy = np.hypot(pts[:, 0], pts[:, 1])
    omega = np.zeros((n, 3))
    omega[:, 2] = 100.0 * np.exp(-(rxy / 0.2) ** 2)
    return pts, v, omega, neighbours(pts, n)


def test_confinement_pushes_along_N_cross_omega_and_spins_the_vortex_up():
    """eq. 2.38: N = grad|omega| / |grad|omega||, F = eps_vort N x omega, applied as an
    acceleration.  On the x axis of a mirror-symmetric lattice N = -x exactly, so the kick is
    dt eps |omega_i| along +y: the direction the rotation already turns (it spins up)."""
    pts, v, omega, nb = confinement_case()
    n = len(pts)
    eps, dt = 0.02, 0.001
    out = v.copy()
    confinement(pts, out, n, nb, omega, eps, dt)
    dv = out - v
    on_axis = [i for i in range(n) if pts[i, 0] > 0.05 and abs(pts[i, 1]) < 1e-12 and abs(pts[i, 2]) < 1e-12]
    assert len(on_axis) == 3
    for i in on_axis:
        np.testing.assert_allclose(dv[i], [0.0, dt * eps * omega[i, 2], 0.0], rtol=1e-10, atol=1e-15)
    # every particle off the axis is pushed along the rotation: angular momentum grows
    tangential = np.cross([0.0, 0.0, 1.0], pts)
    off = np.hypot(pts[:, 0], pts[:, 1]) > 1e-9
    assert ((dv * tangential).sum(1)[off] > 0).all()
    assert np.abs(dv[~off]).max() < 1e-12  # on the axis N is undefined: no kick


def test_vorticity_stage_spins_a_rotating_blob_up():
    """The solver's vorticity stage (eq. 2.37 then 2.38) on a rotating ball of particles:
    |omega| is largest inside (more neighbours), so confinement adds angular momentum about
    the rotation axis, and the kick is proportional to eps_vort * dt."""
    pts = lattice(5, A, centre=(0.0, 1.0, 0.0))
    v = rotation(pts - [0.0, 1.0, 0.0], [0.0, 3.0, 0.0])
    kicks = []
    for eps in (0.01, 0.02):
        sim = tiny_sim(vorticity=eps)
        place(sim, pts, v)
        find_neighbours_at_positions(sim)
        sim._density()  # the stage before it in the step: it keeps the pairs' weights
        sim._vorticity()
        kicks.append(sim.state.v - v)
    L = np.cross(pts - [0.0, 1.0, 0.0], kicks[0])[:, 1].sum()
    assert L > 0
    np.testing.assert_allclose(kicks[1], 2 * kicks[0], rtol=1e-9, atol=1e-15)
    assert np.abs(kicks[0]).max() > 1e-6


# --------------------------------------------------------------------------- emission, eqs. 2.1, 2.47-2.48
def test_emitter_profile_disc_and_temperature():
    """Uniform in the disc of radius R on the floor, at T0, v_y = v0 (1 - 0.5 (r/R)^2): the
    centre at v0, the rim at v0/2; nothing sideways."""
    sim = tiny_sim(emission_rate=400000.0, emitter_radius=0.4, emit_speed=6.0)
    for _ in range(25):
        sim._emission()
    s = sim.state
    assert s.n == 10000
    r = np.hypot(s.x[:, 0], s.x[:, 2])
    assert r.max() <= 0.4
    np.testing.assert_allclose(s.v[:, 1], 6.0 * (1.0 - 0.5 * (r / 0.4) ** 2), rtol=1e-12)
    assert not s.v[:, [0, 2]].any()
    assert (s.x[:, 1] == sim.params["emit_height"]).all() and (s.T == 1000.0).all()
    # uniform in area: half the particles within R / sqrt(2), a quarter within R / 2
    assert np.mean(r < 0.4 / math.sqrt(2)) == pytest.approx(0.5, abs=0.02)
    assert np.mean(r < 0.2) == pytest.approx(0.25, abs=0.02)
    assert abs(s.x[:, 0].mean()) < 0.01 and abs(s.x[:, 2].mean()) < 0.01
    fast = s.v[r < 0.04, 1]
    slow = s.v[r > 0.38, 1]
    assert fast.min() > 5.9 and slow.max() < 3.3 and slow.min() >= 3.0


@pytest.mark.parametrize("rate,dt", [(2500.0, 0.001), (30000.0, 0.001), (30000.0, 0.0005), (700.0, 0.004)])
def test_emission_rate_is_per_second_with_carry(rate, dt):
    sim = tiny_sim(emission_rate=rate, dt=dt)
    counts = []
    for _ in range(40):
        before = sim.state.n
        sim._emission()
        counts.append(sim.state.n - before)
    per_step = rate * dt
    assert set(counts) <= {math.floor(per_step), math.ceil(per_step)}
    assert abs(sum(counts) - rate * dt * 40) <= 1.0
    assert sim.stats.emitted == sum(counts)


# --------------------------------------------------------------------------- cooling and deletion
@pytest.mark.parametrize("dt", [0.001, 0.0005])
def test_cooling_is_a_rate_and_sets_the_lifetime(dt):
    """Delta_T as a rate (METHOD.md 9.7): T falls by cooling_rate dt per step, and a particle
    is deleted in the first step that takes it below T_min, so it lives
    ceil((T0 - T_min) / (cooling_rate dt)) steps: 42 at the thesis's dt (METHOD.md 9.1)."""
    sim = tiny_sim(dt=dt)
    rate = sim.params["cooling_rate"]
    place(sim, lattice(3, A, centre=(0.0, 3.0, 0.0)))  # uniform T: diffusion changes nothing
    lifetime = math.ceil((1000.0 - 650.0) / (rate * dt))
    if dt == 0.001:
        assert lifetime == 42
    for step in range(1, lifetime):
        sim.step()
        assert sim.state.n == 27, step
        np.testing.assert_allclose(sim.state.T, 1000.0 - step * rate * dt, rtol=1e-12)
    sim.step()
    assert sim.state.n == 0 and sim.stats.deleted_cooled == 27 and sim.stats.deleted_walls == 0


def test_heat_flows_from_hot_to_cold_at_the_rate_of_eq_2_39():
    """Two particles, one step of the solver's heat stage, backward Euler (eq. 2.42): heat is
    conserved and the temperature difference shrinks by 1 / (1 + 2 a), a of eq. 2.44 typed
    here: a = dt/(rho c) 4 k k/(2 k) m/rho lapW, both densities those of the pair."""
    sim = tiny_sim(**{"cg.rtol": 1e-14})
    x = np.array([[0.0, 2.0, 0.0], [0.12, 2.0, 0.0]])
    place(sim, x)
    sim.state.T[:] = [900.0, 500.0]
    find_neighbours_at_positions(sim)
    sim._density()
    sim._heat()
    rho = M * (float(W(0.0)) + float(W(0.12 ** 2)))
    k = sim.params["conductivity"]
    lap = 45.0 / (math.pi * H ** 6) * (H - 0.12)
    a = sim.dt / (rho * 1.0) * (4 * k * k / (2 * k)) * M / rho * lap
    T = sim.state.T
    assert T.sum() == pytest.approx(1400.0, rel=1e-13)
    assert T[0] - T[1] == pytest.approx(400.0 / (1 + 2 * a), rel=1e-9)
    assert 0.0 < a < 1.0 and T[0] - T[1] < 400.0 - 1.0


def test_explicit_heat_step_is_forward_euler_eq_2_40():
    """The prior work's scheme, T^{n+1} = T^n + dt f(T^n): for the same pair as above the
    difference shrinks by (1 - 2 a) instead of 1 / (1 + 2 a)."""
    sim = Simulation(load_preset("thesis").with_changes(plugins={"thermal": "explicit"},
                                                        overrides={"emission_rate": 0.0, "floor": False}),
                     warmup=False)
    x = np.array([[0.0, 2.0, 0.0], [0.12, 2.0, 0.0]])
    place(sim, x)
    sim.state.T[:] = [900.0, 500.0]
    find_neighbours_at_positions(sim)
    sim._density()
    sim._heat()
    rho = M * (float(W(0.0)) + float(W(0.12 ** 2)))
    k = sim.params["conductivity"]
    a = sim.dt / rho * (4 * k * k / (2 * k)) * M / rho * 45.0 / (math.pi * H ** 6) * (H - 0.12)
    T = sim.state.T
    assert T.sum() == pytest.approx(1400.0, rel=1e-13)
    assert T[0] - T[1] == pytest.approx(400.0 * (1 - 2 * a), rel=1e-9)


def test_deletion_removes_only_cooled_and_escaped_particles():
    sim = tiny_sim(floor=False)
    half = sim.params["domain_size"] / 2
    x = [[0.0, 1.0, 0.0], [half + 0.01, 1.0, 0.0], [0.0, 1.0, -half - 0.01], [0.0, 2 * half + 0.01, 0.0],
         [1.0, 1.0, 1.0], [2.0, 1.0, 2.0], [-half - 0.01, 1.0, 0.0]]
    place(sim, x)
    sim.state.T[:] = [700.0, 700.0, 700.0, 700.0, 649.0, 650.0, 640.0]
    sim._deletion()
    assert sim.state.n == 2
    np.testing.assert_array_equal(sim.state.x, [[0.0, 1.0, 0.0], [2.0, 1.0, 2.0]])
    # a particle both cooled and outside counts once, as cooled
    assert sim.stats.deleted_cooled == 2 and sim.stats.deleted_walls == 3
