"""The kernels rewritten for speed against the direct kernels they replace (bit-identical, on
a cloud with floor boundary particles), and the speed benchmarks at tiny sizes so that the
commands cannot rot.  Nothing here times anything: speed is measured by ``flame bench``."""
import numpy as np
import pytest

from flamecli import jit, pbf
from flamecli.kernels import poly6, support_radius
from flamecli_plugins.neighbours_grid import GridNeighbours

M, RHO0 = 0.001, 1000.0
H = support_radius(M, RHO0, 30)
SPACING = (M / RHO0) ** (1 / 3)


def cloud(seed=0, side=9):
    """A jittered, slightly compressed lattice above one layer of floor boundary particles
    (indices >= n), with random velocities."""
    rng = np.random.default_rng(seed)
    t = np.arange(side) * 0.9 * SPACING
    fluid = np.stack(np.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3)
    fluid += rng.uniform(-0.2, 0.2, fluid.shape) * SPACING
    fluid[:, 1] = np.abs(fluid[:, 1])
    b = np.arange(-2, side + 2) * SPACING
    bx, bz = np.meshgrid(b, b, indexing="ij")
    floor = np.stack([bx.ravel(), np.full(bx.size, -0.5 * SPACING), bz.ravel()], 1)
    pts = np.ascontiguousarray(np.vstack([fluid, floor]))
    psi = RHO0 * pbf.boundary_volumes(floor, H)
    v = rng.normal(0.0, 0.3, fluid.shape)
    return pts, len(fluid), psi, v


@pytest.fixture(params=[0, 1])
def case(request):
    pts, n, psi, v = cloud(request.param)
    nb = GridNeighbours().find(pts, H, n)
    assert (nb.indices >= n).any(), "the cloud must touch its floor"
    return pts, n, psi, v, nb


@pytest.mark.parametrize("scorr_k", [0.0, 0.001])
def test_constraint_with_kept_weights_is_bit_identical(case, scorr_k):
    pts, n, psi, _, nb = case
    scorr_w = poly6((0.2 * H) ** 2, H)
    direct = [np.empty(n), np.empty(n), np.empty(n), np.empty((n, 3))]
    kept = [np.empty(n), np.empty(n), np.empty(n), np.empty((n, 3))]
    w, gs = pbf.PairBuffers().take(len(nb.indices))
    for _ in range(3):  # positions move between iterations: the weights are kept within one
        rho, lam, c, dp = direct
        pbf.constraint_lambda(pts, n, nb.offsets, nb.indices, M, psi, H, RHO0, 1e-6, rho, lam, c)
        pbf.constraint_delta(pts, n, nb.offsets, nb.indices, M, psi, H, RHO0, lam, 0.001, scorr_k, scorr_w, dp)
        rho2, lam2, c2, dp2 = kept
        pbf.constraint_lambda_pairs(pts, n, nb.offsets, nb.indices, M, psi, H, RHO0, 1e-6, rho2, lam2, c2,
                                    scorr_k > 0, w, gs)
        pbf.constraint_delta_pairs(pts, n, nb.offsets, nb.indices, M, psi, RHO0, lam2, 0.001, scorr_k,
                                   scorr_w, w, gs, dp2)
        for a, b in zip(direct, kept):
            np.testing.assert_array_equal(a, b)
        assert 0 < np.abs(dp).max() < SPACING  # a real, stable correction
        pbf.apply_delta(pts, n, dp)


def test_velocity_stages_with_kept_weights_are_bit_identical(case):
    pts, n, psi, v0, nb = case
    x = pts[:n]
    args = (pts, n, nb.offsets, nb.indices, M, psi, H)
    rho, rho2 = np.empty(n), np.empty(n)
    pbf.density(*args, rho)
    w, gs = pbf.PairBuffers().take(len(nb.indices))
    pbf.density_pairs(*args, rho2, w, gs)
    np.testing.assert_array_equal(rho, rho2)

    v_direct, v_kept = np.empty_like(v0), np.empty_like(v0)
    pbf.xsph(x, v0, n, nb.offsets, nb.indices, H, 0.01, v_direct)
    pbf.xsph_pairs(v0, n, nb.offsets, nb.indices, w, 0.01, v_kept)
    np.testing.assert_array_equal(v_direct, v_kept)
    assert not np.array_equal(v_direct, v0)

    om, om2 = np.empty_like(v0), np.empty_like(v0)
    pbf.vorticity(x, v0, n, nb.offsets, nb.indices, H, om)
    pbf.vorticity_pairs(x, v0, n, nb.offsets, nb.indices, gs, om2)
    np.testing.assert_array_equal(om, om2)

    va, vb = v0.copy(), v0.copy()
    pbf.confinement(x, va, n, nb.offsets, nb.indices, H, om, 0.05, 0.01)
    pbf.confinement_pairs(x, vb, n, nb.offsets, nb.indices, gs, om2, 0.05, 0.01)
    np.testing.assert_array_equal(va, vb)
    assert not np.array_equal(va, v0)


def test_kept_weights_kernels_agree_serial_and_parallel(case, monkeypatch):
    pts, n, psi, v0, nb = case
    out = []
    for threshold in (0, 10 ** 12):  # the parallel compilation, then the serial one
        monkeypatch.setattr(jit, "PARALLEL_MIN", threshold)
        rho = np.empty(n)
        w, gs = pbf.PairBuffers().take(len(nb.indices))
        pbf.density_pairs(pts, n, nb.offsets, nb.indices, M, psi, H, rho, w, gs)
        om = np.empty_like(v0)
        pbf.vorticity_pairs(pts[:n], v0, n, nb.offsets, nb.indices, gs, om)
        out.append((rho, w.copy(), gs.copy(), om))
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)


def test_pair_buffers_grow_and_reuse():
    buf = pbf.PairBuffers()
    w, gs = buf.take(10)
    assert w.shape == gs.shape == (10,) and not np.shares_memory(w, gs)
    w[:] = 1.0
    size = buf.nbytes
    w2, _ = buf.take(5)  # smaller: the same storage
    assert np.shares_memory(w, w2) and buf.nbytes == size
    buf.take(100)
    assert buf.nbytes >= 2 * 100 * 8
