"""Kernels rewritten for speed (issue 14) against the kernels they replace, bit for bit: the heat
assembly's uniform-conductivity path against its per-pair path, the state's compiled
permutation (the reorder stage) and compaction (the deletion stage) against NumPy's fancy
indexing, and the grid search, the pair
kernels and the heat assembly against their forms before the unsigned-index round
(tests/solver/grid_before.py, pairs_before.py, heat_before.py).  Nothing here times anything:
speed is measured by ``flame bench`` (docs/speed.md)."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from flamecli.sph import heat, jit, pairs, pbf
from flamecli.sph.kernels import poly6
from flamecli.sph.state import ParticleState
from flamecli.sph.kernels import support_radius
from flamecli_plugins.neighbours.grid import GridNeighbours

M, RHO0 = 0.001, 1000.0
H = support_radius(M, RHO0, 30)
SPACING = (M / RHO0) ** (1 / 3)
DISPATCHES = [jit.PARALLEL, jit.SERIAL]  # the parallel compilation, then the serial one


def bits(a):
    """The array's bits: ``assert_array_equal`` alone takes -0.0 for 0.0."""
    a = np.ascontiguousarray(a)
    return a.view(np.int64) if a.dtype == np.float64 else a


def cloud(seed=0, side=9):
    """A jittered, slightly compressed lattice above one layer of floor points (indices >= n)."""
    rng = np.random.default_rng(seed)
    t = np.arange(side) * 0.9 * SPACING
    fluid = np.stack(np.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3)
    fluid += rng.uniform(-0.2, 0.2, fluid.shape) * SPACING
    fluid[:, 1] = np.abs(fluid[:, 1])
    b = np.arange(-2, side + 2) * SPACING
    bx, bz = np.meshgrid(b, b, indexing="ij")
    floor = np.stack([bx.ravel(), np.full(bx.size, -0.5 * SPACING), bz.ravel()], 1)
    return np.ascontiguousarray(np.vstack([fluid, floor])), len(fluid)


# --------------------------------------------------------------------------- heat assembly
# 0.1 (the scene's default) and 0.05 are values where 4 k^2 / (2 k) != 2 k in floating point:
# a "simplified" harmonic mean would fail here.
@pytest.mark.parametrize("k", [0.1, 0.05, 0.5, 1.0 / 3.0, 3.0, 0.0])
@pytest.mark.parametrize("dispatch", DISPATCHES)
def test_heat_assembly_uniform_k_equals_the_per_pair_path(k, dispatch):
    pts, n = cloud(3)
    nbrs = GridNeighbours().find(pts, H, n)
    assert (nbrs.indices >= n).any(), "the cloud must touch its floor (adiabatic: skipped)"
    rng = np.random.default_rng(4)
    x = pts[:n].copy()
    rho = RHO0 * rng.uniform(0.8, 1.2, n)
    k_arr = np.full(n, k)
    # the per-pair path (the kernel before this round), forced
    want = heat.assemble_csr(x, rho, k_arr, M, 1000.0, H, 0.01, nbrs.offsets, nbrs.indices, n, False,
                             dispatch=dispatch)
    if k > 0:
        assert np.count_nonzero(want[0]) > n  # real off-diagonal entries
    for given in (k, k_arr):  # a scalar and a uniform array both take the uniform path
        L = heat.assemble(x, rho, given, M, 1000.0, H, 0.01, nbrs, n, dispatch=dispatch).L
        got = heat.assemble_csr(x, rho, k_arr, M, 1000.0, H, 0.01, nbrs.offsets, nbrs.indices, n, True,
                                dispatch=dispatch)
        for a, b in zip(got, want):
            np.testing.assert_array_equal(bits(a), bits(b))
        for a, b in zip((L.data, L.indices, L.indptr), want):
            np.testing.assert_array_equal(bits(a), bits(b))


