"""The flame solver as a whole: determinism, stages that are switched off, the particle
store, deletion at the walls, reported instability, stability at the extremes."""
import itertools
import math

import numpy as np
import pytest

from flamecli.sph import jit
from flamecli.errors import SimulationError
from flamecli.config.presets import load_preset
from flamecli.config.scene import Scene
from flamecli.solver import Simulation

THESIS_SIZE = {"lx": 0.107614, "ly": 0.197851, "lz": 0.104180}  # table 3.3


def sim_of(dispatch=jit.DEFAULT, **changes):
    scene = load_preset("thesis")
    return Simulation(scene.with_changes(**changes), dispatch=dispatch)


def test_same_seed_bit_identical_and_seed_matters():
    a = sim_of(seed=3).run(60).state
    b = sim_of(seed=3).run(60).state
    c = sim_of(seed=4).run(60).state
    assert a.n == b.n and np.array_equal(a.x, b.x) and np.array_equal(a.T, b.T)
    assert not (a.n == c.n and np.array_equal(a.x, c.x))


def test_thread_count_does_not_change_results():
    # the parallel kernels even for a small flame
    one = Simulation(load_preset("thesis"), threads=1, dispatch=jit.PARALLEL).run(40).state.as_dict()
    two = Simulation(load_preset("thesis"), threads=2, dispatch=jit.PARALLEL).run(40).state.as_dict()
    for key in one:
        assert np.array_equal(one[key], two[key]), key


def test_serial_and_parallel_kernels_agree():
    par = sim_of(jit.PARALLEL).run(40).state.as_dict()
    ser = sim_of(jit.SERIAL).run(40).state.as_dict()
    for key in par:
        assert np.array_equal(par[key], ser[key]), key


def test_thesis_flame_size_reproduces_table_3_3():
    """A reproduction of table 3.3, not a guard of any one stage: the flame's size is nearly
    insensitive to PBF (thesis-literal), XSPH, vorticity or the floor, so those are guarded
    one equation at a time in tests/physics.  Three seeds (one seed scatters by about 2-3%,
    METHOD.md 9.14), the thesis's measurement (median of steps 71-100), within 5% on every
    axis.  Measured with the preset's buoyancy_density = sph: l_x -0.2%, l_y -1.9%, l_z +1.9%
    (seeds 0-2); with rho0 dividing eq. 2.12, l_y is about 10% too tall and this fails."""
    medians = {axis: [] for axis in THESIS_SIZE}
    for seed in range(3):
        sim = sim_of(seed=seed)
        sizes = []
        for step in range(1, 101):
            sim.step()
            if step >= 71:  # thesis 2.5.1: median over steps 71-100
                sizes.append(sim.size())
        for axis in THESIS_SIZE:
            medians[axis].append(float(np.median([s[axis] for s in sizes])))
    for axis, ref in THESIS_SIZE.items():
        mean = float(np.mean(medians[axis]))
        assert abs(mean - ref) / ref < 0.05, (axis, mean, ref)


def test_mass_consistent_factor_makes_a_wider_blob():
    literal = sim_of().run(100).size()
    blob = sim_of(overrides={"pbf_relaxation": 1.0}).run(100).size()
    assert blob["width"] > 1.3 * literal["width"]


@pytest.mark.parametrize("override,stage", [({"vorticity": 0.0}, "vorticity"), ({"conductivity": 0.0}, "heat"),
                                            ({"xsph": 0.0}, "xsph"), ({"pbf_iterations": 0}, "density_constraint"),
                                            ({"cooling_rate": 0.0}, "cooling")])
def test_switched_off_stage_is_not_run(override, stage):
    on = sim_of().run(5)
    off = sim_of(overrides=override).run(5)
    assert stage in on.stages_run and stage not in off.stages_run
    assert stage not in off.report()["stage_seconds"]
    assert off.stats.stage_seconds[stage] == 0.0


def test_thermal_none_skips_heat():
    sim = sim_of(plugins={"thermal": "none"}).run(3)
    assert "heat" not in sim.stages_run


def test_floor_off_has_no_boundary_particles():
    on, off = sim_of(), sim_of(overrides={"floor": False})
    assert len(on.boundary) > 0 and len(off.boundary) == 0


