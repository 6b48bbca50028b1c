"""The kernels rewritten for speed against the kernels they replace (bit-identical, on a cloud
with floor boundary particles): the pair kernels of :mod:`flamecli.sph.pairs` against the direct
forms kept in tests/sph/pbf_before.py, the heat assembly against its per-pair form below; and
the speed benchmarks at tiny sizes so that the commands cannot rot.  Nothing here times
anything: speed is measured by ``flame bench``."""
import importlib.util
import math
from pathlib import Path

import numba as nb
import numpy as np
import pytest

from flamecli.sph import jit, pairs, pbf
from flamecli.sph.kernels import poly6, support_radius
from flamecli_plugins.neighbours.grid import GridNeighbours

M, RHO0 = 0.001, 1000.0
H = support_radius(M, RHO0, 30)
SPACING = (M / RHO0) ** (1 / 3)


def _previous_kernels():
    """tests/sph/pbf_before.py, the direct kernels the pair kernels replaced."""
    spec = importlib.util.spec_from_file_location("pbf_before", Path(__file__).with_name("pbf_before.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


before = _previous_kernels()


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
    """eqs. 2.33-2.36: the pair kernels equal the direct ones they replaced (pbf_before.py)."""
    pts, n, psi, _, nb = case
    scorr_w = poly6((0.2 * H) ** 2, H)
    direct = [np.empty(n), np.empty(n), np.empty(n), np.empty((n, 3))]
    kept = [np.empty(n), np.empty(n), np.empty(n), np.empty((n, 3))]
    w, gs = pairs.PairBuffers().take(len(nb.indices))
    for _ in range(3):  # positions move between iterations: the weights are kept within one
        rho, lam, c, dp = direct
        before.constraint_lambda(pts, n, nb.offsets, nb.indices, M, psi, H, RHO0, 1e-6, rho, lam, c)
        before.constraint_delta(pts, n, nb.offsets, nb.indices, M, psi, H, RHO0, lam, 0.001, scorr_k, scorr_w, dp)
        rho2, lam2, c2, dp2 = kept
        pairs.constraint_lambda_pairs(pts, n, nb.offsets, nb.indices, M, psi, H, RHO0, 1e-6, rho2, lam2, c2,
                                      scorr_k > 0, w, gs)
        pairs.constraint_delta_pairs(pts, n, nb.offsets, nb.indices, M, psi, RHO0, lam2, 0.001, scorr_k,
                                     scorr_w, w, gs, dp2)
        for a, b in zip(direct, kept):
            np.testing.assert_array_equal(a, b)
        assert 0 < np.abs(dp).max() < SPACING  # a real, stable correction
        pbf.apply_delta(pts, n, dp)



@pytest.mark.parametrize("extra", [0, 1, pairs.ROW_BLOCK + 3])
def test_constraint_lambda_in_row_blocks_with_empty_rows(extra):
    """eighth round: the lambda pass takes rows ROW_BLOCK at a time with row buffers sized by
    the block's longest row; particles far from the rest (rows of no neighbour, whole blocks
    of them) and a fluid count that is no multiple of the block give the direct kernel's bits."""
    pts, n, psi, _ = cloud(2)
    fluid, floor = pts[:n], pts[n:]
    far = 10.0 * H * (1.0 + np.arange(extra))[:, None] * np.array([[1.0, 1.0, 0.0]])
    pts = np.ascontiguousarray(np.vstack([fluid, far, floor]))
    n += extra
    nb = GridNeighbours().find(pts, H, n)
    assert extra == 0 or (np.diff(nb.offsets)[-extra:] == 0).all()
    for dispatch in (jit.PARALLEL, jit.SERIAL):
        rho, lam, c = np.empty(n), np.empty(n), np.empty(n)
        before.constraint_lambda(pts, n, nb.offsets, nb.indices, M, psi, H, RHO0, 1e-6, rho, lam, c)
        rho2, lam2, c2 = np.empty(n), np.empty(n), np.empty(n)
        w, gs = pairs.PairBuffers().take(len(nb.indices))
        pairs.constraint_lambda_pairs(pts, n, nb.offsets, nb.indices, M, psi, H, RHO0, 1e-6, rho2, lam2, c2,
                                      True, w, gs, dispatch=dispatch)
        for a, b in ((rho, rho2), (lam, lam2), (c, c2)):
            np.testing.assert_array_equal(a.view(np.int64), b.view(np.int64))

def test_velocity_stages_with_kept_weights_are_bit_identical(case):
    pts, n, psi, v0, nb = case
    x = pts[:n]
    args = (pts, n, nb.offsets, nb.indices, M, psi, H)
    rho, rho2 = np.empty(n), np.empty(n)
    pbf.density(*args, rho)
    w, gs = pairs.PairBuffers().take(len(nb.indices))
    pairs.density_pairs(*args, rho2, w, gs)
    np.testing.assert_array_equal(rho, rho2)

    v_direct, v_kept = np.empty_like(v0), np.empty_like(v0)
    before.xsph(x, v0, n, nb.offsets, nb.indices, H, 0.01, v_direct)
    pairs.xsph_pairs(v0, n, nb.offsets, nb.indices, w, 0.01, v_kept)
    np.testing.assert_array_equal(v_direct, v_kept)
    assert not np.array_equal(v_direct, v0)

    om, om2 = np.empty_like(v0), np.empty_like(v0)
    before.vorticity(x, v0, n, nb.offsets, nb.indices, H, om)
    pairs.vorticity_pairs(x, v0, n, nb.offsets, nb.indices, gs, om2)
    np.testing.assert_array_equal(om, om2)

    va, vb = v0.copy(), v0.copy()
    before.confinement(x, va, n, nb.offsets, nb.indices, H, om, 0.05, 0.01)
    pairs.confinement_pairs(x, vb, n, nb.offsets, nb.indices, gs, om2, 0.05, 0.01)
    np.testing.assert_array_equal(va, vb)
    assert not np.array_equal(va, v0)


def test_kept_weights_kernels_agree_serial_and_parallel(case):
    pts, n, psi, v0, nb = case
    out = []
    for dispatch in (jit.PARALLEL, jit.SERIAL):  # the parallel compilation, then the serial one
        rho = np.empty(n)
        w, gs = pairs.PairBuffers().take(len(nb.indices))
        pairs.density_pairs(pts, n, nb.offsets, nb.indices, M, psi, H, rho, w, gs, dispatch=dispatch)
        om = np.empty_like(v0)
        pairs.vorticity_pairs(pts[:n], v0, n, nb.offsets, nb.indices, gs, om, dispatch=dispatch)
        out.append((rho, w.copy(), gs.copy(), om))
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)


def test_pair_buffers_grow_and_reuse():
    buf = pairs.PairBuffers()
    w, gs = buf.take(10)
    assert w.shape == gs.shape == (10,) and not np.shares_memory(w, gs)
    w[:] = 1.0
    size = buf.nbytes
    w2, _ = buf.take(5)  # smaller: the same storage
    assert np.shares_memory(w, w2) and buf.nbytes == size
    buf.take(100)
    assert buf.nbytes >= 2 * 100 * 8


@nb.njit
def _heat_csr_before(x, rho, k, mass, c, h, dt, offsets, nbr_indices, n):
    """The heat assembly as it was before eq. 2.16's constant was hoisted out of its pair loop
    (eq. 2.16 written out per pair), serially: the reference the kernel must equal."""
    inv_rho = 1.0 / rho[:n]
    indptr = np.zeros(n + 1, dtype=np.int32)
    for p in range(n):
        count = 1
        for jj in range(offsets[p], offsets[p + 1]):
            count += nbr_indices[jj] < n
        indptr[p + 1] = indptr[p] + count
    indices = np.empty(indptr[n], dtype=np.int32)
    data = np.empty(indptr[n])
    coef = dt * mass / c
    for p in range(n):
        cols = [p]
        for jj in range(offsets[p], offsets[p + 1]):
            if nbr_indices[jj] < n:
                cols.append(nbr_indices[jj])
        cols.sort()
        diag = 0.0
        diag_at = 0
        for m in range(len(cols)):
            q = cols[m]
            at = indptr[p] + m
            indices[at] = q
            if q == p:
                diag_at = at
                continue
            dx = x[p, 0] - x[q, 0]
            dy = x[p, 1] - x[q, 1]
            dz = x[p, 2] - x[q, 2]
            r = math.sqrt(dx * dx + dy * dy + dz * dz)
            ksum = k[p] + k[q]
            a = 0.0
            if ksum != 0.0:
                hk = 4.0 * (k[p] * k[q]) / ksum
                lap = 45.0 / (math.pi * h ** 6) * (h - r) if r < h else 0.0  # eq. 2.16, per pair
                a = coef * hk * lap * (inv_rho[p] * inv_rho[q])
            data[at] = -a
            diag += a
        data[diag_at] = diag
    return data, indices, indptr


def test_heat_assembly_equals_the_per_pair_constant_form(case):
    from flamecli.sph.heat import assemble_csr

    pts, n, psi, _, nb = case
    rng = np.random.default_rng(5)
    x = pts[:n].copy()
    rho = RHO0 * rng.uniform(0.8, 1.2, n)
    k = rng.uniform(0.0, 0.5, n)
    k[::7] = 0.0  # pairs whose conductivities sum to zero
    args = (x, rho, k, M, 1000.0, H, 0.01, nb.offsets, nb.indices, n)
    want = _heat_csr_before(*args)
    assert np.count_nonzero(want[0]) > n  # real off-diagonal entries
    for dispatch in (jit.PARALLEL, jit.SERIAL):  # the parallel compilation, then the serial one
        for a, b in zip(assemble_csr(*args, dispatch=dispatch), want):
            np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------- the benchmarks, tiny
def _json(args):
    import json

    from click.testing import CliRunner

    from flamecli.cli.flame import main

    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_bench_speed_reports_memory_and_the_peer_or_why_not():
    out = _json(["bench", "speed", "--case", "dambreak", "--particles", "512", "--steps", "1", "--repeats", "1",
                 "--peer-python", "/nonexistent/python", "--json"])
    r = out["cases"]["dambreak"]
    assert r["particles"] == 512 and r["particle_steps_per_second"] > 0
    assert set(r["stage_seconds_per_step"]) == {"predict", "neighbours", "density_constraint", "velocity_update"}
    mem = r["memory"]
    assert mem["peak_bytes"] >= mem["baseline_bytes"] > 0
    assert mem["bytes_per_particle"] == pytest.approx((mem["peak_bytes"] - mem["baseline_bytes"]) / 512)
    assert "skipped" in r["taichi"] and r["ratio_to_taichi"] is None


def test_bench_scale_one_row_per_size():
    out = _json(["bench", "scale", "--case", "dambreak", "--size", "300", "--size", "1000", "--steps", "1", "--json"])
    rows = out["sizes"]
    assert [row["target"] for row in rows] == [300, 1000]
    assert [row["particles"] for row in rows] == [343, 1000]  # the nearest cube
    for row in rows:
        assert row["ns_per_particle_step"] == pytest.approx(1e9 / row["particle_steps_per_second"])
        assert row["peak_bytes"] > 0 and row["bytes_per_particle"] is not None


def test_bench_scale_runs_the_flame_and_refuses_bad_sizes():
    out = _json(["bench", "scale", "--size", "2000", "--steps", "1", "--preroll", "5", "--json"])
    (row,) = out["sizes"]
    assert out["case"] == "large" and row["particles"] > 0 and "heat" in row["stage_seconds_per_step"]
    from click.testing import CliRunner

    from flamecli.cli.flame import main

    res = CliRunner().invoke(main, ["bench", "scale", "--size", "3"])
    assert res.exit_code == 2 and "--size 3" in res.output


def test_default_render_realtime_factor_is_wall_over_simulated_seconds():
    from flamecli.cli.bench import bench_default_render

    d = bench_default_render(options=("--duration", "0.05", "--size", "16x16", "--preroll", "0.02",
                                      "--renderer", "raymarch"))
    assert d["simulated_seconds"] == pytest.approx(d["preroll_seconds"] + d["duration_seconds"])
    assert d["duration_seconds"] == pytest.approx(d["frames"] / 30.0) and d["preroll_seconds"] > 0  # default fps
    assert d["realtime_factor"] == pytest.approx(d["wall_seconds"] / d["simulated_seconds"])
    assert d["compile_seconds"] == 0.0  # the warm-up compiled everything
    assert d["renderer"] == "raymarch" and d["size"] == [16, 16]
