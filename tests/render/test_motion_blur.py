"""Motion blur (`render.shutter`, docs/look.md decision 15): each particle drawn as samples
along the path it travels while the shutter is open, centred on the frame's time, its gas
shared among them; at shutter 0 the picture is the instant's, bit for bit."""
from __future__ import annotations

import json

import numpy as np
import pytest

from flamecli.render import Camera, fit_camera
from flamecli.render.look_particles import particle_images
from flamecli.render.synthetic import FLAME_SUPPORT_RADIUS, flame_cloud
from flamecli.render.volume import MAX_MOTION_SAMPLES, VolumeGrid, motion_samples, splat_particles

H = FLAME_SUPPORT_RADIUS
KW = dict(support_radius=H, particle_mass=0.001, rest_density=1.0, t_cool=650.0, t_hot=1000.0)


def _moving(n=300, seed=5):
    x, _ = flame_cloud(n, seed=seed)
    rng = np.random.default_rng(seed)
    v = rng.normal(0.0, 2.0, (n, 3)) + [0.0, 8.0, 0.0]  # rising at 8 m/s, some swirl
    return x, v


def test_the_samples_lie_on_the_path_centred_on_the_frame_and_share_the_gas():
    x, v = _moving()
    r = np.full(len(x), H)
    tau = 1.0 / 60.0  # a 180-degree shutter at 30 fps
    xs, owner, share = motion_samples(x, v, r, tau)
    # each particle's shares sum to one: the light is conserved
    np.testing.assert_allclose(np.bincount(owner, share, len(x)), 1.0, rtol=1e-12)
    k = np.bincount(owner, minlength=len(x))
    np.testing.assert_allclose(share, 1.0 / k[owner])
    # the samples' centroid is the particle at the frame's time (the shutter centred on it) ...
    centroid = np.stack([np.bincount(owner, share * xs[:, a], len(x)) for a in range(3)], axis=1)
    np.testing.assert_allclose(centroid, x, atol=1e-12)
    # ... and they lie on its path x + v s tau, |s| < 1/2, evenly, spanning (K - 1) / K of it
    s = np.einsum("ij,ij->i", xs - x[owner], v[owner]) / (np.einsum("ij,ij->i", v, v)[owner] * tau)
    np.testing.assert_allclose(xs - x[owner], s[:, None] * v[owner] * tau, atol=1e-12)
    assert np.all(np.abs(s) < 0.5)
    span = np.array([np.ptp(s[owner == i]) for i in range(len(x))])
    np.testing.assert_allclose(span, (k - 1) / k, atol=1e-12)
    # no two samples of a particle farther apart than half its kernel radius (a smooth
    # streak), with no more samples than that needs
    gap = np.linalg.norm(v, axis=1) * tau / k
    assert np.all((gap <= 0.5 * H + 1e-12) | (k == MAX_MOTION_SAMPLES))
    many = k > 1
    assert many.mean() > 0.5 and (k == 1).any()  # the cloud's paths span both cases
    assert np.all(np.linalg.norm(v[many], axis=1) * tau / (k[many] - 1) > 0.5 * H - 1e-12)


def test_a_closed_shutter_is_the_instant():
    x, v = _moving()
    xs, owner, share = motion_samples(x, v, np.full(len(x), H), 0.0)
    np.testing.assert_array_equal(xs, x)
    np.testing.assert_array_equal(owner, np.arange(len(x)))
    np.testing.assert_array_equal(share, 1.0)
    grid = VolumeGrid.fit(x, 2 * H, H / 4)
    T = np.full(len(x), 900.0)
    np.testing.assert_array_equal(splat_particles(grid, xs, T[owner], weights=share, **KW).data,
                                  splat_particles(grid, x, T, **KW).data)


def test_the_blurred_splat_conserves_the_gas_and_stretches_it_along_the_motion():
    x = np.zeros((1, 3))
    v = np.array([[0.0, 30.0, 0.0]])  # 0.5 m in the shutter: several kernel radii
    tau = 1.0 / 60.0
    xs, owner, share = motion_samples(x, v, np.full(1, H), tau)
    assert len(xs) > 2
    grid = VolumeGrid.fit(np.array([[0.0, -0.4, 0.0], [0.0, 0.4, 0.0]]), 2 * H, H / 4)
    T = np.full(len(xs), 900.0)
    sharp = splat_particles(grid, x, T[:1], **KW).data[..., 0]
    blur = splat_particles(grid, xs, T, weights=share, **KW).data[..., 0]
    dv = grid.voxel ** 3
    assert blur.sum() * dv == pytest.approx(sharp.sum() * dv, rel=2e-3)  # the same gas (to the grid's quadrature)
    ys = grid.lo[1] + (np.arange(grid.shape[1]) + 0.5) * grid.voxel

    def spread(field):  # second moment along y and along x
        m = field.sum()
        py, px = field.sum(axis=(0, 2)), field.sum(axis=(0, 1))
        xs_ = grid.lo[0] + (np.arange(grid.shape[0]) + 0.5) * grid.voxel
        return (py * ys ** 2).sum() / m, (px * xs_ ** 2).sum() / m

    (sy, sx), (by, bx) = spread(sharp), spread(blur)
    k = len(xs)
    # K even samples over the path add its variance (v tau)^2 (1 - 1/K^2) / 12 along the motion,
    # nothing across it
    assert by - sy == pytest.approx((30.0 * tau) ** 2 * (1 - 1 / k ** 2) / 12, rel=0.02)
    assert bx == pytest.approx(sx, rel=1e-3)
    assert blur.max() < 0.5 * sharp.max()


def test_the_particle_silhouette_keeps_a_blurred_particles_light():
    size = (96, 96)
    cam = fit_camera(Camera(elevation=0.0), (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), size)
    view = cam.view(size)
    x, v = np.zeros((1, 3)), np.array([[0.0, 24.0, 0.0]])
    xs, owner, share = motion_samples(x, v, np.full(1, 0.1), 1.0 / 60.0)
    one = particle_images([x], view, 0.1)[0]
    blur = particle_images([xs], view, 0.1, weights=[share])[0]
    assert blur.sum() == pytest.approx(one.sum(), rel=0.02)
    rows = np.flatnonzero(blur.sum(axis=1) > 1e-9)
    assert np.ptp(rows) > 1.5 * np.ptp(np.flatnonzero(one.sum(axis=1) > 1e-9))  # drawn along the motion


@pytest.mark.slow
def test_a_render_blurs_by_the_shutter_and_records_the_shares(tmp_path):
    from click.testing import CliRunner

    from flamecli.cli.flame import main

    def render(name, shutter):
        out = tmp_path / name
        result = CliRunner().invoke(main, [
            "render", "--preset", "candle", "--resolution", "1", "--duration", "0.2", "--fps", "15",
            "--size", "64x96", "--renderer", "raymarch", "--preroll", "60", "--out", str(out), "--quiet",
            "--set", f"render.shutter={shutter}", "--json"])
        assert result.exit_code == 0, result.output
        return out

    sharp, blur = render("sharp", 0), render("blur", 1)
    a, b = np.load(sharp / "particles.npz"), np.load(blur / "particles.npz")
    assert len(b["x"]) > len(a["x"])  # the blur drew some particles as several samples
    # every frame's shares sum to its live particles
    live = [f["particles"] for f in json.loads((blur / "manifest.json").read_text())["frames"]]
    sums = [b["share"][b["offsets"][i]:b["offsets"][i + 1]].astype(np.float64).sum() for i in range(len(live))]
    np.testing.assert_allclose(sums, live, rtol=1e-5)
    np.testing.assert_allclose(a["share"], 1.0)
