"""The picture's light and its reconstruction kernel (docs/look.md, decisions 11 and 12):
``render.exposure`` multiplies the emitted colour and not the opacity, so the hot core
saturates to yellow-white; ``render.kernel_scale`` widens the splat, conserving the gas."""
from __future__ import annotations

import numpy as np
import pytest

from flamecli.render import Camera, Transfer, fit_camera, to_srgb8
from flamecli.render.colour import blackbody_ramp
from flamecli.config.render import resolve_settings
from flamecli.render.synthetic import FLAME_SUPPORT_RADIUS, flame_cloud, hot_sphere
from flamecli.render.volume import VolumeGrid, splat_particles
from flamecli_plugins.renderers.raymarch import RaymarchRenderer

SIZE = (96, 96)


def _march(volume, transfer):
    cam = fit_camera(Camera(elevation=0.0), volume.grid.content_lo, volume.grid.content_hi, SIZE)
    return RaymarchRenderer(step=0.5).render(volume, cam, transfer, SIZE)


def test_exposure_scales_the_light_and_not_the_opacity():
    vol = hot_sphere(radius=0.5, voxel=0.05)
    ramp = blackbody_ramp()
    one, more = _march(vol, Transfer(ramp, 2.0)), _march(vol, Transfer(ramp, 2.0, exposure=2.5))
    np.testing.assert_allclose(more[..., 3], one[..., 3], rtol=1e-6, atol=1e-7)  # same alpha ...
    np.testing.assert_allclose(more[..., :3], 2.5 * one[..., :3], rtol=1e-5, atol=1e-7)  # ... 2.5x light
    np.testing.assert_array_equal(Transfer(ramp, 2.0).lut, ramp.lut)  # exposure 1: the ramp itself