def test_heat_assembly_mixed_k_keeps_the_per_pair_path():
    """One particle of another conductivity: the uniform path would be wrong, and is not taken."""
    pts, n = cloud(5)
    nbrs = GridNeighbours().find(pts, H, n)
    x = pts[:n].copy()
    rho = np.full(n, RHO0)
    k = np.full(n, 0.1)
    k[n // 2] = 0.4
    want = heat.assemble_csr(x, rho, k, M, 1000.0, H, 0.01, nbrs.offsets, nbrs.indices, n, False)
    wrong = heat.assemble_csr(x, rho, k, M, 1000.0, H, 0.01, nbrs.offsets, nbrs.indices, n, True)
    assert not np.array_equal(wrong[0], want[0])
    L = heat.assemble(x, rho, k, M, 1000.0, H, 0.01, nbrs, n).L
    np.testing.assert_array_equal(bits(L.data), bits(want[0]))


# --------------------------------------------------------------------------- the reorder's gather
def _state(n, seed):
    rng = np.random.default_rng(seed)
    s = ParticleState(capacity=16)
    for count in (n // 3, n - n // 3):  # two appends, then spare rows beyond n
        s.append(rng.normal(size=(count, 3)), rng.normal(size=(count, 3)), rng.uniform(300, 1500, count), 0.1)
    s.reserve(2 * s.capacity)
    s.x_prev[:] = rng.normal(size=(n, 3))
    s.rho[:] = rng.uniform(0.5, 1.5, n)
    s.k[:] = rng.uniform(0.0, 1.0, n)
    s.T[::5] = -0.0  # a signed zero keeps its sign
    return s


@pytest.mark.parametrize("dispatch", DISPATCHES)
@pytest.mark.parametrize("n", [1, 7, 1000])
def test_permute_equals_numpy_fancy_indexing(n, dispatch):
    s = _state(n, n)
    order = np.random.default_rng(1).permutation(n)
    want = {name: arr.copy() for name, arr in s._arrays.items()}
    for arr in want.values():
        arr[:n] = arr[order]  # the permutation before this round
    view = s.x  # a view taken before: it sees the permuted particles
    s.permute(order, dispatch=dispatch)
    assert s.capacity > n
    for name, arr in s._arrays.items():
        np.testing.assert_array_equal(bits(arr), bits(want[name]), err_msg=name)  # spare rows untouched too
    assert np.shares_memory(view, s._arrays["x"]) and np.array_equal(view, want["x"][:n])
    with pytest.raises(ValueError):
        s.permute(order[:-1])


def _bounds_serial(points):
    """cells.bounds before the eighth round: one serial scan."""
    lo = points[0].copy()
    hi = points[0].copy()
    finite = True
    for k in range(points.shape[0]):
        for a in range(3):
            v = points[k, a]
            finite = finite and bool(np.isfinite(v))
            lo[a] = min(lo[a], v)
            hi[a] = max(hi[a], v)
    return lo, hi, finite


@pytest.mark.parametrize("dispatch", DISPATCHES)
def test_bounds_in_chunks_equal_the_serial_scan(dispatch):
    """eighth round: cells.bounds (the grid's and the reorder's corner) in chunks of
    BOUNDS_CHUNK points, each chunk's first extreme kept and the chunks combined in order:
    the serial scan's bits, signed zeros (0.0 and -0.0 tie) and non-finite points included."""
    from flamecli.sph import cells

    rng = np.random.default_rng(21)
    m = 3 * cells.BOUNDS_CHUNK + 17
    pts = rng.normal(size=(m, 3))
    cases = [pts, pts[:1], pts[: cells.BOUNDS_CHUNK]]
    zeros = np.zeros((m, 3))
    zeros[::3] = -0.0  # ties between 0.0 and -0.0, in every chunk
    zeros[cells.BOUNDS_CHUNK + 5] = -0.0
    cases += [zeros, -zeros[::-1].copy()]
    for bad in (np.nan, np.inf):
        p = pts.copy()
        p[2 * cells.BOUNDS_CHUNK + 3, 1] = bad
        cases.append(p)
    for p in cases:
        lo, hi, finite = cells.bounds(p, dispatch=dispatch)
        want = _bounds_serial(p)
        assert finite == want[2]
        if finite:
            np.testing.assert_array_equal(bits(lo), bits(want[0]))
            np.testing.assert_array_equal(bits(hi), bits(want[1]))


@pytest.mark.parametrize("dispatch", DISPATCHES)
def test_generic_width_row_kernels_equal_numpy(dispatch):
    """eighth round: permute and compact take a kernel per width (3 and 1, every field
    today); the generic kernels stay for other widths and still equal NumPy's indexing."""
    from flamecli.sph.state import compact_rows, gather_rows

    rng = np.random.default_rng(22)
    rows = rng.normal(size=(40, 2))
    order = rng.permutation(30)
    want = rows.copy()
    want[:30] = rows[order]
    gather_rows(order, rows, np.empty((30, 2)), dispatch=dispatch)
    np.testing.assert_array_equal(bits(rows), bits(want))
    idx = np.flatnonzero(rng.random(40) < 0.7)
    want = rows.copy()
    want[: len(idx)] = rows[idx]
    compact_rows(idx, rows)
    np.testing.assert_array_equal(bits(rows), bits(want))


def test_all_finite():
    """eighth round: pbf.all_finite without its early exit (vectorised)."""
    a = np.random.default_rng(23).normal(size=(1001, 3))
    assert pbf.all_finite(a) and pbf.all_finite(a[:0]) and pbf.all_finite(np.zeros(0))
    for bad in (np.nan, np.inf, -np.inf):
        for at in ((0, 0), (500, 1), (1000, 2)):
            b = a.copy()
            b[at] = bad
            assert not pbf.all_finite(b)
            assert not pbf.all_finite(b[:, at[1]].copy())
    assert pbf.all_finite(a[::2])  # a strided view


def test_permute_skip_leaves_those_fields():
    s = _state(50, 50)
    order = np.random.default_rng(2).permutation(50)
    before = {name: arr.copy() for name, arr in s._arrays.items()}
    s.permute(order, skip=tuple(name for name in s._arrays if name not in ("v", "T")))
    for name, arr in s._arrays.items():
        want = before[name].copy()
        if name in ("v", "T"):
            want[:50] = want[order]
        np.testing.assert_array_equal(bits(arr), bits(want), err_msg=name)
    with pytest.raises(ValueError, match="unknown fields"):
        s.permute(order, skip=("velocity",))


def test_reorder_stage_equals_gathering_every_array():
    """eighth round: the reorder stage permutes x, v, T, rho and k and predicts x_prev and the
    predicted positions again from them; before, it gathered all seven arrays (x_prev and the
    predicted positions included).  The same bits, at a step where particles were emitted and
    deleted (so the order is not already the cell order)."""
    from flamecli.config.presets import load_preset
    from flamecli.solver import Simulation
    from flamecli.sph import cells

    sim = Simulation(load_preset("thesis").with_changes(seed=4), threads=1, dispatch=jit.SERIAL)
    sim.run(30)
    for name, stage in sim._pipeline:
        if name == "reorder":
            break
        stage()
    s, n = sim.state, sim.state.n
    pts = sim._cur_pts
    order = cells.cell_order(pts, sim.h, n)
    assert not np.array_equal(order, np.arange(n))
    want = {name: getattr(s, name)[order].copy() for name in ("x", "v", "x_prev", "T", "rho", "k")}
    want_pts = pts.copy()
    want_pts[:n] = pts[order]
    sim._reorder()
    for name, arr in want.items():
        np.testing.assert_array_equal(bits(getattr(s, name)), bits(arr), err_msg=name)
    np.testing.assert_array_equal(bits(sim._cur_pts), bits(want_pts))


@pytest.mark.parametrize("pattern", ["none", "first", "last", "every third", "all", "random"])
def test_compact_equals_numpy_fancy_indexing(pattern):
    n = 1000
    s = _state(n, 2)
    keep = np.ones(n, dtype=bool)
    if pattern == "first":
        keep[0] = False
    elif pattern == "last":
        keep[-1] = False
    elif pattern == "every third":
        keep[::3] = False
    elif pattern == "all":
        keep[:] = False
    elif pattern == "random":
        keep = np.random.default_rng(3).random(n) < 0.9
    want = {name: arr.copy() for name, arr in s._arrays.items()}
    idx = np.flatnonzero(keep)
    for arr in want.values():
        arr[: len(idx)] = arr[idx]  # the compaction before this round
    view = s.x
    assert s.compact(keep) == n - len(idx) and s.n == len(idx)
    for name, arr in s._arrays.items():
        np.testing.assert_array_equal(bits(arr), bits(want[name]), err_msg=name)  # rows past n untouched too
    assert np.shares_memory(view, s._arrays["x"])


# --------------------------------------------------------------------------- the grid search's rows
def _before(name):
    """tests/solver/NAME.py: a kernel module as it was before a speed round."""
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


grid_before = _before("grid_before")
pairs_before = _before("pairs_before")
heat_before = _before("heat_before")
cg_before = _before("cg_before")


def _in_cell_order(pts, n):
    """The fluid points stored in the grid's cell order (as the solver's reorder stores them),
    the floor after them: every stencil's query points ascend (the search's sorted-row paths)."""
    order = GridNeighbours().cell_order(pts, H, n)
    return np.ascontiguousarray(np.vstack([pts[:n][order], pts[n:]]))


def _grid_clouds():
    pts, n = cloud(7)
    yield "lattice order (the rank sort), floor", pts, n
    yield "cell order, floor (the floor ranked among itself)", _in_cell_order(pts, n), n
    yield "cell order, no floor (rows sorted as they stand)", _in_cell_order(pts[:n], n), n
    yield "cell order, queries only part of the fluid", _in_cell_order(pts, n)[: n + 40], n - 60
    dense, m = cloud(8, side=8)
    dense[:m] *= 0.35  # compressed: rows of several hundred, past the rank sort (the quicksort)
    yield "compressed, lattice order", dense, m
    yield "compressed, cell order", _in_cell_order(dense, m), m
    far = pts.copy()
    far[: n // 2] += 1e4  # two clusters far apart: a sparse box (no dense cell table)
    yield "sparse box", far, n


@pytest.mark.parametrize("share", [0.0, 0.25, 1.0])  # 0: most blocks overflow (pass 2 recomputes)
@pytest.mark.parametrize("dispatch", DISPATCHES)
def test_grid_rows_equal_the_previous_kernels(share, dispatch):
    seen_long = False
    for label, pts, n in _grid_clouds():
        want = grid_before.find(pts, H, n, share)
        search = GridNeighbours()
        search.dispatch = dispatch
        search._share = share
        got = search.find(pts, H, n)
        np.testing.assert_array_equal(got.offsets, want[0], err_msg=label)
        np.testing.assert_array_equal(got.indices, want[1], err_msg=label)
        seen_long |= int(np.diff(want[0]).max()) > 256
    assert seen_long, "a row must be long enough for the quicksort path"


@pytest.mark.parametrize("dispatch", DISPATCHES)
def test_grid_stencil_pruning_keeps_pairs_at_the_radius(dispatch):
    """eighth round: a cell's stencil drops the points farther than the radius (with a
    margin) from the box of its queries.  Pairs at the radius's last few ulps, on every axis
    and diagonally across cells, must come out as the brute-force contract says."""
    from flamecli_plugins.neighbours.brute import BruteNeighbours

    rng = np.random.default_rng(31)
    base = rng.uniform(0.0, 6 * H, (300, 3))
    partners = []
    for p in base[:100]:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        for f in (1.0 - 4e-16, 1.0, 1.0 + 4e-16, 1.0 - 1e-9, 1.0 + 1e-9):
            partners.append(p + f * H * d)
    for p in base[100:120]:
        for axis in range(3):
            for f in (np.nextafter(1.0, 0.0), 1.0):
                q = p.copy()
                q[axis] += f * H
                partners.append(q)
    pts = np.ascontiguousarray(np.vstack([base, partners]))
    n = len(pts) - 50  # the last 50 are not queries
    search = GridNeighbours()
    search.dispatch = dispatch
    got = search.find(pts, H, n)
    want = BruteNeighbours().find(pts, H, n)
    np.testing.assert_array_equal(got.offsets, want.offsets)
    np.testing.assert_array_equal(got.indices, want.indices)


# --------------------------------------------------------------------------- the pair kernels
def _pair_runs(mod, pts, n, psi, vel, nbrs, keep_w, scorr_k, dispatch):
    """Every pair kernel of ``mod`` (today's sph/pairs.py or pairs_before.py) as the solver's
    stages chain them: three constraint iterations, then density, XSPH, vorticity, confinement."""
    pts = pts.copy()
    off, ind = nbrs.offsets, nbrs.indices
    w, gs = np.zeros(len(ind)), np.zeros(len(ind))
    rho, lam, c, dp = np.empty(n), np.empty(n), np.empty(n), np.empty((n, 3))
    out = []
    for _ in range(3):
        mod.constraint_lambda_pairs(pts, n, off, ind, M, psi, H, RHO0, 1e-6, rho, lam, c, keep_w, w, gs,
                                    dispatch=dispatch)
        mod.constraint_delta_pairs(pts, n, off, ind, M, psi, RHO0, lam, 0.001, scorr_k,
                                   poly6((0.2 * H) ** 2, H), w, gs, dp, dispatch=dispatch)
        out += [rho.copy(), lam.copy(), c.copy(), gs.copy(), dp.copy()]
        pbf.apply_delta(pts, n, dp)
    mod.density_pairs(pts, n, off, ind, M, psi, H, rho, w, gs, dispatch=dispatch)
    v_new = np.empty_like(vel)
    mod.xsph_pairs(vel, n, off, ind, w, 0.01, v_new, dispatch=dispatch)
    omega = np.empty_like(vel)
    mod.vorticity_pairs(pts[:n], v_new, n, off, ind, gs, omega, dispatch=dispatch)
    mod.confinement_pairs(pts[:n], v_new, n, off, ind, gs, omega, 0.05, 0.01, dispatch=dispatch)
    return out + [rho, w, gs, omega, v_new]


@pytest.mark.parametrize("order", ["lattice", "cell", "moved"])
@pytest.mark.parametrize("scorr_k", [0.0, 0.001])
@pytest.mark.parametrize("dispatch", DISPATCHES)
def test_pair_kernels_equal_the_previous_kernels(order, scorr_k, dispatch):
    """Since the unsigned-index round (6e89a37) and the three-pass lambda and density kernels
    after it.  "moved": a few coincident points (r = 0, where the spiky gradient is 0) and
    listed pairs pushed beyond h before the kernels run (both weights 0)."""
    pts, n = cloud(9)
    if order == "cell":
        pts = _in_cell_order(pts, n)
    psi = RHO0 * pbf.boundary_volumes(pts[n:], H)
    vel = np.random.default_rng(10).normal(0.0, 0.3, (n, 3))
    if order == "moved":
        pts[1:6] = pts[0]  # coincident points
    nbrs = GridNeighbours().find(pts, H, n)
    assert (nbrs.indices >= n).any(), "the cloud must touch its floor"
    if order == "moved":
        pts = pts.copy()
        pts[n // 2 : n // 2 + 40] += 0.6 * H  # listed pairs now beyond h
    want = _pair_runs(pairs_before, pts, n, psi, vel, nbrs, scorr_k > 0, scorr_k, dispatch)
    got = _pair_runs(pairs, pts, n, psi, vel, nbrs, scorr_k > 0, scorr_k, dispatch)
    for k, (a, b) in enumerate(zip(got, want)):
        np.testing.assert_array_equal(bits(a), bits(b), err_msg=f"output {k}")
    assert np.abs(want[-1] - vel).max() > 0 and np.abs(want[-2]).max() > 0  # real XSPH, confinement, vorticity


# --------------------------------------------------------------------------- the heat assembly
def _shuffled_rows(nbrs, seed):
    """The same neighbour sets with every row in a random order (the assembly's insertion path)."""
    rng = np.random.default_rng(seed)
    indices = nbrs.indices.copy()
    for i in range(len(nbrs.offsets) - 1):
        a, b = nbrs.offsets[i], nbrs.offsets[i + 1]
        indices[a:b] = rng.permutation(indices[a:b])
    return nbrs.offsets, indices


def _floor_first_rows(nbrs, n):
    """The same rows with their floor points (j >= n) moved to the front: the fluid entries
    still ascend, the row does not (the eighth round's two-run copy must not take it)."""
    indices = nbrs.indices.copy()
    for i in range(len(nbrs.offsets) - 1):
        row = indices[nbrs.offsets[i] : nbrs.offsets[i + 1]]
        row[:] = np.concatenate([row[row >= n], row[row < n]])
    return nbrs.offsets, indices


@pytest.mark.parametrize("rows", ["ascending", "shuffled", "floor_first"])
@pytest.mark.parametrize("dispatch", DISPATCHES)
def test_heat_assembly_equals_the_previous_kernel(rows, dispatch):
    """Since the unsigned-index round (8791a59) and the three passes a row after it.  "moved":
    coincident points and listed pairs pushed beyond h (a Laplacian of 0) after the search, as
    the heat stage's end-of-step positions are against the step's neighbour lists.  Since the
    eighth round an ascending row is copied in two runs around the diagonal; the others
    ("shuffled", "floor_first") take the merge."""
    pts, n = cloud(11)
    for order in ("lattice", "cell", "moved"):
        p = _in_cell_order(pts, n) if order != "lattice" else pts.copy()
        if order == "moved":
            p[1:6] = p[0]
        nbrs = GridNeighbours().find(p, H, n)
        if order == "moved":
            p[n // 2 : n // 2 + 40] += 0.6 * H
        offsets, indices = {"ascending": lambda: (nbrs.offsets, nbrs.indices),
                            "shuffled": lambda: _shuffled_rows(nbrs, 12),
                            "floor_first": lambda: _floor_first_rows(nbrs, n)}[rows]()
        if rows == "floor_first":
            assert not np.array_equal(indices, nbrs.indices)
        rng = np.random.default_rng(13)
        rho = RHO0 * rng.uniform(0.8, 1.2, n)
        k_mixed = rng.uniform(0.0, 0.5, n)
        k_mixed[::7] = 0.0  # pairs whose conductivities sum to zero
        # the distances the density stage keeps at these positions (eighth round: read in
        # place of gathering x_q where the row ascends)
        r_pairs = np.empty(len(indices))
        w, gs = np.empty(len(indices)), np.empty(len(indices))
        pairs.density_pairs(p, n, offsets, indices, M, np.ones(len(p) - n), H, np.empty(n), w, gs, r_pairs,
                            dispatch=dispatch)
        for k, uniform in ((np.full(n, 0.1), True), (np.full(n, 0.0), True), (k_mixed, False)):
            args = (p[:n].copy(), rho, k, M, 1000.0, H, 0.01, offsets, indices, n, uniform)
            want = heat_before.assemble_csr(*args, dispatch=dispatch)
            got = heat.assemble_csr(*args, dispatch=dispatch)
            kept = heat.assemble_csr(*args, r_pairs, dispatch=dispatch)
            for a, b, c in zip(got, want, kept):
                np.testing.assert_array_equal(bits(a), bits(b), err_msg=f"{order}, k uniform {uniform}")
                np.testing.assert_array_equal(bits(c), bits(b), err_msg=f"{order}, k uniform {uniform}, r kept")
    assert np.count_nonzero(want[0]) > n  # real off-diagonal entries


@pytest.mark.parametrize("dispatch", DISPATCHES)
def test_density_keeping_distances_changes_nothing_else(dispatch):
    """eighth round: density_pairs given r_out writes each pair's sqrt(r^2) (the heat
    assembly's distance) and the same rho, w and gs as without it."""
    pts, n = cloud(15)
    pts = _in_cell_order(pts, n)
    psi = RHO0 * pbf.boundary_volumes(pts[n:], H)
    nbrs = GridNeighbours().find(pts, H, n)
    m = len(nbrs.indices)
    plain = [np.empty(n), np.empty(m), np.empty(m)]
    kept = [np.empty(n), np.empty(m), np.empty(m)]
    r = np.empty(m)
    pairs.density_pairs(pts, n, nbrs.offsets, nbrs.indices, M, psi, H, *plain, dispatch=dispatch)
    pairs.density_pairs(pts, n, nbrs.offsets, nbrs.indices, M, psi, H, *kept, r, dispatch=dispatch)
    for a, b in zip(plain, kept):
        np.testing.assert_array_equal(bits(a), bits(b))
    i = np.repeat(np.arange(n), np.diff(nbrs.offsets))
    d = pts[i] - pts[nbrs.indices]
    np.testing.assert_array_equal(bits(r), bits(np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])))


def test_heat_stage_reads_the_density_stages_distances():
    """The solver's heat stage passes the distances its density stage kept this step; the
    operator equals the one assembled from the positions, bit for bit, after the step's
    XSPH and vorticity (which move no particle)."""
    from flamecli.config.presets import load_preset
    from flamecli.solver import Simulation

    sim = Simulation(load_preset("thesis").with_changes(seed=2), threads=1, dispatch=jit.SERIAL)
    sim.run(20)
    assert sim.enabled["heat"] and sim.enabled["vorticity"]
    captured = {}
    real = heat.assemble

    def spy(*args, **kw):
        captured["r"] = kw.get("r_pairs")
        problem = real(*args, **kw)
        kw = dict(kw, r_pairs=None)
        captured["plain"] = real(*args, **kw)
        captured["kept"] = problem
        return problem

    heat.assemble = spy
    try:
        sim.step()
    finally:
        heat.assemble = real
    assert captured["r"] is not None
    a, b = captured["kept"].L, captured["plain"].L
    for x, y in ((a.data, b.data), (a.indices, b.indices), (a.indptr, b.indptr)):
        np.testing.assert_array_equal(bits(x), bits(y))


@pytest.mark.parametrize("dispatch", DISPATCHES)
def test_cg_equals_the_previous_kernel(dispatch):
    """eighth round: pcg_heat's set-up takes (L T)_p and L_pp in one pass over each row (the
    diagonal was found by a second loop); the same solve, bit for bit, with and without
    conductivity mixed in, at a tolerance that takes several iterations and one that stops
    at once."""
    from flamecli_plugins.thermal import kernels as tk

    pts, n = cloud(17)
    nbrs = GridNeighbours().find(pts, H, n)
    rng = np.random.default_rng(18)
    rho = RHO0 * rng.uniform(0.8, 1.2, n)
    T_old = rng.uniform(300.0, 1500.0, n)
    w = np.full(n, M)
    iterations = set()
    for k, uniform in ((np.full(n, 0.1), True), (rng.uniform(0.0, 0.5, n), False)):
        data, indices, indptr = heat.assemble_csr(pts[:n].copy(), rho, k, M, 1000.0, H, 5.0, nbrs.offsets,
                                                  nbrs.indices, n, uniform, dispatch=dispatch)
        for rtol, maxiter in ((1e-10, 500), (1e-8, 3), (0.5, 500)):
            want = cg_before.pcg_heat(indptr, indices, data, w, T_old, rtol, maxiter, dispatch=dispatch)
            got = tk.pcg_heat(indptr, indices, data, w, T_old, rtol, maxiter, dispatch=dispatch)
            np.testing.assert_array_equal(bits(got[0]), bits(want[0]))
            assert got[1:] == want[1:]
            iterations.add(int(got[1]))
    assert len(iterations) > 1 and max(iterations) > 3  # solves that stop early and late


def test_the_branch_free_spiky_scale_equals_the_kernel():
    """kernels.spiky_grad_scale_v (the pair loops' vectorisable form) against spiky_grad_scale_c,
    bit for bit, at and around the ends of its support, signed zeros and non-finite r."""
    from flamecli.sph.kernels import spiky_coef, spiky_grad_scale_c, spiky_grad_scale_v

    sc = spiky_coef(H)
    rng = np.random.default_rng(14)
    rs = [0.0, -0.0, 5e-324, 1e-300, H, np.nextafter(H, 0.0), np.nextafter(H, 1.0), 2 * H, -H,
          np.nan, np.inf, -np.inf, *rng.uniform(0.0, 1.2 * H, 200)]
    for r in rs:
        want = np.float64(spiky_grad_scale_c(r, H, sc))
        got = np.float64(spiky_grad_scale_v(r, H, sc))
        assert bits(np.array([got])) == bits(np.array([want])), r