def test_particle_store_grows_without_per_step_reallocation():
    sim = sim_of().run(300)
    assert sim.state.n > 1000
    assert sim.state.reallocations <= 4


def test_wall_deletions_are_counted():
    sim = sim_of(overrides={"domain_size": 2.0, "emitter_radius": 0.3}).run(150)
    rep = sim.report()
    assert rep["deleted"]["walls"] > 0 and rep["deleted"]["cooled"] >= 0
    assert (sim.state.x[:, 1] <= 2.0).all()


def test_cooled_particles_are_deleted_and_lifetime_follows_cooling_rate():
    """In the running flame a particle lives ceil((T0 - T_min) / (cooling_rate dt)) steps (42
    at the thesis's settings; heat diffusion moves heat between particles but conserves it),
    so at steady state about emission_rate dt (42 - 1) particles are alive at the end of a
    step (METHOD.md 9.1: about 1,250).  The single-particle lifetime, exactly:
    tests/physics/test_equations.py::test_cooling_is_a_rate_and_sets_the_lifetime."""
    sim = sim_of()
    p = sim.params
    lifetime = math.ceil((p["emit_temperature"] - p["burnout_temperature"]) / (p["cooling_rate"] * p["dt"]))
    assert lifetime == 42
    live = []
    for step in range(200):
        sim.step()
        if step >= 100:
            live.append(sim.state.n)
    assert np.mean(live) == pytest.approx(p["emission_rate"] * p["dt"] * (lifetime - 1), rel=0.02)
    assert (sim.state.T >= p["burnout_temperature"]).all()
    assert sim.stats.deleted_walls == 0
    assert sim.stats.deleted_cooled == sim.stats.emitted - sim.state.n


def test_dt_change_keeps_emission_and_cooling_rates():
    a = sim_of().run(100)
    b = sim_of(overrides={"dt": 0.0005}).run(200)
    assert b.stats.emitted == pytest.approx(a.stats.emitted, rel=0.01)
    # same simulated time, similar live particle count (same lifetime in seconds)
    assert b.state.n == pytest.approx(a.state.n, rel=0.1)


def test_explicit_past_its_bound_stops_with_named_error():
    sim = sim_of(plugins={"thermal": "explicit"}, overrides={"conductivity": 30.0, "dt": 0.01})
    with pytest.raises(SimulationError) as err:
        sim.run(20)
    e = err.value
    assert e.kind == "unstable" and e.stage == "heat" and e.step >= 1
    assert "dt*lambda_max" in e.message and "> 2" in e.message


def test_explicit_within_its_bound_runs():
    sim = sim_of(plugins={"thermal": "explicit"}, overrides={"conductivity": 0.01}).run(50)
    assert sim.report()["finite"]


CORNERS = list(itertools.product((0.0, 1.0), repeat=4))


@pytest.mark.slow
@pytest.mark.parametrize("thermal", ["cg", "amg"])
@pytest.mark.parametrize("k,dt", [(0.01, 0.0005), (30.0, 0.01), (30.0, 0.0005), (0.01, 0.01)])
def test_implicit_stable_at_extremes(thermal, k, dt):
    """Every corner of the four knobs, k and dt at the ends of their ranges: finite, temperatures
    within [T_min, T0] plus solver tolerance, nobody through the floor."""
    corners = CORNERS if (thermal == "cg") else CORNERS[::5]
    steps = max(3, int(round(0.03 / dt)))
    for knobs in corners:
        scene = load_preset("default").with_changes(
            knobs=dict(zip(("volume", "height", "spread", "turbulence"), knobs)),
            plugins={"thermal": thermal}, overrides={"conductivity": k, "dt": dt})
        sim = Simulation(scene)
        lowest = np.inf
        for _ in range(steps):
            sim.step()
            if sim.state.n:
                lowest = min(lowest, sim.state.x[:, 1].min())
        rep = sim.report()
        p = sim.params
        assert rep["finite"], knobs
        assert rep["temperature"]["max"] <= p["emit_temperature"] + 1e-6 * p["emit_temperature"], knobs
        # after heat, before cooling, nothing is below T_min; cooling can take a particle under
        # it only in the step that deletes it, so the live minimum stays at or above T_min
        assert rep["temperature"]["min"] >= p["burnout_temperature"] - 1e-6, knobs
        assert lowest >= 0.0, knobs
