"""Position Based Fluids (eqs. 2.33-2.36): the constraint iterations on a compressed block,
and the thesis-literal relaxation factor against the mass-consistent one (METHOD.md 9.2).
The iterations are the solver's (``Simulation._density_constraint``): the pair kernels of
:mod:`flamecli.sph.pairs`, the lambda pass keeping each pair's weights for the delta pass."""
import numpy as np
import pytest

from flamecli.sph import pairs, pbf
from flamecli.sph.kernels import poly6, support_radius
from flamecli_plugins.neighbours.brute import BruteNeighbours

M, RHO0 = 0.001, 1.0
H = support_radius(M, RHO0, 30)


def block(compression=0.85, side=8):
    s = 0.1 * compression
    t = np.arange(side) * s
    g = np.stack(np.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3)
    return g + np.array([0.0, 1.0, 0.0])


def iterate(pts, relaxation, iterations):
    n = len(pts)
    pts = pts.copy()
    nbrs = BruteNeighbours().find(pts, H, n)
    rho, lam, c, dp = np.empty(n), np.empty(n), np.empty(n), np.empty((n, 3))
    w, gs = pairs.PairBuffers().take(len(nbrs.indices))
    errors, deltas = [], []
    for _ in range(iterations):
        pairs.constraint_lambda_pairs(pts, n, nbrs.offsets, nbrs.indices, M, np.zeros(0), H, RHO0, 1e-6, rho, lam,
                                      c, False, w, gs)
        errors.append(np.abs(c).mean())
        pairs.constraint_delta_pairs(pts, n, nbrs.offsets, nbrs.indices, M, np.zeros(0), RHO0, lam, relaxation,
                                     0.0, poly6((0.2 * H) ** 2, H), w, gs, dp)
        deltas.append(dp.copy())
        pbf.apply_delta(pts, n, dp)
    return np.array(errors), deltas, pts


@pytest.mark.parametrize("relaxation", [0.001, 0.3, 0.5])
@pytest.mark.parametrize("compression,side", [(0.85, 8), (0.9, 12)])
def test_iterations_reduce_density_error_monotonically(relaxation, compression, side):
    errors, _, _ = iterate(block(compression, side), relaxation, 10)
    assert errors[0] > 0.2  # the block really is compressed
    assert np.all(np.diff(errors) < 0), errors


def test_mass_consistent_factor_holds_density_near_rest():
    # relaxation 1 (mass-consistent PBF) removes most of the compression in one Jacobi
    # iteration; Jacobi then overshoots at the free surface (each pair is corrected from
    # both sides), so monotone decrease is only guaranteed for relaxation <= 0.5 (above)
    errors, _, _ = iterate(block(), 1.0, 4)
    assert errors[1] < 0.4 * errors[0]
    assert errors.max() == errors[0]


# The thesis-literal factor against eqs. 2.33-2.36 as printed, typed independently of the
# code: tests/physics/test_equations.py::test_pbf_thesis_literal_equations_as_printed.


def test_thesis_literal_factor_leaves_density_nearly_unchanged():
    # METHOD.md 9.2: the literal reading makes every correction 1,000 times smaller, PBF is nearly off
    errors, _, _ = iterate(block(), M, 5)
    assert errors[-1] < errors[0]  # still the right direction
    assert (errors[0] - errors[-1]) / errors[0] < 0.01


def test_corrections_repel_compressed_particles():
    pts = block(0.6, side=4)
    _, deltas, out = iterate(pts, 1.0, 1)
    centre = pts.mean(axis=0)
    # each particle moves away from the block's centre
    outward = np.einsum("ij,ij->i", deltas[0], pts - centre)
    assert (outward >= -1e-15).all() and (outward > 0).mean() > 0.9


def test_boundary_volume_of_a_regular_layer():
    s = 0.1
    t = np.arange(-10, 11) * s
    gx, gz = np.meshgrid(t, t, indexing="ij")
    layer = np.stack([gx.ravel(), np.zeros(gx.size), gz.ravel()], 1)
    vol = pbf.boundary_volumes(layer, H)
    centre = vol[len(vol) // 2]
    # eq. 2.17: V_b = 1 / sum_b' W; hand sum for the centre particle
    d2 = ((layer - layer[len(layer) // 2]) ** 2).sum(1)
    assert centre == pytest.approx(1.0 / sum(poly6(r2, H) for r2 in d2 if r2 < H * H))
    assert vol.max() > centre  # edge particles have fewer neighbours, so more volume


def test_the_trust_region_shortens_only_the_corrections_longer_than_it():
    rng = np.random.default_rng(0)
    dp = rng.normal(size=(200, 3)) * rng.uniform(0.0, 2.0, (200, 1))
    before = dp.copy()
    cap = 0.8
    pbf.limit_delta(dp, 150, cap)  # the first n rows only
    long_ = np.linalg.norm(before[:150], axis=1) > cap
    assert 10 < long_.sum() < 140
    np.testing.assert_array_equal(dp[:150][~long_], before[:150][~long_])  # untouched, bit for bit
    np.testing.assert_allclose(np.linalg.norm(dp[:150][long_], axis=1), cap, rtol=1e-12)
    unit = lambda a: a / np.linalg.norm(a, axis=1, keepdims=True)  # noqa: E731
    np.testing.assert_allclose(unit(dp[:150][long_]), unit(before[:150][long_]), rtol=1e-12)
    np.testing.assert_array_equal(dp[150:], before[150:])


def test_eq_2_35_diverges_for_a_pair_at_the_edge_of_its_support_and_the_region_bounds_it():
    # two particles nearly h apart: the constraint's gradient (h - r)^2 nearly vanishes, so
    # lambda = -C / (|grad C|^2 + eps) is huge and the correction (lambda grad C) far longer
    # than h at the thesis's relaxation; the solver's trust region (decision 19) bounds it
    def correction(r):
        pts = np.array([[0.0, 1.0, 0.0], [r, 1.0, 0.0]])
        n = 2
        nbrs = BruteNeighbours().find(pts, H, n)
        rho, lam, c, dp = np.empty(n), np.empty(n), np.empty(n), np.empty((n, 3))
        w, gs = pairs.PairBuffers().take(len(nbrs.indices))
        pairs.constraint_lambda_pairs(pts, n, nbrs.offsets, nbrs.indices, M, np.zeros(0), H, RHO0, 1e-6, rho, lam,
                                      c, False, w, gs)
        pairs.constraint_delta_pairs(pts, n, nbrs.offsets, nbrs.indices, M, np.zeros(0), RHO0, lam, 0.001, 0.0,
                                     1.0, w, gs, dp)
        return dp

    steps = {r: np.linalg.norm(correction(r * H)[0]) for r in (0.5, 0.9, 0.98, 0.99, 0.995, 0.999)}
    assert steps[0.5] < 0.01 * H, steps
    dp = correction(max(steps, key=steps.get) * H)
    n = 2
    assert np.linalg.norm(dp, axis=1).min() > H, "the step diverges"
    assert dp[0, 0] > 0 > dp[1, 0], "towards each other: the unclamped constraint attracts"
    pbf.limit_delta(dp, n, 0.1 * H)
    np.testing.assert_allclose(np.linalg.norm(dp, axis=1), 0.1 * H)
