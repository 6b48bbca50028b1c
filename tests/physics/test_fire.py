"""The stages beyond the thesis (flamecli/sph/fire.py), each on a hand-made case whose answer is
known independently of the code, and each switched off by a zero parameter."""
from __future__ import annotations

import math

import numpy as np
import pytest

from flamecli.sph import fire, pbf
from flamecli.sph.kernels import support_radius
from flamecli.config.presets import load_preset
from flamecli.config.scene import TIME_POWERS, Scene, to_time_scale
from flamecli.solver import STAGES, Simulation
from flamecli_plugins.neighbours.brute import BruteNeighbours

M, RHO0 = 0.001, 1.0
H = support_radius(M, RHO0, 30)
A = 0.1  # rest spacing


def blob_and_stray(n_side=7):
    """A cube lattice at the rest spacing (the bulk) and one particle far away from it."""
    ticks = (np.arange(n_side) - (n_side - 1) / 2) * A
    gx, gy, gz = np.meshgrid(ticks, ticks + 1.0, ticks, indexing="ij")
    bulk = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    return np.vstack([bulk, [[3.0, 1.0, 0.0]]])


def densities(x):
    nbrs = BruteNeighbours().find(np.ascontiguousarray(x), H, len(x))
    rho = np.empty(len(x))
    pbf.density(x, len(x), nbrs.offsets, nbrs.indices, M, np.zeros(0), H, rho)
    return rho, nbrs


def test_exposure_is_zero_in_the_bulk_and_near_one_for_an_isolated_particle():
    x = blob_and_stray()
    rho, nbrs = densities(x)
    e = fire.exposure(rho, nbrs.offsets, nbrs.indices)
    centre = np.argmin(np.linalg.norm(x[:-1] - x[:-1].mean(axis=0), axis=1))
    assert e[centre] == pytest.approx(0.0, abs=1e-12)
    # an isolated particle sees only itself: rho = m W(0), against half the bulk's 90th
    # percentile (the lattice is at the rest spacing: about rho0)
    w0 = 315.0 / (64.0 * math.pi * H ** 9) * H ** 6
    ref = 0.5 * np.percentile(rho, 90)
    assert e[-1] == pytest.approx(1.0 - M * w0 / ref)
    assert e[-1] > 0.5, "an isolated particle is exposed"
    assert 0.3 < e[0] < 0.9, "a corner of the cube is exposed, against the gas beside it"


def test_surface_cooling_cools_an_isolated_particle_faster_than_one_in_the_bulk_exactly():
    x = blob_and_stray()
    rho, nbrs = densities(x)
    e = fire.exposure(rho, nbrs.offsets, nbrs.indices)
    T = np.full(len(x), 1000.0)
    rate, T_amb, dt = 5.0, 300.0, 0.02
    fire.surface_cooling(T, e, rate, T_amb, dt)
    centre = np.argmin(np.linalg.norm(x[:-1] - x[:-1].mean(axis=0), axis=1))
    assert T[centre] == pytest.approx(1000.0, abs=1e-9), "no heat loss inside the bulk"
    # dT/dt = -k e (T - T_amb), integrated over the step: T_amb + (T0 - T_amb) exp(-k e dt)
    assert T[-1] == pytest.approx(300.0 + 700.0 * math.exp(-rate * e[-1] * dt))
    assert T[-1] < T[0] < 1000.0, "the stray loses more than a corner, the corner more than the centre"
    T_long = np.full(len(x), 1000.0)
    fire.surface_cooling(T_long, e, 1e4, T_amb, 10.0)  # any step: never below the ambient
    assert T_long.min() >= T_amb


@pytest.mark.parametrize("onset", [0.3, 0.5, 0.8])
def test_surface_cooling_above_its_onset_spares_a_flat_surface_and_burns_a_pocket(onset):
    # decision 21: the loss follows e' = clip((e - onset) / (1 - onset), 0, 1)
    e = np.array([0.0, 0.5 * onset, onset, 0.5 * (1.0 + onset), 1.0])
    rate, T_amb, dt = 5.0, 300.0, 0.02
    T = np.full(len(e), 1000.0)
    fire.surface_cooling(T, e, rate, T_amb, dt, onset)
    assert np.array_equal(T[:3], np.full(3, 1000.0)), "no loss up to the onset"
    assert T[3] == pytest.approx(300.0 + 700.0 * math.exp(-rate * 0.5 * dt)), "half-way: half the rate"
    full = np.full(1, 1000.0)
    fire.surface_cooling(full, np.ones(1), rate, T_amb, dt)
    assert T[4] == full[0], "an isolated particle loses what it loses without an onset"
    plain = np.full(len(e), 1000.0)
    fire.surface_cooling(plain, e, rate, T_amb, dt, 0.0)
    assert plain[1] < 1000.0 and np.array_equal(plain[[0, 4]], T[[0, 4]]), "onset 0: every exposed particle"


