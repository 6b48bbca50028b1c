"""Measurement (thesis 2.5.1) on synthetic particle sets, windows, and the sweep analysis."""
import numpy as np
import pytest

from flamecli.lab import measure as m
from flamecli.config.params import BadInput
from flamecli.config.presets import load_preset
from flamecli_plugins.neighbours.brute import BruteNeighbours

PARAMS = {"domain_size": 10.0, "emitter_radius": 0.5, "n_max": 30, "dt": 0.001, "cooling_rate": 8000.0,
          "emit_temperature": 1000.0, "burnout_temperature": 600.0}


def counts_of(x, h=0.19):
    nb = BruteNeighbours().find(x, h, len(x))
    return np.diff(nb.offsets)


def test_known_box_with_strays():
    rng = np.random.default_rng(0)
    body = rng.uniform([-0.5, 0.0, -0.4], [0.5, 2.0, 0.4], (3000, 3))
    body[:2] = [[-0.5, 0.0, -0.4], [0.5, 2.0, 0.4]]  # corners pin the box exactly
    strays = np.array([[3.0, 1.0, 0.0], [0.0, 6.0, 0.0], [-2.5, 0.5, 2.0]])
    x = np.vstack([body, strays])
    counts = counts_of(x)
    assert (counts[-3:] == 0).all()
    ext = m.filtered_aabb(x, counts, 30)
    np.testing.assert_allclose(ext, [1.0, 2.0, 0.8], atol=0.05)
    size = m.flame_size(x, counts, PARAMS)
    assert size["lx"] == pytest.approx(ext[0] / 10) and size["width"] == pytest.approx((ext[0] + ext[2]) / 20)
    assert size["spread"] == pytest.approx(size["width"] - 0.1)


def test_threshold_is_ten_percent_of_n_max():
    assert m.min_neighbours(30) == 3 and m.min_neighbours(31) == 4 and m.min_neighbours(10) == 1
    x = np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [5.0, 0, 0], [5.1, 0, 0]], float)
    counts = np.array([3, 3, 3, 2, 2])  # the far pair has too few neighbours
    assert m.filtered_aabb(x, counts, 30)[0] == pytest.approx(0.2)
    assert not m.filtered_aabb(x, np.zeros(5, int), 30).any()


def test_swirl_zero_for_axisymmetric_flow_and_positive_for_rotation():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(500, 3))
    radial = x.copy()
    radial[:, 1] = 3.0  # upward plus radial outflow: no swirl
    assert m.swirl(x, radial) == pytest.approx(0.0, abs=1e-12)
    rot = np.zeros_like(x)
    rot[:, 0], rot[:, 2] = -x[:, 2], x[:, 0]  # rigid rotation, v_t = r
    r = np.hypot(x[:, 0], x[:, 2])
    assert m.swirl(x, rot) == pytest.approx(np.sqrt((r ** 2).mean()))


def test_windows():
    assert m.window_steps("thesis", PARAMS) == (71, 100)
    first, last = m.window_steps("auto", PARAMS)
    tau = 400 / 8000
    assert first == round(4 * tau / 0.001) and last == round(14 * tau / 0.001)
    # seconds hold at any dt
    assert m.window_steps((0.1, 0.2), {**PARAMS, "dt": 0.0005}) == (200, 400)
    assert m.parse_window("0.1:0.3") == (0.1, 0.3)
    with pytest.raises(BadInput):
        m.parse_window("0.3:0.1")


def test_line_fit_and_cross_talk():
    x = np.linspace(0, 1, 11)
    fit = m.line_fit(x, 2 * x + 1)
    assert fit["r2"] == pytest.approx(1.0) and fit["slope"] == pytest.approx(2.0) and fit["max_deviation"] < 1e-12
    assert m.line_fit(x, x ** 3)["r2"] < 0.9
    rows = [{"value": v, "lx": 0, "ly": 0.2 + 0.01 * v, "lz": 0, "width": 0.1 + v, "spread": 0,
             "turbulence_metric": 1.0} for v in x]
    a = m.analyse("volume", rows, own_ranges={"ly": 0.5, "turbulence_metric": 2.0})
    assert a["own_metric"] == "width" and a["linearity"]["r2"] == pytest.approx(1.0)
    assert a["cross_talk"]["ly"]["of_own_range"] == pytest.approx(0.02)
    assert a["cross_talk"]["turbulence_metric"]["change"] == pytest.approx(0.0, abs=1e-12)


def test_measure_over_seeds_reports_stderr():
    r = m.measure(load_preset("thesis"), window=(0.03, 0.05), seeds=2)
    assert r["seeds"] == [0, 1] and r["window"]["start_step"] == 30 and r["window"]["end_step"] == 50
    assert 0 < r["stderr"]["lx"] < 0.1 * r["size"]["lx"]
    assert r["size"]["ly"] > 0 and r["turbulence_metric"] > 0
