"""Exports for artists' tools (issue 18): every file is read back by an independent reader.

EXR with OpenEXR, VDB with tinyvdb, PLY with plyfile; motion vectors against a volume moved by
a known amount.  The real-client check (Blender) is in test_export_blender.py.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest

from flamecli.export import ExportContext, check_available, make_exporters, parse_exports, parse_formats
from flamecli.export.vdb import FloatGrid, volume_grids, write_vdb
from flamecli.config.params import BadInput
from flamecli.render import Camera, Transfer, fit_camera
from flamecli.render.colour import ramp_from_stops
from flamecli.render.synthetic import FLAME_SUPPORT_RADIUS, flame_cloud, hot_sphere
from flamecli.render.volume import Volume, VolumeGrid, splat_particles
from flamecli_plugins.renderers.raymarch import RaymarchRenderer

SPLAT = dict(support_radius=FLAME_SUPPORT_RADIUS, particle_mass=0.001, rest_density=1.0)


def _flame_volume(x=None, T=None, grid=None, voxel_fraction=4):
    if x is None:
        x, T = flame_cloud(1250, seed=1)
    grid = grid or VolumeGrid.fit(x, FLAME_SUPPORT_RADIUS, FLAME_SUPPORT_RADIUS / voxel_fraction)
    return splat_particles(grid, x, T, t_cool=650.0, t_hot=1000.0, **SPLAT)


def _tinyvdb_grids(path):
    tinyvdb = pytest.importorskip("tinyvdb")
    f = tinyvdb.open(str(path))
    f.read_grids()
    return {f.grid(i).name: f.grid(i) for i in range(f.grid_count)}


def _sparse(grid):
    sp = grid.to_sparse()
    coords = np.frombuffer(sp["coords"], dtype=np.int32).reshape(-1, 3)
    values = np.frombuffer(sp["values"], dtype=np.float32)
    return coords, values


def _leaf_nodes(grid):
    tree = grid.tree
    return [tree.node(i) for i in range(tree.num_nodes) if tree.node(i).type == "leaf"]


# --------------------------------------------------------------------------- options
def test_parse_formats_and_exports():
    assert parse_formats(None) == ["png"]
    assert parse_formats("png,exr") == ["png", "exr"]
    assert parse_formats("EXR") == ["exr"]
    assert parse_exports("vdb,ply") == ["vdb", "ply"]
    assert parse_exports(None) == []
    for bad in ("tiff", "png,png"):
        with pytest.raises(BadInput, match="--format"):
            parse_formats(bad)
    with pytest.raises(BadInput, match="allowed: vdb, ply"):
        parse_exports("obj")


@pytest.mark.parametrize("name, module, extra", [("exr", "OpenEXR", "exr"), ("ply", "plyfile", "ply")])
def test_a_missing_library_names_the_extra(monkeypatch, name, module, extra):
    monkeypatch.setitem(sys.modules, module, None)  # import now raises ImportError
    with pytest.raises(BadInput, match=rf"pip install 'flamecli\[{extra}\]'"):
        check_available(name)
    with pytest.raises(BadInput, match=module):
        make_exporters([name])


def test_every_registered_exporter_implements_the_interface():
    from flamecli.export import EXPORTERS, FrameExporter

    for name, exporter in zip(EXPORTERS, make_exporters(list(EXPORTERS))):
        assert isinstance(exporter, FrameExporter) and exporter.name == name
        assert EXPORTERS[name].extra is None or EXPORTERS[name].option in ("--format", "--export")


# --------------------------------------------------------------------------- VDB
def test_vdb_small_volume_reads_back_voxel_for_voxel(tmp_path):
    # a small ball: fewer than 64 leaves per internal node, where every tinyvdb accessor works
    vol = hot_sphere(radius=0.3, voxel=0.05, centre=(0.2, 1.0, -0.1))
    grids = volume_grids(vol, 650.0, 1000.0)
    for compression in ("zip", "none"):
        path = write_vdb(tmp_path / f"ball_{compression}.vdb", grids, vol.grid.voxel,
                         vol.grid.lo + 0.5 * vol.grid.voxel, compression)
        read = _tinyvdb_grids(path)
        assert sorted(read) == ["density", "flame", "temperature"]
        rho = vol.data[..., 0]  # [z, y, x]
        nonzero = np.argwhere(rho > 0)[:, ::-1]  # as (x, y, z)
        for name, grid in read.items():
            assert grid.type_name == "Tree_float_5_4_3"
            assert grid.active_voxel_count() == len(nonzero)
            xf = grid.transform
            assert xf["voxel_size"] == pytest.approx((vol.grid.voxel,) * 3)
            assert xf["translation"] == pytest.approx(tuple(vol.grid.lo + 0.5 * vol.grid.voxel))
            coords, values = _sparse(grid)
            order = np.lexsort(coords.T[::-1])
            coords, values = coords[order], values[order]
            expected_order = np.lexsort(nonzero.T[::-1])
            np.testing.assert_array_equal(coords, nonzero[expected_order])
            x, y, z = coords.T
            if name == "density":
                expected = rho[z, y, x]
            else:
                t = np.clip(vol.data[z, y, x, 1] / rho[z, y, x], 0, 1)
                expected = t if name == "flame" else 650.0 + 350.0 * t
            np.testing.assert_allclose(values, expected.astype(np.float32), rtol=1e-6, atol=0)
        assert read["density"].metadata["class"] == "fog volume"


def test_vdb_flame_volume_every_leaf_and_value(tmp_path):
    # a flame-sized grid: hundreds of leaves.  tinyvdb 0.9's grid-level accessors (to_sparse,
    # active_voxel_count) stop after 64 leaves under one internal node (as much for files it
    # writes itself), so count and values are checked leaf by leaf through its tree nodes.
    vol = _flame_volume()
    grids = volume_grids(vol, 650.0, 1000.0)
    path = write_vdb(tmp_path / "flame.vdb", grids, vol.grid.voxel, vol.grid.lo + 0.5 * vol.grid.voxel)
    read = _tinyvdb_grids(path)
    rho = vol.data[..., 0]
    n = int((rho > 0).sum())
    assert len(_leaf_nodes(read["density"])) > 64  # more than tinyvdb's grid-level view shows
    assert read["density"].active_voxel_count() < n  # (the limitation worked around here)
    for name, ours in zip(("density", "temperature", "flame"), grids):
        leaves = _leaf_nodes(read[name])
        assert sum(leaf.active_voxel_count for leaf in leaves) == n
        stored = np.concatenate([np.frombuffer(leaf.data, dtype=np.float32) for leaf in leaves])
        stored = np.sort(stored[stored != 0])
        np.testing.assert_array_equal(stored, np.sort(ours.values[ours.active & (ours.values != 0)]))
    density = np.sort(np.concatenate([np.frombuffer(leaf.data, dtype=np.float32)
                                      for leaf in _leaf_nodes(read["density"])]))
    np.testing.assert_array_equal(density[density > 0], np.sort(rho[rho > 0]))


def test_vdb_velocity_grid_is_a_vector_grid_of_the_splatted_velocities(tmp_path):
    from flamecli.export.motion import voxel_velocity

    x, T = flame_cloud(500, seed=3)
    vol = _flame_volume(x, T)
    v = np.random.default_rng(1).normal(size=x.shape)
    grids = volume_grids(vol, 650.0, 1000.0)
    velocity = voxel_velocity(vol.grid, x, v, SPLAT).transpose(2, 1, 0, 3)  # [x, y, z, 3]
    grids.append(FloatGrid("velocity", velocity, grids[0].active))
    path = write_vdb(tmp_path / "v.vdb", grids, vol.grid.voxel, (0, 0, 0))
    read = _tinyvdb_grids(path)["velocity"]
    assert read.type_name == "Tree_vec3s_5_4_3"
    leaves = _leaf_nodes(read)
    assert sum(leaf.active_voxel_count for leaf in leaves) == int(grids[0].active.sum())
    stored = np.concatenate([np.frombuffer(leaf.data, dtype=np.float32) for leaf in leaves]).reshape(-1, 3)
    stored = stored[np.any(stored != 0, axis=1)]
    expected = velocity[grids[0].active].astype(np.float32)
    np.testing.assert_array_equal(np.sort(stored, axis=0), np.sort(expected, axis=0))
    # a uniform particle velocity is every voxel's velocity
    uniform = voxel_velocity(vol.grid, x, np.tile([0.5, -2.0, 1.25], (len(x), 1)), SPLAT)
    inside = uniform[vol.data[..., 0] > 0]
    np.testing.assert_allclose(inside, np.broadcast_to([0.5, -2.0, 1.25], inside.shape), rtol=1e-5)


def test_vdb_file_is_deterministic_and_zip_is_smaller(tmp_path):
    vol = _flame_volume()
    grids = volume_grids(vol, 650.0, 1000.0)
    a = write_vdb(tmp_path / "a.vdb", grids, vol.grid.voxel, (0, 0, 0)).read_bytes()
    b = write_vdb(tmp_path / "b.vdb", grids, vol.grid.voxel, (0, 0, 0)).read_bytes()
    raw = write_vdb(tmp_path / "c.vdb", grids, vol.grid.voxel, (0, 0, 0), "none").read_bytes()
    assert a == b
    assert len(a) < len(raw)


def test_vdb_grid_shape_checks():
    with pytest.raises(ValueError, match="same 3-D shape"):
        FloatGrid("density", np.zeros((2, 2, 2)), np.zeros((2, 2, 3), bool))
    with pytest.raises(ValueError, match="an axis of 3"):
        FloatGrid("velocity", np.zeros((2, 2, 2, 2)), np.zeros((2, 2, 2), bool))


# --------------------------------------------------------------------------- EXR
def test_exr_is_the_float_image_as_half(tmp_path):
    OpenEXR = pytest.importorskip("OpenEXR")
    from flamecli.export.exr import write_exr

    rng = np.random.default_rng(3)
    image = rng.random((24, 40, 4)).astype(np.float32)
    image[..., :3] *= image[..., 3:]  # premultiplied
    image[0, 0] = (1.5, 2.0, 0.25, 1.0)  # a highlight above 1 survives
    path = write_exr(tmp_path / "f.exr", image)
    with OpenEXR.File(str(path), separate_channels=True) as f:
        channels = f.channels()
        assert sorted(channels) == ["A", "B", "G", "R"]
        for c, name in enumerate("RGBA"):
            pixels = channels[name].pixels
            assert pixels.dtype == np.float16
            assert pixels.shape == (24, 40)
            np.testing.assert_array_equal(pixels, image[..., c].astype(np.float16))


# --------------------------------------------------------------------------- PLY
def test_ply_reads_back(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    from flamecli.export.ply import PROPERTIES, particle_array, write_ply

    class State:
        x = np.array([[0.0, 0.1, 0.2], [1.0, 1.5, -2.0]])
        v = np.array([[0.5, 2.0, 0.0], [-1.0, 0.0, 3.0]])
        T = np.array([1000.0, 700.0])
        rho = np.array([0.9, 1.1])

    class Sim:
        state = State()
        params = {"rest_density": 1.0}

    path = write_ply(tmp_path / "p.ply", particle_array(Sim()), ["units: m"])
    data = plyfile.PlyData.read(str(path))
    vertex = data["vertex"]
    assert vertex.count == 2
    assert [p.name for p in vertex.properties] == list(PROPERTIES)
    np.testing.assert_allclose(np.stack([vertex["x"], vertex["y"], vertex["z"]], 1), State.x, rtol=1e-7)
    np.testing.assert_allclose(np.stack([vertex["vx"], vertex["vy"], vertex["vz"]], 1), State.v, rtol=1e-7)
    np.testing.assert_allclose(vertex["temperature"], State.T)
    np.testing.assert_allclose(vertex["density"], State.rho, rtol=1e-7)
    assert not data.text and data.byte_order == "<"


# --------------------------------------------------------------------------- motion vectors
def _best_shift(a, b, reach=8):
    """Integer (dx, dy) that best moves image ``a`` onto ``b`` (least squares)."""
    best, arg = np.inf, (0, 0)
    for dy in range(-reach, reach + 1):
        for dx in range(-reach, reach + 1):
            err = np.sum((np.roll(np.roll(a, dy, axis=0), dx, axis=1) - b) ** 2)
            if err < best:
                best, arg = err, (dx, dy)
    return arg


#: ramps of our own (the built-ins' look may change): opaque throughout, and one whose opacity
#: multiplier rises with temperature (the motion vectors must weigh the gas the same way)
OPAQUE_RAMP = ramp_from_stops([[0.0, 0.8, 0.1, 0.0], [1.0, 1.0, 0.9, 0.6]], name="opaque")
FADING_RAMP = ramp_from_stops([[0.0, 0.8, 0.1, 0.0, 0.3], [1.0, 1.0, 0.9, 0.6, 1.0]], name="fading")


@pytest.mark.parametrize("ramp", [OPAQUE_RAMP, FADING_RAMP], ids=["opaque", "fading"])
@pytest.mark.parametrize("delta", [(0.12, 0.0, 0.0), (0.0, -0.09, 0.0), (0.07, 0.05, 0.3)])
def test_motion_vectors_of_a_translated_volume(delta, ramp):
    from flamecli.export.motion import decode, encode, render_motion, voxel_motion, voxel_velocity

    x, T = flame_cloud(600, seed=2)
    grid = VolumeGrid.fit(np.vstack([x, x + delta]), FLAME_SUPPORT_RADIUS, FLAME_SUPPORT_RADIUS / 3)
    size = (64, 96)
    cam = fit_camera(Camera(), grid.lo, grid.hi, size)
    transfer = Transfer(ramp, 3.0)
    engine = RaymarchRenderer()
    vol0 = _flame_volume(x, T, grid)
    vol1 = _flame_volume(x + delta, T, grid)
    dt = 0.04
    velocity = voxel_velocity(grid, x, np.tile(np.asarray(delta) / dt, (len(x), 1)), SPLAT)
    motion, alpha = render_motion(engine, vol0, cam, transfer, size,
                                  voxel_motion(grid, cam.view(size), velocity, dt))
    covered = alpha > 0.5
    assert covered.sum() > 200
    mean = motion[covered].mean(axis=0)
    # independent of our projection: the picture itself moved by about this much
    img0 = engine.render(vol0, cam, transfer, size)[..., 3]
    img1 = engine.render(vol1, cam, transfer, size)[..., 3]
    shift = np.array(_best_shift(img0, img1))
    assert np.all(np.abs(mean - shift) <= 1.0), (mean, shift)
    if delta[2] == 0:
        # across the picture plane every covered pixel moves alike (up to the perspective
        # across the flame's depth); towards the camera the picture grows instead
        assert np.all(np.abs(motion[covered] - mean) < 1.0)
    else:
        rows = np.nonzero(covered)[0]
        top = motion[covered][rows < np.median(rows)][:, 1].mean()
        bottom = motion[covered][rows > np.median(rows)][:, 1].mean()
        assert top < mean[1] < bottom  # it grows: the top moves up, the bottom down
    # the 8-bit encoding keeps it within a pixel
    scale = max(1.0, float(np.abs(motion).max()))
    back = decode(encode(motion, scale), scale)
    assert np.abs(back - motion).max() <= 0.5 * scale / 127 * (1 + 1e-5)  # half an 8-bit step


def test_motion_vectors_agree_between_the_renderers():
    """The gl renderer's vectors equal the ray marcher's (both weigh the gas as their picture)."""
    import os

    from flamecli.export.motion import render_motion, voxel_motion, voxel_velocity
    from flamecli.render import select

    probe = select.probe_gl()
    if not probe.ok:
        if os.environ.get("FLAMECLI_REQUIRE_GL") == "1":
            pytest.fail(f"no OpenGL context (FLAMECLI_REQUIRE_GL=1): {probe.reason}")
        pytest.skip("no OpenGL context")
    from flamecli_plugins.renderers.gl import GLRenderer

    x, T = flame_cloud(600, seed=2)
    delta = np.array([0.1, 0.06, 0.0])
    grid = VolumeGrid.fit(np.vstack([x, x + delta]), FLAME_SUPPORT_RADIUS, FLAME_SUPPORT_RADIUS / 3)
    size = (64, 96)
    cam = fit_camera(Camera(), grid.lo, grid.hi, size)
    transfer = Transfer(FADING_RAMP, 3.0)
    vol = _flame_volume(x, T, grid)
    velocity = voxel_velocity(grid, x, np.tile(delta / 0.04, (len(x), 1)), SPLAT)
    motion = voxel_motion(grid, cam.view(size), velocity, 0.04)
    gl = GLRenderer(platform=probe.platform)
    try:
        mv_gl, a_gl = render_motion(gl, vol, cam, transfer, size, motion)
    finally:
        gl.close()
    mv_rm, a_rm = render_motion(RaymarchRenderer(), vol, cam, transfer, size, motion)
    covered = (a_gl > 0.5) & (a_rm > 0.5)
    assert covered.sum() > 200
    assert np.abs(mv_gl[covered] - mv_rm[covered]).max() < 0.5


def test_exr_extra_channels_temperature_and_depth(tmp_path):
    OpenEXR = pytest.importorskip("OpenEXR")
    from flamecli.export import ExportContext
    from flamecli.export.exr import FAR, ExrExporter
    from types import SimpleNamespace

    from flamecli.render.synthetic import column

    # an upright column, hot (t = 1) at the top and cool at the bottom, seen from the front
    vol = column(radius=0.25, height=2.0, voxel=0.05)
    size = (48, 96)
    cam = fit_camera(Camera(elevation=0.0), vol.grid.content_lo, vol.grid.content_hi, size)
    transfer = Transfer(OPAQUE_RAMP, 3.0)
    engine = RaymarchRenderer()
    image = engine.render(vol, cam, transfer, size)
    ctx = ExportContext(out=tmp_path, n_frames=1, grid=vol.grid, camera=cam, size=size, engine=engine,
                        settings=SimpleNamespace(t_cool=650.0, t_hot=1000.0), transfer=transfer)
    (entry,) = ExrExporter(("temperature", "Z")).frame(0, {}, image, vol, ctx)
    assert entry["channels"] == ["R", "G", "B", "A", "temperature", "Z"]
    with OpenEXR.File(str(tmp_path / entry["file"]), separate_channels=True) as f:
        ch = f.channels()
        temperature, depth = ch["temperature"].pixels, ch["Z"].pixels
        assert temperature.dtype == depth.dtype == np.float32 and ch["R"].pixels.dtype == np.float16
    alpha = image[..., 3]
    shown = alpha > 0.5
    rows = np.nonzero(shown.any(axis=1))[0]
    top, bottom = rows[: len(rows) // 4], rows[-len(rows) // 4:]
    t_top = temperature[top][shown[top]].mean()
    t_bottom = temperature[bottom][shown[bottom]].mean()
    assert 650.0 <= t_bottom < 750.0 < 900.0 < t_top <= 1000.0
    # the depth lies between the column's front and its axis (the front is weighted most)
    distance = cam.distance  # the camera looks at the column's axis from the front, level
    assert np.all((depth[shown] > distance - 0.25 - 0.05) & (depth[shown] < distance + 0.05))
    transparent = alpha < 0.5 / 255
    assert np.all(depth[transparent] == FAR) and np.all(temperature[transparent] == 0)
