"""Every neighbour search equals brute force, exactly, on clouds chosen to break them.

The contract (``neighbours_brute``'s docstring): ``j`` is a neighbour of query ``i`` when
``j != i`` and ``dx*dx + dy*dy + dz*dz < radius*radius`` in float64, over all points; only
the first ``n_query`` points are queried; each row is in ascending ``j``.
"""
from __future__ import annotations

import numba
import numpy as np
import pytest

from flamecli.config.params import BadInput
from flamecli.plugins import NeighbourList, NeighbourSearch, registry
from flamecli_plugins.neighbours.brute import BruteNeighbours
from flamecli_plugins.neighbours.grid import GridNeighbours
from flamecli_plugins.neighbours.kdtree import KDTreeNeighbours

BUILT_IN = {"grid": GridNeighbours, "kdtree": KDTreeNeighbours, "brute": BruteNeighbours}
REGISTERED = registry().names("neighbours")


def expected_rows(points: np.ndarray, radius: float, n_query: int) -> list[list[int]]:
    """The contract written out row by row, independently of every plugin."""
    r2 = radius * radius
    rows = []
    for i in range(n_query):
        d = points[i] - points  # dx = x_i - x_j
        d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
        rows.append([j for j in np.flatnonzero(d2 < r2).tolist() if j != i])
    return rows


def assert_well_formed(nl: NeighbourList, n: int, n_query: int) -> None:
    assert isinstance(nl, NeighbourList)
    assert nl.offsets.dtype == np.int64 and nl.offsets.shape == (n_query + 1,)
    assert nl.indices.dtype == np.int32 and nl.indices.shape == (int(nl.offsets[-1]),)
    assert nl.offsets[0] == 0 and np.all(np.diff(nl.offsets) >= 0)
    if nl.indices.size:
        assert nl.indices.min() >= 0 and nl.indices.max() < n
    for i in range(n_query):
        row = nl.row(i)
        assert np.all(np.diff(row) > 0), f"row {i} is not strictly ascending: {row}"


def assert_matches_contract(search, points, radius, n_query=None) -> NeighbourList:
    points = np.ascontiguousarray(points, dtype=np.float64)
    n = len(points)
    n_query = n if n_query is None else n_query
    nl = search.find(points, radius, n_query)
    assert_well_formed(nl, n, n_query)
    want = expected_rows(points, radius, n_query)
    for i in range(n_query):
        assert nl.row(i).tolist() == want[i], f"{search.name}: row {i} differs"
    return nl


# --------------------------------------------------------------------------- clouds
def uniform(rng):
    return rng.uniform(-1.0, 1.5, size=(700, 3)), 0.2


def clustered(rng):
    centres = rng.uniform(-5, 5, size=(6, 3))
    pts = centres[rng.integers(0, 6, 900)] + rng.normal(scale=0.05, size=(900, 3))
    return pts, 0.08


def lattice_on_cell_borders(rng):
    # Coordinates that are exact multiples of the radius, negative ones too: every point
    # sits on a cell border and the axis neighbours are at (about) exactly the radius.
    radius = 0.19
    k = np.arange(-4, 5)
    pts = np.stack(np.meshgrid(k, k, k, indexing="ij"), -1).reshape(-1, 3) * radius
    return pts, radius


def half_lattice(rng):
    # Spacing radius/2, all exact in binary: 26 neighbours for an interior point, the
    # points two steps away along an axis lie at exactly the radius and are excluded.
    k = np.arange(-3, 4) * 0.25
    pts = np.stack(np.meshgrid(k, k, k, indexing="ij"), -1).reshape(-1, 3)
    return pts, 0.5


def two_far_clusters(rng):
    # A large empty region between two small clouds.
    a = rng.uniform(0, 1, size=(200, 3))
    b = rng.uniform(0, 1, size=(200, 3)) + np.array([40.0, -25.0, 13.0])
    return np.vstack([a, b]), 0.3


def huge_sparse_box(rng):
    # Few points over a box of 10^7 radii per axis (far more cells than points), with a
    # few close pairs so that the answer is not empty.
    base = rng.uniform(-5e4, 5e4, size=(150, 3))
    close = base[:40] + rng.normal(scale=0.004, size=(40, 3))
    return np.vstack([base, close]), 0.01


def one_cell(rng):
    # Everyone in one cell and everyone's neighbour: rows of 299, longer than the grid's
    # rank sort takes (it switches to a quicksort).
    return rng.uniform(0.3, 0.4, size=(300, 3)), 1.0


def duplicates(rng):
    pts = rng.uniform(0, 1, size=(100, 3))
    return np.vstack([pts, pts[:30], pts[:5]]), 0.15


def planar(rng):
    # Degenerate extent along z: the grid has a single layer of cells.
    pts = rng.uniform(0, 2, size=(400, 3))
    pts[:, 2] = 7.0
    return pts, 0.2


