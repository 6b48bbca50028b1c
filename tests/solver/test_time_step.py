"""An explicit time step changes the step, not the flame (docs/look.md, decision 20).

The PBF correction of a step (eqs. 2.33-2.36) is a displacement that the velocity update
(eq. 2.26) keeps as a velocity, so it acts as an acceleration ``relaxation x step / dt^2``;
XSPH (eq. 2.13) removes a fraction of the velocity differences a step, a rate
``xsph / dt``.  Under an explicit dt both are rescaled (as dt^2 and dt) so that the flame
keeps its size and swirl; measured, default preset at resolution 1, seeds 20-21: dt 8 / 10 /
12 ms give l_y 0.307 / 0.309 / 0.307 and swirl 0.77 / 0.75 / 0.72.  With the per-step values
kept, dt 10 -> 12 ms gave l_y 0.309 -> 0.297 and swirl 0.75 -> 0.59; with the relaxation
scaled as dt (not dt^2), dt 8 / 12 ms gave 0.317 / 0.300 and 0.94 / 0.62.
"""
from __future__ import annotations

import pytest

from flamecli.config import presets
from flamecli.config.scene import PER_STEP_POWERS
from flamecli.lab import measure


def _resolved(**overrides):
    return presets.load_preset("default").with_changes(overrides={"resolution": 1.0, **overrides}).resolve()


def test_an_explicit_dt_rescales_what_acts_once_a_step():
    nominal = _resolved()
    assert PER_STEP_POWERS == {"pbf_relaxation": 2.0, "xsph": 1.0}
    doubled = _resolved(dt=2.0 * nominal["dt"])
    assert doubled["pbf_relaxation"] == pytest.approx(4.0 * nominal["pbf_relaxation"], rel=1e-12)
    assert doubled["xsph"] == pytest.approx(2.0 * nominal["xsph"], rel=1e-12)
    same = _resolved(dt=nominal["dt"])
    assert (same["pbf_relaxation"], same["xsph"]) == (nominal["pbf_relaxation"], nominal["xsph"])
    explicit = _resolved(dt=2.0 * nominal["dt"], pbf_relaxation=0.003)
    assert explicit["pbf_relaxation"] == 0.003, "an explicit value is taken as given"
    assert explicit["xsph"] == pytest.approx(2.0 * nominal["xsph"], rel=1e-12)


def test_the_thesis_keeps_its_literal_per_step_values():
    thesis = presets.load_preset("thesis").resolve()
    assert thesis["dt"] == 0.001 and thesis["pbf_relaxation"] == 0.001 and thesis["xsph"] == 0.0001


@pytest.mark.slow
def test_the_flame_does_not_depend_on_the_time_step():
    scene = presets.load_preset("default")
    result = {}
    for dt in (0.008, 0.012):
        result[dt] = measure.measure(scene.with_changes(overrides={"resolution": 1.0, "dt": dt}, seed=20),
                                     window=(1.0, 3.0), seeds=2, threads=1)
    small, large = result[0.008], result[0.012]
    for key in ("ly", "width"):
        assert large["size"][key] == pytest.approx(small["size"][key], rel=0.03), key
    # kept per step, the swirl would fall by a third between these steps (0.94 -> 0.59)
    assert large["turbulence_metric"] == pytest.approx(small["turbulence_metric"], rel=0.1)
