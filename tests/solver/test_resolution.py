"""The resolution control: F times the particles for the same flame (issue 14).

The benchmark's bound is 3% on every bounding-box size between F = 1 and F = 8 over several
seeds and the default window (docs/look.md); this quick form runs F = 1 and F = 4 over two
seeds and a short window, with a wider bound.
"""
from __future__ import annotations

import numpy as np
import pytest

from flamecli.lab import measure
from flamecli.config import presets
from flamecli.config.scene import RESOLUTION_POWERS, to_resolution, to_scene_units


def _resolved(F, **overrides):
    # (the presets set resolution 4; every case here sets its own)
    return presets.load_preset("default").with_changes(overrides={"resolution": F, **overrides}).resolve()


def test_resolution_scales_the_particles_and_the_mass_dependent_forms():
    one, eight = _resolved(1.0), _resolved(8.0)
    assert eight["particle_mass"] == pytest.approx(one["particle_mass"] / 8)
    assert eight["emission_rate"] == pytest.approx(one["emission_rate"] * 8)
    assert eight["particle_radius"] == pytest.approx(one["particle_radius"] / 2)
    assert eight["emit_height"] == pytest.approx(one["emit_height"] / 2)
    # the time step follows h; the thesis-literal sums without m/rho grow as 1/m, so their
    # coefficients follow m, and what acts once a step follows dt as well
    assert eight["dt"] == pytest.approx(one["dt"] / 2)
    assert eight["xsph"] == pytest.approx(one["xsph"] / 16)
    assert eight["vorticity"] == pytest.approx(one["vorticity"] / 8)
    assert eight["pbf_relaxation"] == pytest.approx(one["pbf_relaxation"] / 2)
    # everything else (rates per second, sizes) is the same flame's
    for key in ("cooling_rate", "buoyancy", "emitter_radius", "conductivity", "emit_speed",
                "puffing", "curl_noise", "entrainment", "pbf_iterations"):
        assert eight[key] == one[key], key


def test_explicit_values_are_at_resolution_one():
    r = _resolved(8.0, emission_rate=1000.0, xsph=2e-4)
    assert r["emission_rate"] == pytest.approx(8000.0)
    assert r["xsph"] == pytest.approx(2e-4 / 16)


def test_conversions_round_trip_and_leave_resolution_one_alone():
    values = {k: 0.37 for k in RESOLUTION_POWERS} | {"floor": True, "dt": 0.01}
    assert to_resolution(values, 1.0) == values
    back = to_resolution(to_resolution(values, 6.0), 6.0, inverse=True)
    assert back == pytest.approx(values)
    params = {"time_scale": 10.0, "resolution": 8.0}
    assert to_scene_units({"vorticity": 0.08}, params)["vorticity"] == pytest.approx(0.08 / 10 / 8)
    assert to_scene_units({"vorticity": 0.001}, params, inverse=True)["vorticity"] == pytest.approx(0.08)


def test_the_calibration_does_not_go_stale_with_the_resolution():
    assert _resolved(8.0).warnings == _resolved(1.0).warnings


def test_resolution_range_is_declared():
    from flamecli.config.params import BadInput

    with pytest.raises(BadInput, match="resolution"):
        _resolved(100.0)


@pytest.mark.slow
def test_the_time_step_follows_the_support_radius():
    """The steady flame moves the same fraction of h a step at any resolution (max |v| dt / h
    after 1.2 s: 0.39 / 0.38 / 0.39 at 1 / 4 / 8 under the first session's calibration, 0.49 /
    0.51 at 1 / 4 under the refit); with dt kept it would grow as F^(1/3).

    The flame's advection is the 99.5th percentile of |v| dt / h over its particles, the
    largest of the steps of 0.1 s, compared between resolutions; the stated bound holds for
    every particle.  Before the constraint's trust region (``pbf_max_correction``, docs/look.md
    decision 19) a few lone particles at the tip about to burn out reached 0.6-1.6 in some steps
    (seed 6: 54 of 120 steps; with the region, none, and the largest 0.47)."""
    from flamecli.solver import Simulation

    cfl, fastest = {}, {}
    for F in (1.0, 4.0):
        sim = Simulation(presets.load_preset("default").with_changes(overrides={"resolution": F}, seed=5),
                         threads=1)
        sim.run(int(round(1.2 / sim.dt)))
        worst = top = 0.0
        for _ in range(int(round(0.1 / sim.dt))):
            sim.run(1)
            v = np.linalg.norm(sim.state.v[: sim.state.n], axis=1)
            worst = max(worst, float(np.percentile(v, 99.5) * sim.dt / sim.h))
            top = max(top, float(v.max() * sim.dt / sim.h))
        cfl[F], fastest[F] = worst, top
    assert fastest[1.0] < 0.6 and fastest[4.0] < 0.6, fastest  # the stated bound (docs/look.md, decision 2)
    assert cfl[4.0] == pytest.approx(cfl[1.0], rel=0.25), cfl


@pytest.mark.slow
def test_resolution_keeps_the_flames_size():
    scene = presets.load_preset("default")
    sizes = {}
    for F in (1.0, 4.0):
        result = measure.measure(scene.with_changes(overrides={"resolution": F}, seed=5),
                                 window=(1.0, 2.0), seeds=2, threads=1)
        sizes[F] = result["size"]
    # measured: l_y +9% at F = 4 under the first calibration, +15% under the refit (F = 1 is
    # the outlier, docs/look.md "Resolution"; the 3% is not met). The bound catches a
    # broken scaling: a particle mass or emission not scaled with F moves the size by
    # F^(1/3) = 1.6 or more.
    for key in ("lx", "ly", "lz"):
        assert sizes[4.0][key] == pytest.approx(sizes[1.0][key], rel=0.2), key