def test_entrainment_flows_towards_the_axis_at_alpha_times_the_rise_speed():
    # a column of gas around the axis, off centre, and a ring of exposed particles around the
    # axis, all rising at 2 m/s: the air flows in radially, towards the axis (MTT), not
    # towards the nearest gas (the column sits to one side of the ring)
    rng = np.random.default_rng(0)
    core = rng.uniform(-0.15, 0.15, (400, 3)) + [0.1, 1.0, 0.0]
    phi = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = np.stack([0.25 * np.cos(phi), np.full(16, 1.0), 0.25 * np.sin(phi)], axis=1)
    x = np.vstack([core, ring])
    rho, nbrs = densities(x)
    e = fire.exposure(rho, nbrs.offsets, nbrs.indices)
    normals = fire.axial_normals(x, H)
    radial = ring[:, [0, 2]] / np.linalg.norm(ring[:, [0, 2]], axis=1, keepdims=True)
    inward = -(normals[-16:, [0, 2]] * radial).sum(axis=1)
    np.testing.assert_allclose(inward, 1.0, rtol=1e-12, err_msg="the ring is carried straight at the axis")
    assert np.all(normals[:, 1] == 0), "entrainment is horizontal"
    # within the reach of the axis the inflow falls linearly to nothing: u_r ~ -r
    near = np.array([[0.5 * H, 1.0, 0.0], [0.0, 1.0, 0.25 * H], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(fire.axial_normals(near, H), [[-0.5, 0, 0], [0, 0, -0.25], [0, 0, 0]])
    v = np.zeros_like(x)
    v[:, 1] = 2.0
    v[-1, 1] = -1.0  # falling gas entrains nothing
    u = fire.entrainment_velocity(v, e, normals, 0.1)
    speed = np.linalg.norm(u, axis=1)
    assert speed[-2] == pytest.approx(0.1 * 2.0 * e[-2]) and speed[-1] == 0.0
    assert e[-2] > e[:400].mean(), "the ring is more exposed than the core"
    # a step as long as reach / speed carries gas at most onto the axis, never across it
    moved = near[:2] + (H / 2.0) * fire.entrainment_velocity(np.tile([0.0, 2.0, 0.0], (2, 1)), np.ones(2),
                                                              fire.axial_normals(near[:2], H), 1.0)
    assert np.all(moved[:, [0, 2]] * near[:2, [0, 2]] >= -1e-15)


def test_entrainment_towards_the_nearest_gas_and_the_mix_of_the_two_directions():
    # the column off centre: the local normal points at it, not at the axis
    rng = np.random.default_rng(0)
    core = rng.uniform(-0.15, 0.15, (400, 3)) + [0.1, 1.0, 0.0]
    stray = np.array([[0.1, 1.0, 0.3], [0.1, 1.0, -0.3]])  # beside the column, off the axis's line
    x = np.vstack([core, stray])
    rho, nbrs = densities(x)
    local = np.empty((len(x), 3))
    fire.inward_normals(x, len(x), nbrs.offsets, nbrs.indices, H, local)
    assert local[-2, 2] < -0.9 and local[-1, 2] > 0.9, "towards the column"
    assert np.all(local[:, 1] == 0)
    axial = fire.axial_normals(x, H)
    assert axial[-2, 0] < 0 and axial[-1, 0] < 0, "towards the axis, which is not where the column is"
    assert fire.entrainment_directions(local, axial, 0.0) is local
    assert fire.entrainment_directions(local, axial, 1.0) is axial
    half = fire.entrainment_directions(local, axial, 0.5)
    np.testing.assert_allclose(half, 0.5 * local + 0.5 * axial)
    quarter = fire.entrainment_directions(local, axial, 0.25)
    np.testing.assert_allclose(quarter, 0.75 * local + 0.25 * axial)
    # the stage: off at alpha 0, and its share parameter in the scene
    from flamecli.config.scene import CORE_PARAMS
    share = next(p for p in CORE_PARAMS if p.name == "entrainment_axial")
    assert share.low == 0.0 and share.high == 1.0


def test_puffing_rings_flow_up_inside_down_outside_and_pinch_below():
    rng = np.random.default_rng(1)
    puff = fire.Puffing(strength=1.0, radius=0.3, gravity=9.8, base_height=0.0, rng=rng, **REGULAR)
    D = 0.6
    assert puff.frequency == pytest.approx(1.5 / math.sqrt(D), rel=0.01), "Cetegen & Ahmed's law"
    assert puff.circulation == pytest.approx(math.sqrt(9.8 * D) * D)
    # one ring (at t = 0) at height 0 + sqrt(g D) t
    t = 0.05
    (height, gamma), = puff.rings(t)
    assert height == pytest.approx(math.sqrt(9.8 * D) * t) and 0 < gamma < puff.circulation
    probe = np.array([
        [0.0, height, 0.0],  # on the axis, in the ring's plane
        [0.6, height, 0.0],  # outside the ring
        [0.3, height - 0.15, 0.0],  # below the vortex core
        [0.3, height + 0.15, 0.0],  # above it
        [0.0, height, 0.3 - 0.15],  # inside, on another azimuth
    ])
    u = puff.velocity(probe, t)
    assert u[0, 1] > 0 and abs(u[0, 0]) < 1e-12, "up on the axis, no radial flow there"
    assert u[1, 1] < 0, "down outside the ring"
    assert u[2, 0] < 0 and u[3, 0] > 0, "in below the ring (the neck), out above it (the bulge)"
    assert u[4, 1] > 0 and abs(u[4, 0]) < 1e-12, "axisymmetric"
    # the baroclinic sense: hot inside (grad T inwards), the vorticity is along grad T x y-hat
    # (Boussinesq: d omega / dt = grad b x y-hat); at x = +a that is -z: clockwise in (x, y),
    # which is the flow up inside and down outside checked above; reversing it must fail
    eps = 1e-4
    c = np.array([[0.3, height, 0.0]])
    dudy = (puff.velocity(c + [0, eps, 0], t) - puff.velocity(c - [0, eps, 0], t))[0, 0] / (2 * eps)
    dvdx = (puff.velocity(c + [eps, 0, 0], t) - puff.velocity(c - [eps, 0, 0], t))[0, 1] / (2 * eps)
    assert dvdx - dudy < 0, "omega_z < 0 at the right edge of a hot core"


def _puffs(**irregularity):
    """The same rings (one seed) with the given irregularity, one ring shed so far."""
    return fire.Puffing(strength=1.0, radius=0.3, gravity=9.8, base_height=0.0, rng=np.random.default_rng(7),
                        **irregularity)


def test_an_irregular_ring_is_the_regular_one_tilted_and_moved():
    t = 0.05
    regular = _puffs(ring_radius=fire.RING_RADIUS, tilt=0.0, offset=0.0, lobes=0.0)
    moved = _puffs(ring_radius=fire.RING_RADIUS, lobes=0.0)
    (height, _, ring), = moved._state(t)
    assert ring.tilt > 0 and np.hypot(*ring.offset) > 0, "this seed draws a tilted, moved ring"
    frame = ring.frame()
    np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(frame) == pytest.approx(1.0)
    assert math.acos(frame[1, 1]) == pytest.approx(ring.tilt), "its plane tilted by its tilt"
    x = np.random.default_rng(8).uniform(-0.6, 0.6, (200, 3)) + [0.0, height, 0.0]
    centre = np.array([ring.offset[0], height, ring.offset[1]])
    local = (x - centre) @ frame + [0.0, height, 0.0]  # the points in the regular ring's frame
    np.testing.assert_allclose(moved.velocity(x, t), regular.velocity(local, t) @ frame.T, atol=1e-12)


def test_an_irregular_ring_leans_where_it_is_moved_within_its_bounds():
    puff = _puffs()
    rings = [puff._shed(0.0) for _ in range(200)]
    for ring in rings:
        assert 0.0 <= ring.tilt <= fire.RING_TILT
        assert np.hypot(*ring.offset) <= fire.RING_OFFSET * 0.3 + 1e-12
        assert ring.modes in fire.RING_MODES
        normal = ring.frame()[:, 1]
        assert normal[0] * ring.offset[0] + normal[2] * ring.offset[1] >= 0, "leans towards its offset"
    assert max(ring.tilt for ring in rings) > 0.95 * fire.RING_TILT
    assert max(np.hypot(*ring.offset) for ring in rings) > 0.95 * fire.RING_OFFSET * 0.3
    assert {ring.modes for ring in rings} == set(fire.RING_MODES)


def test_an_irregular_rings_circulation_has_lobes_about_the_regular_ones():
    t = 0.05
    regular = _puffs(tilt=0.0, offset=0.0, lobes=0.0)
    lobed = _puffs(tilt=0.0, offset=0.0)
    (height, _, ring), = lobed._state(t)
    phi = np.linspace(0.0, 2.0 * math.pi, 48, endpoint=False)
    r = 0.5 * fire.RING_RADIUS * 0.3
    x = np.stack([r * np.cos(phi), np.full_like(phi, height), r * np.sin(phi)], axis=1)
    up, base = lobed.velocity(x, t)[:, 1], regular.velocity(x, t)[:, 1]
    assert np.ptp(base) < 1e-12 * abs(base[0]), "the regular ring is axisymmetric"
    assert up.mean() == pytest.approx(base[0], rel=1e-12), "the lobes average to the regular circulation"
    # one azimuthal harmonic, m, of amplitude at most lobes x the regular flow
    harmonic = np.cos(ring.modes * phi - ring.phase)
    amplitude = 2.0 * ((up - base[0]) * harmonic).mean()
    np.testing.assert_allclose(up, base[0] + amplitude * harmonic, atol=1e-12 * abs(base[0]))
    assert 0.05 * abs(base[0]) < abs(amplitude) <= fire.RING_LOBES * abs(base[0]) * (1 + 1e-12)


@pytest.mark.parametrize("modes", [2, 3])
def test_a_lobed_ring_s_two_sides_meet_on_its_axis(modes):
    # near the axis both sides of the meridian plane are the ring at opposite azimuths, as far
    # away: odd lobes cancel there (cos(m (phi + pi)) = -cos(m phi)), even ones add
    puff = _puffs(tilt=0.0, offset=0.0)
    puff.live, puff._next = [fire.Ring(0.0, (1.0, 0.0), 0.0, (0.0, 0.0), modes, 0.3)], 1e9
    regular = _puffs(tilt=0.0, offset=0.0, lobes=0.0)
    phi = np.linspace(0.0, 2.0 * math.pi, 24, endpoint=False)
    r, t = 1e-4, 0.05
    height = puff.rings(t)[0][0]
    x = np.stack([r * np.cos(phi), np.full_like(phi, height), r * np.sin(phi)], axis=1)
    up, base = puff.velocity(x, t)[:, 1], regular.velocity(x[:1], t)[0, 1]
    if modes % 2:
        assert np.ptp(up) < 1e-3 * abs(base)
    else:
        np.testing.assert_allclose(up, base * (1 + fire.RING_LOBES * np.cos(modes * phi - 0.3)), rtol=1e-3)


def test_puffing_period_follows_the_law_with_bounded_jitter():
    puff = fire.Puffing(strength=0.5, radius=0.25, gravity=9.8, base_height=0.0, rng=np.random.default_rng(2))
    puff.rings(20.0)
    births = np.array(puff.births)
    gaps = np.diff(births)
    period = 1.0 / puff.frequency
    assert abs(gaps.mean() - period) < 0.05 * period
    assert gaps.min() >= (1 - fire.PERIOD_JITTER) * period - 1e-12
    assert gaps.max() <= (1 + fire.PERIOD_JITTER) * period + 1e-12


def test_curl_noise_is_divergence_free_and_has_the_stated_rms_speed():
    noise = fire.CurlNoise(amplitude=2.0, wavelength=0.3, rise_speed=1.5, rng=np.random.default_rng(3))
    rng = np.random.default_rng(4)
    x = rng.uniform(-1, 1, (2000, 3))
    eps = 1e-5
    div = sum((noise.velocity(x + eps * np.eye(3)[a], 0.7) - noise.velocity(x - eps * np.eye(3)[a], 0.7))[:, a]
              for a in range(3)) / (2 * eps)
    grad_scale = 2 * math.pi / 0.3 * 2.0  # |k| |u|
    assert np.abs(div).max() < 1e-5 * grad_scale, "divergence-free to discretisation error"
    u = noise.velocity(rng.uniform(-20, 20, (20000, 3)), 0.0)
    assert np.sqrt((u ** 2).sum(axis=1).mean()) == pytest.approx(2.0, rel=0.1)


# --------------------------------------------------------------------------- in the solver
#: Axisymmetric rings at the emitter's radius (decision 6, before decision 18's irregularity).
REGULAR = dict(ring_radius=1.0, tilt=0.0, offset=0.0, lobes=0.0)


def _scene(**overrides):
    return load_preset("default").with_changes(overrides=overrides, seed=5)


@pytest.mark.parametrize("stage,key", [("surface_cooling", "surface_cooling"), ("entrainment", "entrainment"),
                                       ("puffing", "puffing"), ("curl_noise", "curl_noise")])
def test_a_stage_switched_off_is_not_run_and_on_changes_the_flame(stage, key):
    off = Simulation(_scene(**{key: 0.0}), threads=1).run(60)
    assert stage not in off.stages_run
    on = Simulation(_scene(**{key: 0.5 if key != "surface_cooling" else 20.0}), threads=1).run(60)
    assert stage in on.stages_run
    assert on.stats.emitted == off.stats.emitted, "the stage draws from its own random stream"
    assert not np.array_equal(on.state.T if key == "surface_cooling" else on.state.x[:50],
                              off.state.T if key == "surface_cooling" else off.state.x[:50])


def test_thesis_preset_runs_no_stage_beyond_the_thesis():
    sim = Simulation(load_preset("thesis"), threads=1, warmup=False)
    extra = {"surface_cooling", "entrainment", "puffing", "curl_noise"}
    assert extra <= set(STAGES) and not extra & set(sim.stages_run)
    assert sim.params["time_scale"] == 1.0 and sim.params["dt"] == 0.001


def test_time_scale_is_a_change_of_time_unit_only():
    # the same equations in a time unit 10 times longer: the same flame, 10 times slower
    slow = Simulation(_scene(time_scale=10.0, surface_cooling=0.0, entrainment=0.0), threads=1).run(150)
    fast = Simulation(_scene(time_scale=1.0, surface_cooling=0.0, entrainment=0.0), threads=1).run(150)
    assert slow.time == pytest.approx(10 * fast.time)
    for key, power in TIME_POWERS.items():
        assert slow.params[key] == pytest.approx(fast.params[key] * 10.0 ** power), key
    assert slow.state.n == fast.state.n
    # rounding differs (v / 10 * (10 dt)), so positions agree closely, not bit for bit
    assert np.abs(slow.state.x - fast.state.x).max() < 1e-6
    assert np.allclose(slow.state.v * 10, fast.state.v, atol=1e-5)
    assert to_time_scale({"dt": 0.002, "floor": True}, 10.0, inverse=True) == {"dt": 0.0002, "floor": True}


def test_explicit_values_are_taken_in_seconds():
    r = Scene().with_changes(overrides={"dt": 0.004, "cooling_rate": 500.0}).resolve()
    assert r["dt"] == 0.004 and r["cooling_rate"] == 500.0 and r.source["dt"] == "override"
    assert r["emit_speed"] == pytest.approx(1.0), "a default, converted: 10 m/s in the thesis's time"


def test_largest_dt_stays_finite_and_within_the_temperature_bounds():
    # the declared upper bound of dt, 5 times the default (CFL well above 1)
    sim = Simulation(_scene(dt=0.05, puffing=1.0, curl_noise=0.5), threads=1).run(40)
    r = sim.report()
    assert r["finite"] and sim.state.n > 0
    assert sim.params["burnout_temperature"] <= sim.state.T.min() and sim.state.T.max() <= 1000.0 + 1e-9
    default = Simulation(_scene(), threads=1)
    default.run(int(round(1.2 / default.dt)))
    v = np.linalg.norm(default.state.v[: default.state.n], axis=1)
    # (the report's cfl_max also holds the start-up's density projection, about 1-2)
    # the stated bound: 0.6 (docs/look.md, decision 2; the default flame: 0.49-0.51)
    assert v.max() * default.dt / default.h < 0.6 < r["cfl_max"], "the default step keeps CFL under 0.6"


@pytest.mark.parametrize("exponent", [1.0, 2.0])
def test_the_luminous_core_follows_its_profile_at_emission(exponent):
    """Emitted particles are born at T0 - c (T0 - T_min) (r/R)^p: hottest at the centre, the
    rim c of the way down to T_min, and the profile's power p in between."""
    scene = load_preset("default").with_changes(overrides={"core_profile": 0.8, "core_exponent": exponent,
                                                           "emission_pattern": "random"})
    sim = Simulation(scene, threads=1, warmup=False)
    sim._emission()
    p, s = sim.params, sim.state
    r = np.hypot(s.x[: s.n, 0], s.x[: s.n, 2]) / p["emitter_radius"]
    drop = (p["emit_temperature"] - s.T[: s.n]) / (p["emit_temperature"] - p["burnout_temperature"])
    assert s.n > 3
    np.testing.assert_allclose(drop, 0.8 * r ** exponent, rtol=1e-12, atol=1e-12)
    assert fire.core_temperature(1.0, 1000.0, 650.0, 0.8, exponent) == pytest.approx(1000.0 - 0.8 * 350.0)
    assert fire.core_temperature(0.5, 1000.0, 650.0, 0.8, exponent) == pytest.approx(1000.0 - 0.8 * 350.0 * 0.5 ** exponent)


def test_the_mapper_puffs_as_turbulence_squared():
    # decision 17 of docs/look.md: calm at 0.1 (1% of the full circulation), full at 1
    from flamecli.config.presets import load_preset

    scene = load_preset("default")
    gain = scene.resolve()["puffing_gain"]
    for t in (0.0, 0.1, 0.5, 1.0):
        params = scene.with_changes(knobs={"turbulence": t}).resolve()
        assert params["puffing"] == pytest.approx(t * t * gain), t


def test_the_mapper_mixes_at_the_surface_above_the_knobs_middle():
    # decision 21 of docs/look.md: no surface cooling up to turbulence 0.5, full at 1, in
    # seconds at the scene's time scale (the gain is a rate, converted like cooling_rate)
    from flamecli.config.presets import load_preset
    from flamecli.config.scene import core_space

    scene = load_preset("default")
    params = scene.resolve()
    gain = params["surface_cooling_gain"]
    assert gain == pytest.approx(core_space()["surface_cooling_gain"].default / params["time_scale"])
    for t, share in ((0.0, 0.0), (0.5, 0.0), (0.75, 0.5), (1.0, 1.0)):
        params = scene.with_changes(knobs={"turbulence": t}).resolve()
        assert params["surface_cooling"] == pytest.approx(share * gain), t
    assert scene.with_changes(knobs={"turbulence": 1.0}, overrides={"surface_cooling_gain": 4.0}).resolve()[
        "surface_cooling"] == pytest.approx(4.0)  # typed in seconds


def test_the_mapper_turns_the_turbulent_inflow_towards_the_axis_above_the_knobs_middle():
    # decision 23 of docs/look.md: entrainment_axial as declared up to turbulence 0.5,
    # entrainment_axial_turbulent at 1, linear between; an explicit share wins at any knob
    from flamecli.config.presets import load_preset
    from flamecli.config.scene import core_space

    scene = load_preset("default")
    calm = core_space()["entrainment_axial"].default
    full = core_space()["entrainment_axial_turbulent"].default
    assert calm < full
    for t, share in ((0.0, 0.0), (0.5, 0.0), (0.75, 0.5), (1.0, 1.0)):
        params = scene.with_changes(knobs={"turbulence": t}).resolve()
        assert params["entrainment_axial"] == pytest.approx(calm + share * (full - calm)), t
    at_one = scene.with_changes(knobs={"turbulence": 1.0}, overrides={"entrainment_axial_turbulent": 0.2}).resolve()
    assert at_one["entrainment_axial"] == pytest.approx(0.2)
    typed = scene.with_changes(knobs={"turbulence": 1.0}, overrides={"entrainment_axial": 0.3}).resolve()
    assert typed["entrainment_axial"] == pytest.approx(0.3)


def test_the_ambient_flows_never_carry_gas_through_the_floor():
    # every knob at 1: the strongest rings, tilted, shed at the emitter (the stress harness
    # found 21-55 particles below the floor before the flows stopped at it)
    scene = load_preset("default").with_changes(knobs=dict(volume=1.0, height=1.0, spread=1.0, turbulence=1.0),
                                                 overrides={"resolution": 1.0}, seed=0)
    sim = Simulation(scene, threads=1)
    lowest = []
    for _ in range(100):
        sim.step()
        lowest.append(float(sim.state.x[:, 1].min()))
    assert min(lowest) >= 0.0