CLOUDS = {f.__name__: f for f in (uniform, clustered, lattice_on_cell_borders, half_lattice,
                                  two_far_clusters, huge_sparse_box, one_cell, duplicates, planar)}


@pytest.fixture(params=REGISTERED)
def search(request) -> NeighbourSearch:
    return registry().create("neighbours", request.param)


# --------------------------------------------------------------------------- registry
def test_every_built_in_is_registered_and_loads():
    for name, cls in BUILT_IN.items():
        info = registry().get("neighbours", name)
        assert info.cls is cls
        assert cls.name == name
        assert isinstance(cls(), NeighbourSearch)


@pytest.mark.parametrize("name", sorted(BUILT_IN))
def test_unknown_setting_is_refused(name):
    with pytest.raises(BadInput, match=f"unknown setting .leaf_size. for {name}; allowed: none"):
        BUILT_IN[name](leaf_size=3)


# --------------------------------------------------------------------------- equals brute force
@pytest.mark.parametrize("cloud", sorted(CLOUDS))
def test_equals_contract_on_clouds(search, cloud):
    points, radius = CLOUDS[cloud](np.random.default_rng(7))
    assert_matches_contract(search, points, radius)


@pytest.mark.parametrize("cloud", ["uniform", "clustered", "half_lattice", "huge_sparse_box"])
def test_boundary_points_are_candidates_not_queries(search, cloud):
    points, radius = CLOUDS[cloud](np.random.default_rng(3))
    n_query = len(points) * 2 // 3  # the rest are fixed boundary particles
    nl = assert_matches_contract(search, points, radius, n_query)
    assert np.any(nl.indices >= n_query), "no boundary point was found as a neighbour"


def test_half_lattice_counts_by_hand(search):
    points, radius = half_lattice(None)
    nl = search.find(points, radius, len(points))
    centre = int(np.flatnonzero(np.all(points == 0.0, axis=1))[0])
    # 3x3x3 block minus itself; (0.5, 0, 0) is at exactly the radius; (0.5, 0.25, 0) beyond.
    assert len(nl.row(centre)) == 26
    corner = int(np.flatnonzero(np.all(points == -0.75, axis=1))[0])
    assert len(nl.row(corner)) == 7


def test_distance_exactly_radius_is_excluded_and_just_below_included(search):
    radius = 0.25
    below = np.nextafter(radius, 0.0)
    points = np.array([
        [0.0, 0.0, 0.0], [radius, 0.0, 0.0],  # exactly radius apart on x
        [0.0, 5.0, 0.0], [0.0, 5.0, -radius],  # exactly radius apart on z
        [3.0, 0.0, 3.0], [3.0, below, 3.0],  # just below on y (differences exact)
        [-7.0, -8.0, 0.0], [-7.0, -8.0, -below],  # just below, negative side
    ])
    nl = search.find(points, radius, len(points))
    rows = [nl.row(i).tolist() for i in range(len(points))]
    assert rows == [[], [], [], [], [5], [4], [7], [6]]


def test_pairs_just_inside_the_radius_across_cell_borders(search):
    # Pairs a hair inside the radius whose first point lies a hair below a multiple of the
    # radius from the lowest point (where a grid puts its cell borders).  Cells even
    # slightly smaller than the radius (by any relative amount from 1e-16 to 1e-8), or a
    # cell index that rounds carelessly, put such a pair two cells apart and lose it.
    radius = 0.19
    anchor = [-2.0 * radius, -10.0 * radius, 0.0]  # fixes the lowest x: borders at -2r + m*cell
    pairs = []
    for k in range(0, 12):
        for e in np.concatenate([[0.0], np.geomspace(1e-16, 1e-8, 100)]):
            for sign in (-1.0, 1.0):
                a = k * radius + sign * e * radius
                b = a + radius
                while (b - a) * (b - a) >= radius * radius:  # step inside the contract
                    b = np.nextafter(b, -np.inf)
                pairs.append((a, b))
    points = [anchor]
    for p, (a, b) in enumerate(pairs):
        y = 3.0 * radius * p  # pairs far apart from each other in y
        points += [[a, y, 0.0], [b, y, 0.0]]
    points = np.array(points)
    nl = search.find(points, radius, len(points))
    assert_well_formed(nl, len(points), len(points))
    assert nl.row(0).size == 0
    lost = [p for p in range(len(pairs)) if nl.row(1 + 2 * p).tolist() != [2 + 2 * p]]
    assert not lost, f"{len(lost)} pairs lost, e.g. x = {pairs[lost[0]]}"
    assert all(nl.row(2 + 2 * p).tolist() == [1 + 2 * p] for p in range(len(pairs)))


def test_duplicates_are_neighbours_of_each_other(search):
    points = np.array([[1.0, 2.0, 3.0]] * 4 + [[9.0, 9.0, 9.0]])
    nl = search.find(points, 0.1, 5)
    rows = [nl.row(i).tolist() for i in range(5)]
    assert rows == [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2], []]


