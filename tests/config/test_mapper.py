"""The thesis mapper against hand-computed values of eqs. 2.47-2.54."""
import math

import pytest

from flamecli.config.scene import Scene
from flamecli_plugins.mappers.thesis import ThesisMapper


def test_volume_eqs_2_47_2_48():
    m = ThesisMapper()
    assert m.radius(0.0) == 0.5 and m.radius(1.0) == 0.75 and m.radius(0.4) == pytest.approx(0.6)
    assert m.particles_per_step(1.0) == pytest.approx((0.75 / 0.5) ** 2 * 30)  # 67.5


def test_spread_eqs_2_49_2_51():
    # beta solves 0.74 b^2 - 0.6 b + 0.22 = l_ideal on its lower branch
    for spread in (0.0, 0.5, 1.0):
        b = ThesisMapper.beta(spread)
        l_ideal = 0.1 + 0.07 * spread
        assert 0.74 * b * b - 0.6 * b + 0.22 == pytest.approx(l_ideal, abs=1e-12)
    assert ThesisMapper.beta(0.0) == pytest.approx((0.6 - math.sqrt(0.0048)) / 1.48)


def test_height_eqs_2_52_2_53_and_turbulence_2_54():
    m = ThesisMapper(tau=8.0)
    b = 0.3
    assert m.delta_t(0.5, b) == pytest.approx(3.66667 + 13.3333 * 0.3)
    assert m.delta_t(0.0, b) - m.delta_t(1.0, b) == pytest.approx(8.0)
    assert ThesisMapper.eps_vort(0.0) == 0.01 and ThesisMapper.eps_vort(1.0) == 0.02


def test_rates_are_per_second(registry):
    thesis_time = {"time_scale": 1.0}
    res = Scene().with_changes(plugins={"mapper": "thesis"}, overrides=thesis_time).resolve(registry)
    m = ThesisMapper()
    assert res["emission_rate"] == pytest.approx(30 / 0.001)
    assert res["cooling_rate"] == pytest.approx(m.delta_t(0.5, m.beta(0.0)) / 0.001)
    # at the default time scale (10) the same flame runs 10 times slower: rates / 10
    slow = Scene().with_changes(plugins={"mapper": "thesis"}).resolve(registry)
    assert slow["emission_rate"] == pytest.approx(res["emission_rate"] / 10)
    assert slow["buoyancy"] == pytest.approx(res["buoyancy"] / 100)
    # a different dt keeps the rates: the flame's look does not depend on dt
    res2 = Scene().with_changes(overrides={"dt": 0.0005, **thesis_time}, plugins={"mapper": "thesis"}).resolve(registry)
    assert res2["emission_rate"] == res["emission_rate"] and res2["cooling_rate"] == res["cooling_rate"]


def test_mapped_defaults_are_the_thesis_mapper_at_the_default_knobs(registry):
    """The scene declares no mapped number of its own: the defaults of the mapped parameters
    are eqs. 2.47-2.53 at the knobs' defaults (vorticity excepted: off unless mapped)."""
    from flamecli.config.scene import KNOB_SPACE, core_space

    mapped = ThesisMapper().physical(KNOB_SPACE.defaults(), {})
    defaults = core_space().defaults()
    for key in ("emitter_radius", "emission_rate", "buoyancy", "cooling_rate"):
        assert defaults[key] == mapped[key], key
    assert defaults["vorticity"] == 0.0


def test_thesis_mapper_settings_come_from_its_params():
    from flamecli.config.params import BadInput

    assert vars(ThesisMapper()) == {p.name: p.default for p in ThesisMapper.params}
    assert ThesisMapper(tau=4.0).tau == 4.0
    with pytest.raises(BadInput, match="unknown setting 'taux' for thesis; allowed: r_min, r_max, n_min, tau"):
        ThesisMapper(taux=4.0)
