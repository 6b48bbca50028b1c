"""Render-side functions rewritten for speed (issue 14, docs/speed.md) against their previous
forms, bit for bit: each ``*_before`` below is the function as it was before the rewrite."""
from __future__ import annotations

import math

import numba as nb
import numpy as np
import pytest

from flamecli.render import volume


# --------------------------------------------------------------------------- adaptive radii
def adaptive_radii_before(positions, radius, neighbours=0, max_scale=1.0):
    """flamecli/render/volume.py's adaptive_radii at 30a8d73: one tree query for every particle."""
    from scipy.spatial import cKDTree

    x = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    radii = np.full(len(x), float(radius))
    if neighbours <= 1 or max_scale <= 1.0 or len(x) < 2:
        return radii
    k = min(int(neighbours), len(x))
    d, _ = cKDTree(x).query(x, k=[k])
    return np.clip(d[:, 0], radius, radius * max_scale)


def _flame_like(n, seed):
    """A dense base and a stretched, sparse column above it, with a few strays."""
    rng = np.random.default_rng(seed)
    base = rng.normal(0.0, 0.08, (n // 2, 3))
    column = rng.normal(0.0, 0.12, (n - n // 2, 3)) * np.array([1.0, 6.0, 1.0]) + np.array([0.0, 0.8, 0.0])
    x = np.concatenate([base, column])
    x[:3] += np.array([[5.0, 0.0, 0.0], [0.0, 9.0, 0.0], [0.0, 0.0, -4.0]])  # strays
    return x


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("neighbours,max_scale", [(12, 1.5), (24, 2.5), (2, 10.0), (12, 1.0), (0, 1.5)])
def test_adaptive_radii_equal_previous(seed, neighbours, max_scale):
    x = _flame_like(1500, seed)
    for radius in (0.02, 0.14, 0.5):
        got = volume.adaptive_radii(x, radius, neighbours, max_scale)
        np.testing.assert_array_equal(got, adaptive_radii_before(x, radius, neighbours, max_scale))


def test_adaptive_radii_edge_cases_equal_previous():
    rng = np.random.default_rng(5)
    lattice = np.stack(np.meshgrid(*[np.arange(8) * 0.05] * 3, indexing="ij"), -1).reshape(-1, 3)
    cases = [
        lattice,  # exact distances on the radius: ties at the boundary
        np.concatenate([lattice, lattice[:40]]),  # coincident points
        rng.random((30, 3)),  # fewer points than neighbours
        np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
        np.array([[0.0, 0.0, 0.0], [1e12, 0.0, 0.0], [0.1, 0.0, 0.0]]),  # far-flung: no grid
        rng.random((500, 3)) * np.array([1e-3, 1.0, 1e-3]),  # a thin line
    ]
    for x in cases:
        for radius in (0.05, 0.1, 0.0500001, 0.3):
            for neighbours in (3, 12, 40):
                got = volume.adaptive_radii(x, radius, neighbours, 1.5)
                np.testing.assert_array_equal(got, adaptive_radii_before(x, radius, neighbours, 1.5))


# --------------------------------------------------------------------------- occupancy maps
def corner_occupancy_before(filled):
    """flamecli/render/volume.py's corner_occupancy at 30a8d73 (NumPy's shifted copies)."""
    m = filled.copy()
    for axis in range(3):
        shifted = np.zeros_like(m)
        src = [slice(None)] * 3
        dst = [slice(None)] * 3
        src[axis] = slice(1, None)
        dst[axis] = slice(0, -1)
        shifted[tuple(dst)] = m[tuple(src)]
        m |= shifted
    return m.astype(np.uint8)


def block_occupancy_before(filled, block=volume.BLOCK):
    """flamecli/render/volume.py's block_occupancy at 30a8d73."""
    m = corner_occupancy_before(filled)
    pads = [(0, (-s) % block) for s in m.shape]
    m = np.pad(m, pads)
    nz, ny, nx = (s // block for s in m.shape)
    return m.reshape(nz, block, ny, block, nx, block).any(axis=(1, 3, 5)).astype(np.uint8)


@pytest.mark.parametrize("shape", [(0, 3, 0), (4, 0, 2), (1, 1, 1), (2, 3, 5), (9, 8, 7), (17, 33, 12), (49, 151, 49)])
@pytest.mark.parametrize("density", [0.0, 0.002, 0.05, 0.5, 1.0])
def test_occupancy_maps_equal_previous(shape, density):
    rng = np.random.default_rng(sum(shape))
    filled = rng.random(shape) < density
    corners = volume.corner_occupancy(filled)
    assert corners.dtype == np.uint8
    np.testing.assert_array_equal(corners, corner_occupancy_before(filled))
    for block in (1, 2, volume.BLOCK, 5):
        blocks = volume.block_occupancy(filled, block)
        assert blocks.dtype == np.uint8
        np.testing.assert_array_equal(blocks, block_occupancy_before(filled, block))
    # a strided view (as the ray marcher passes its padded volume's density > 0)
    padded = np.pad(rng.random(shape + (2,)) * (rng.random(shape + (2,)) < density), ((1, 1),) * 3 + ((0, 0),))
    view = padded[..., 0] > 0
    np.testing.assert_array_equal(volume.block_occupancy(view), block_occupancy_before(view))
    np.testing.assert_array_equal(volume.corner_occupancy(view), corner_occupancy_before(view))


# --------------------------------------------------------------------------- the splat
def splat_before(grid, x, T, *, support_radius, particle_mass, rest_density, t_cool, t_hot, radii, weights):
    """splat_particles's volume at 30a8d73: the kernel (unchanged since) into two arrays, then
    np.stack (the current form fills the Volume's interleaved array through two views)."""
    t = np.clip((T - t_cool) / (t_hot - t_cool), 0.0, 1.0)
    nx, ny, nz = grid.shape
    rho = np.zeros((nz, ny, nx), np.float32)
    rhot = np.zeros((nz, ny, nx), np.float32)
    volume._splat(x, t, grid.lo, grid.voxel, nx, ny, nz, radii, weights * float(particle_mass / rest_density),
                  rho, rhot)
    return np.stack([rho, rhot], axis=-1)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("voxel_over_h", [0.1, 0.29, 0.5, 1.3])
def test_splat_equal_previous(seed, voxel_over_h):
    rng = np.random.default_rng(seed)
    n = 600
    x = _flame_like(n, seed) * 0.5
    x[::7] = np.round(x[::7] / 0.01) * 0.01  # some on voxel centres and faces
    T = rng.uniform(500.0, 1300.0, n)
    h = 0.06
    grid = volume.VolumeGrid.fit(x[5:], h, voxel_over_h * h, margin=0.05)  # a few particles off the grid
    radii = volume.adaptive_radii(x, h, 12, 1.5)
    share = rng.uniform(0.1, 1.0, n)
    kw = dict(support_radius=h, particle_mass=0.02, rest_density=1.3, t_cool=650.0, t_hot=1000.0,
              radii=radii, weights=share)
    vol = volume.splat_particles(grid, x, T, **kw)
    assert vol.data.dtype == np.float32 and vol.data.flags.c_contiguous
    assert vol.data[..., 0].max() > 0
    np.testing.assert_array_equal(vol.data, splat_before(grid, x, T, **kw))


# --------------------------------------------------------------------------- the particle look's discs
@nb.njit(cache=False)
def _draw_discs_before(image, row, col, rad, weight):  # pragma: no cover - compiled
    """flamecli/render/look_particles.py's _draw_discs at 30a8d73."""
    H, W = image.shape
    for p in range(len(row)):
        r0, c0, rp = row[p], col[p], rad[p]
        i0, i1 = max(int(math.floor(r0 - rp)), 0), min(int(math.ceil(r0 + rp)), H - 1)
        inv = 1.0 / (rp * rp)
        for i in range(i0, i1 + 1):
            di2 = (i - r0) ** 2
            rest = rp * rp - di2
            if rest < 0.0:
                continue
            half = math.sqrt(rest)
            j0, j1 = max(int(math.floor(c0 - half)), 0), min(int(math.ceil(c0 + half)), W - 1)
            for j in range(j0, j1 + 1):
                q2 = (di2 + (j - c0) ** 2) * inv
                if q2 <= 1.0:
                    t = 1.0 - q2
                    image[i, j] += weight[p] * (t * t * t * math.sqrt(t))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_draw_discs_equal_previous(seed):
    from flamecli.render.look_particles import _draw_discs

    rng = np.random.default_rng(seed)
    H, W = 97, 61
    n = 800
    row = rng.uniform(-10.0, H + 10.0, n)
    col = rng.uniform(-10.0, W + 10.0, n)
    row[::9] = np.round(row[::9])  # centres on pixels: q^2 exactly 1 on the disc's edge
    col[::9] = np.round(col[::9])
    rad = rng.uniform(0.2, 14.0, n)
    rad[::11] = rng.integers(1, 6, len(rad[::11]))
    weight = rng.uniform(0.0, 2.0, n)
    weight[::13] = 0.0
    row[:4], col[:4], rad[:4] = [5.0, 5.0, -3.0, 30.0], [-6.0, W + 6.0, 20.0, 20.0], 2.0  # chords off the image
    a = np.zeros((H, W))
    b = np.zeros((H, W))
    _draw_discs(a, row, col, rad, weight)
    _draw_discs_before(b, row, col, rad, weight)
    assert a.max() > 0
    np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------- the render's helper thread
class _InlineExecutor:
    """A stand-in for run_render's helper thread that runs each job at once, in the caller's
    order (as the serial code did before 30a8d73's successor moved them to the thread)."""

    def __init__(self, *args, **kwargs):
        pass

    def submit(self, fn, *args):
        from concurrent.futures import Future

        job = Future()
        try:
            job.set_result(fn(*args))
        except BaseException as exc:  # pragma: no cover - only when a job fails
            job.set_exception(exc)
        return job

    def shutdown(self, wait=True, cancel_futures=False):
        pass


def test_render_with_helper_thread_writes_what_the_serial_order_did(tmp_path, monkeypatch):
    """run_render writes the PNGs, particles.npz and the look meter on a helper thread: the same
    frames, the same arrays and the same look as with every job run at once in order; the
    manifest's frame look is look_of_frames of the written frames."""
    from test_render import _render

    import flamecli.render.run as run
    from flamecli.render.look import look_of_folder

    threaded = _render(tmp_path / "threaded", steps=60, every=3)
    monkeypatch.setattr(run, "ThreadPoolExecutor", _InlineExecutor)
    inline = _render(tmp_path / "inline", steps=60, every=3)
    assert len(threaded["frames"]) == 20
    assert threaded["look"] == inline["look"]
    look = dict(threaded["look"])
    look.pop("particles")
    assert look == look_of_folder(tmp_path / "threaded")
    for f in threaded["frames"]:
        assert (tmp_path / "threaded" / f["file"]).read_bytes() == (tmp_path / "inline" / f["file"]).read_bytes()
    a, b = np.load(tmp_path / "threaded" / "particles.npz"), np.load(tmp_path / "inline" / "particles.npz")
    assert a.files == b.files
    for key in a.files:
        np.testing.assert_array_equal(a[key], b[key])


def test_particles_npz_holds_the_snapshots(tmp_path):
    import io

    from flamecli.render.look_particles import particles_npz

    rng = np.random.default_rng(0)
    snaps = [rng.random((n, 3)).astype(np.float32) for n in (5, 0, 9)]
    temps = [rng.random(len(x)) * 1000 for x in snaps]
    radii = [rng.random(len(x)) for x in snaps]
    shares = [rng.random(len(x)) for x in snaps]
    b = np.load(io.BytesIO(particles_npz(snaps, temps, 700.0, 0.1, (650.0, 1000.0), radii, shares)))
    assert b.files == ["x", "T", "offsets", "visible_temperature", "support_radius", "radiance", "radius", "share"]
    np.testing.assert_array_equal(b["offsets"], [0, 5, 5, 14])
    np.testing.assert_array_equal(b["x"], np.concatenate(snaps))
    for key, parts in (("T", temps), ("radius", radii), ("share", shares)):
        np.testing.assert_array_equal(b[key], np.concatenate(parts).astype(np.float32))
    assert float(b["visible_temperature"]) == 700.0 and float(b["support_radius"]) == 0.1
    np.testing.assert_array_equal(b["radiance"], [650.0, 1000.0])