def test_no_queries_and_no_points(search):
    points = np.random.default_rng(0).uniform(size=(50, 3))
    nl = search.find(points, 0.3, 0)
    assert nl.offsets.tolist() == [0] and nl.indices.size == 0 and nl.indices.dtype == np.int32
    nl = search.find(np.zeros((0, 3)), 0.3, 0)
    assert nl.offsets.tolist() == [0] and nl.indices.size == 0


def test_single_point(search):
    nl = search.find(np.array([[-3.0, 4.0, 1e3]]), 0.5, 1)
    assert nl.offsets.tolist() == [0, 0] and nl.indices.size == 0


def test_only_boundary_points_nearby(search):
    # One query surrounded by boundary points only.
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, -0.1, 0.0], [5.0, 5.0, 5.0]])
    nl = search.find(points, 0.2, 1)
    assert nl.offsets.tolist() == [0, 2] and nl.indices.tolist() == [1, 2]


@pytest.mark.parametrize("bad", [
    dict(points=np.zeros((4, 2)), radius=0.1, n_query=4),
    dict(points=np.zeros((4, 3)), radius=0.0, n_query=4),
    dict(points=np.zeros((4, 3)), radius=float("nan"), n_query=4),
    dict(points=np.zeros((4, 3)), radius=0.1, n_query=5),
    dict(points=np.zeros((4, 3)), radius=0.1, n_query=-1),
])
def test_bad_arguments_are_refused(search, bad):
    with pytest.raises(ValueError):
        search.find(**bad)


def test_non_finite_points_are_refused():
    points = np.zeros((3, 3))
    points[1, 2] = np.inf
    with pytest.raises(ValueError, match="finite"):
        GridNeighbours().find(points, 0.1, 3)


def test_all_searches_agree_on_a_larger_cloud():
    # Bit-identical arrays, not only equal sets: the row order is part of the contract.
    rng = np.random.default_rng(11)
    points = np.vstack([rng.uniform(0, 1, (3000, 3)), rng.normal(0.5, 0.02, (1000, 3))])
    radius, n_query = 0.06, 3600
    ref = BruteNeighbours().find(points, radius, n_query)
    for cls in (GridNeighbours, KDTreeNeighbours):
        nl = cls().find(points, radius, n_query)
        np.testing.assert_array_equal(nl.offsets, ref.offsets)
        np.testing.assert_array_equal(nl.indices, ref.indices)


# --------------------------------------------------------------------------- the grid's own paths
def test_grid_recomputes_rows_when_its_scratch_guess_is_too_small():
    # The scratch reserved per block is a guess; a guess of nothing forces every row
    # through the recomputing branch of the second pass.
    rng = np.random.default_rng(5)
    points, radius = rng.uniform(0, 1, (1500, 3)), 0.12
    grid = GridNeighbours()
    grid._share = 0.0
    nl = grid.find(points, radius, 1200)
    ref = BruteNeighbours().find(points, radius, 1200)
    np.testing.assert_array_equal(nl.offsets, ref.offsets)
    np.testing.assert_array_equal(nl.indices, ref.indices)


def test_grid_is_deterministic_across_thread_counts_and_calls():
    rng = np.random.default_rng(2)
    points = np.vstack([rng.uniform(-1, 1, (6000, 3)), rng.normal(0, 0.03, (2000, 3))])
    radius, n_query = 0.1, 7000
    threads = sorted({1, min(2, numba.config.NUMBA_NUM_THREADS), numba.config.NUMBA_NUM_THREADS})
    before = numba.get_num_threads()
    results = []
    try:
        for t in threads:
            numba.set_num_threads(t)
            grid = GridNeighbours()
            for _ in range(2):
                results.append(grid.find(points, radius, n_query))
    finally:
        numba.set_num_threads(before)
    first = results[0]
    for nl in results[1:]:
        np.testing.assert_array_equal(nl.offsets, first.offsets)
        np.testing.assert_array_equal(nl.indices, first.indices)
    if len(threads) == 1:
        pytest.skip("numba has a single thread here: only repeated calls were compared")


def test_grid_accepts_non_contiguous_and_float32_input():
    rng = np.random.default_rng(9)
    wide = rng.uniform(0, 1, (400, 6))
    points = wide[:, ::2]  # a strided view
    assert not points.flags.c_contiguous
    nl = GridNeighbours().find(points, 0.2, 400)
    ref = BruteNeighbours().find(np.ascontiguousarray(points), 0.2, 400)
    np.testing.assert_array_equal(nl.indices, ref.indices)
    f32 = points.astype(np.float32)
    nl = GridNeighbours().find(f32, 0.2, 400)
    ref = BruteNeighbours().find(f32.astype(np.float64), 0.2, 400)
    np.testing.assert_array_equal(nl.indices, ref.indices)