def test_an_exposed_hot_core_saturates_to_yellow_white_and_the_rim_stays_red():
    vol = hot_sphere(radius=0.5, voxel=0.05)
    ramp = blackbody_ramp()
    h, w = SIZE[1], SIZE[0]
    plain = to_srgb8(_march(vol, Transfer(ramp, 8.0)))
    exposed = to_srgb8(_march(vol, Transfer(ramp, 8.0, exposure=2.5)))
    c0, c1 = plain[h // 2, w // 2].astype(int), exposed[h // 2, w // 2].astype(int)
    assert c1[0] == 255 and c1[1] == 255 and c1[1] > c0[1], (c0, c1)  # red and green saturate
    assert c1[2] < 255, c1  # blue lags: yellow-white, not white
    row = exposed[h // 2]
    lit = np.flatnonzero(row[:, 3] > 10)
    rim = row[lit[0] + 1].astype(int)
    assert rim[0] > rim[1] > rim[2], rim  # the cool rim stays red-orange


def test_more_light_makes_cooler_gas_visible():
    ramp = blackbody_ramp()
    t1, t25 = Transfer(ramp, 8.0).visible_fraction(), Transfer(ramp, 8.0, exposure=2.5).visible_fraction()
    assert 0.0 <= t25 < t1 == ramp.visible_fraction()  # at 2.5 the burnout gas is dim red, visible


@pytest.mark.parametrize("scale", [1.0, 1.3, 2.0])
def test_a_wider_render_kernel_conserves_the_gas_and_lowers_its_peak(scale):
    x, _ = flame_cloud(800, seed=4)
    h = FLAME_SUPPORT_RADIUS
    grid = VolumeGrid.fit(x, 2.0 * h, h / 4)  # room for the widest kernel
    kw = dict(particle_mass=0.001, rest_density=1.0, t_cool=650.0, t_hot=1000.0)
    base = splat_particles(grid, x, np.full(len(x), 900.0), support_radius=h, **kw)
    wide = splat_particles(grid, x, np.full(len(x), 900.0), support_radius=scale * h, **kw)
    mass = wide.data[..., 0].sum() * grid.voxel ** 3
    assert mass == pytest.approx(800 * 0.001, rel=0.02)
    if scale > 1:
        assert wide.data[..., 0].max() < base.data[..., 0].max()
        assert np.count_nonzero(wide.data[..., 0]) > np.count_nonzero(base.data[..., 0])


def test_render_settings_follow_the_kernel():
    rs = resolve_settings({"render.kernel_scale": 2.0}, {}, 0.2)
    assert rs.kernel_scale == 2.0 and rs.voxel_size == pytest.approx(0.2 * 2.0 / 4)
    defaults = resolve_settings({}, {}, 0.2)
    assert defaults.exposure == 2.5 and defaults.kernel_scale == 1.15
    from flamecli.config.params import BadInput

    with pytest.raises(BadInput, match="kernel_scale"):
        resolve_settings({"render.kernel_scale": 0.0}, {}, 0.2)


def test_the_glow_fades_to_nothing_at_burnout():
    """The blackbody ramp's opacity is the radiance above the burnout temperature: zero at the
    ramp's cool end, where a particle is removed (no blink), T^4-like above it."""
    from flamecli.render.colour import GAS_RANGE_K

    lut = blackbody_ramp().lut
    assert lut[0, 3] == 0.0 and lut[-1, 3] == pytest.approx(1.0)
    assert np.all(np.diff(lut[:, 3]) > 0)
    lo, hi = GAS_RANGE_K
    mid = 0.5 * (lo + hi)
    assert blackbody_ramp().at(0.5)[3] == pytest.approx((mid ** 4 - lo ** 4) / (hi ** 4 - lo ** 4), rel=1e-3)


# --------------------------------------------------------------------------- adaptive kernel
def _lattice(n: int, spacing: float) -> np.ndarray:
    g = np.arange(n) * spacing
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)


def test_the_adaptive_kernel_reaches_the_nth_nearest_particle_where_the_gas_is_sparse():
    from flamecli.render.volume import adaptive_radii

    a = 0.1
    x = _lattice(7, a)
    centre = int(np.flatnonzero(np.all(np.isclose(x, 3 * a), axis=1))[0])
    # around an inner lattice point: itself, 6 at a, 12 at sqrt(2) a, 8 at sqrt(3) a
    for neighbours, reach in [(7, a), (8, np.sqrt(2) * a), (19, np.sqrt(2) * a), (20, np.sqrt(3) * a)]:
        r = adaptive_radii(x, 0.5 * a, neighbours, max_scale=10.0)
        assert r[centre] == pytest.approx(reach), neighbours
    # where the kernel already holds them, it keeps its radius (the dense base is unchanged)
    r = adaptive_radii(x, 2.0 * a, 20, max_scale=10.0)
    assert r[centre] == 2.0 * a
    # a lone particle widens by at most max_scale; 0 neighbours: every radius the same
    lone = np.vstack([x, [[100.0, 100.0, 100.0]]])
    assert adaptive_radii(lone, 0.05, 24, max_scale=2.5)[-1] == pytest.approx(0.125)
    np.testing.assert_array_equal(adaptive_radii(lone, 0.05, 0, max_scale=2.5), np.full(len(lone), 0.05))


def test_adaptive_splats_conserve_the_gas_and_smooth_sparse_gas():
    from flamecli.render.volume import adaptive_radii

    h = FLAME_SUPPORT_RADIUS
    x = _lattice(6, 1.2 * h)  # sparse: 7 particles in a support radius
    T = np.full(len(x), 900.0)
    grid = VolumeGrid.fit(x, 2.5 * h, h / 4)
    kw = dict(support_radius=h, particle_mass=0.001, rest_density=1.0, t_cool=650.0, t_hot=1000.0)
    fixed = splat_particles(grid, x, T, **kw)
    radii = adaptive_radii(x, h, 24, 2.5)
    assert radii.min() > h
    wide = splat_particles(grid, x, T, radii=radii, **kw)
    for vol in (fixed, wide):
        assert vol.data[..., 0].sum() * grid.voxel ** 3 == pytest.approx(len(x) * 0.001, rel=0.02)
    # between the lattice points the fixed kernel leaves gaps; the adaptive one fills them
    inner = (slice(grid.shape[2] // 3, 2 * grid.shape[2] // 3),) * 3
    f, w = fixed.data[inner + (0,)], wide.data[inner + (0,)]
    assert w.std() / w.mean() < 0.5 * f.std() / f.mean()
    # radii equal to the support radius are the fixed kernel, bit for bit
    same = splat_particles(grid, x, T, radii=np.full(len(x), h), **kw)
    np.testing.assert_array_equal(same.data, fixed.data)


def test_a_wider_particle_disc_keeps_its_light():
    from flamecli.render.look_particles import particle_images

    cam = fit_camera(Camera(elevation=0.0), (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), SIZE)
    view = cam.view(SIZE)
    x = [np.zeros((1, 3))]
    narrow = particle_images(x, view, 0.1)[0]
    wide = particle_images(x, view, 0.1, radii=[np.array([0.25])])[0]
    assert wide.sum() == pytest.approx(narrow.sum(), rel=0.03)  # the same gas, spread wider
    assert wide.max() < 0.2 * narrow.max()


def test_the_camera_frames_faint_glow_as_the_splat_spreads_it():
    from flamecli.render.run import FRAME_GLOW, framed_gas

    rs = resolve_settings({}, {}, 0.2)  # t_cool 650 K, t_hot 1000 K
    transfer = Transfer(blackbody_ramp(), rs.opacity, rs.exposure)
    t_at = rs.t_cool + transfer.visible_fraction(FRAME_GLOW) * (rs.t_hot - rs.t_cool)
    T = np.array([t_at + 0.5, t_at + 0.5, t_at - 2.0, 999.0])
    spread = np.array([1.0, 2.0, 1.0, 2.5])
    t_vis = 1e9  # nothing counts as visible by temperature alone
    # at the threshold's temperature a full-size splat is framed, a splat twice as wide (a
    # quarter of the light at its centre) is not; cooler gas is not; the hottest gas always
    np.testing.assert_array_equal(framed_gas(T, spread, transfer, rs, t_vis), [True, False, False, True])
    # what the look meter counts as visible is always framed
    assert framed_gas(T, spread, transfer, rs, t_vis=t_at)[1]
