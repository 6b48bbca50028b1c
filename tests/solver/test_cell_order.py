"""Particles stored in the neighbour search's cell order (issue 14): the grid's rows from points
in that order equal brute force (the path that skips the row sort), and the reorder changes a
run only by rounding (sums over neighbours run in another index order).  And the kernels'
serial/parallel dispatch is the simulation's own state, not a module global (issue 12)."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from flamecli.config.presets import load_preset
from flamecli.solver import Simulation
from flamecli.sph import jit
from flamecli_plugins.neighbours.brute import BruteNeighbours
from flamecli_plugins.neighbours.grid import GridNeighbours

#: Largest relative difference (of the field's largest magnitude) between a run that reorders
#: every step and one that never does, after 40 steps of the thesis scene: measured 1e-14 to
#: 2e-14 on x, v and rho, 1e-15 on T (100 steps of the default preset: 4e-13 at most).
REORDER_BOUND = 1e-11


def cloud(n_query, n_other, seed):
    """Query points in a box, and fixed 'floor' points in a layer under them (indices after)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(0.0, 1.0, (n_query, 3)) * [1.0, 0.6, 1.0]
    floor = rng.uniform(0.0, 1.0, (n_other, 3)) * [1.0, 0.0, 1.0] - [0.0, 0.02, 0.0]
    return q, floor


@pytest.mark.parametrize("n_other", [0, 300])
@pytest.mark.parametrize("seed", [0, 1])
def test_rows_of_points_in_cell_order_equal_brute_force(n_other, seed):
    q, floor = cloud(3000, n_other, seed)
    radius = 0.08
    grid = GridNeighbours()
    order = grid.cell_order(np.concatenate([q, floor]), radius, len(q))
    assert np.array_equal(np.sort(order), np.arange(len(q)))
    pts = np.concatenate([q[order], floor])
    got = grid.find(pts, radius, len(q))
    want = BruteNeighbours().find(pts, radius, len(q))
    np.testing.assert_array_equal(got.offsets, want.offsets)
    np.testing.assert_array_equal(got.indices, want.indices)
    # and the unordered points (the sorting path) give the brute-force rows too
    pts = np.concatenate([q, floor])
    got, want = grid.find(pts, radius, len(q)), BruteNeighbours().find(pts, radius, len(q))
    np.testing.assert_array_equal(got.indices, want.indices)


@pytest.mark.parametrize("search", ["grid", "kdtree"])
def test_reorder_changes_a_run_only_by_rounding(search):
    runs = [Simulation(load_preset("thesis").with_changes(seed=0, overrides={"reorder_every": every},
                                                           plugins={"neighbours": search}),
                       threads=1).run(40).state for every in (0, 1)]
    never, always = runs
    assert never.n == always.n > 500
    dist, match = cKDTree(always.x).query(never.x)  # the same particle, wherever it is stored
    assert len(np.unique(match)) == never.n
    for key in ("x", "v", "T", "rho"):
        a, b = getattr(never, key), getattr(always, key)[match]
        assert np.abs(a - b).max() <= REORDER_BOUND * np.abs(a).max(), key
    assert not np.array_equal(never.x, always.x)  # it did reorder


def test_storage_order_and_results_do_not_depend_on_the_neighbour_plugin():
    runs = [Simulation(load_preset("thesis").with_changes(seed=0, plugins={"neighbours": search}),
                       threads=1).run(30).state.as_dict() for search in ("grid", "kdtree")]
    for key in runs[0]:
        assert np.array_equal(runs[0][key], runs[1][key]), key


def test_dispatch_is_the_simulations_own_and_reaches_its_plugins():
    assert not hasattr(jit, "PARALLEL_MIN")  # no module-level threshold to mutate
    sim = Simulation(load_preset("thesis"), dispatch=jit.SERIAL, warmup=False)
    assert sim.dispatch is jit.SERIAL
    assert sim.neighbours.dispatch is jit.SERIAL and sim.thermal.dispatch is jit.SERIAL
    assert Simulation(load_preset("thesis"), warmup=False).dispatch == jit.DEFAULT
    assert jit.PARALLEL.parallel(1) and not jit.SERIAL.parallel(10 ** 12)
    with pytest.raises(AttributeError):  # frozen: a run's policy cannot be changed under it
        jit.DEFAULT.parallel_min = 0
