"""``flame render --format exr --export vdb,ply --motion-vectors`` end to end (issue 18): what
run_render writes, read back by independent readers and checked against the picture and the
renderer's own volume; a missing library is a clear exit 2 before anything is simulated."""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from flamecli.config.params import BadInput
from flamecli.render.camera import Camera
from flamecli.render.run import run_render
from flamecli.render.colour import srgb_to_linear
from flamecli.render.synthetic import FakeSimulation, _State, flame_cloud
from flamecli.render.volume import VolumeGrid, adaptive_radii, splat_particles

#: a ramp of our own, opaque throughout: the tests do not follow the built-in ramps' look
RAMP = [[0.0, 0.8, 0.1, 0.0], [1.0, 1.0, 0.9, 0.6]]
TINY = dict(steps=3, every=1, preroll=2, size=(32, 48), renderer="raymarch", ramp=RAMP, fps=24.0, quiet=True)


def _render(out, sim=None, **kw):
    args = {**TINY, "out_dir": out, **kw}
    return run_render(lambda: sim if sim is not None else FakeSimulation(n=300), **args)


def _grid(manifest) -> VolumeGrid:
    g = manifest["render"]["grid"]
    return VolumeGrid(tuple(g["origin_m"]), g["voxel_m"], tuple(g["shape_xyz"]), tuple(g["content_lo_m"]),
                      tuple(g["content_hi_m"]))


def _frame_volume(manifest, frame, n=300, seed=0, period=200):
    """The renderer's volume of ``frame``, made again from FakeSimulation's particles at that
    step (kept as float32 between the passes, as run_render keeps them)."""
    step = frame["step"]
    x, T = flame_cloud(n, seed=seed + step, phase=step / period)
    s = manifest["render"]["settings"]
    p = manifest["params"]
    x = x.astype(np.float32).astype(np.float64)
    radius = 0.193 * s["kernel_scale"]
    return splat_particles(_grid(manifest), x, T.astype(np.float32).astype(np.float64), support_radius=radius,
                           particle_mass=p["particle_mass"], rest_density=p["rest_density"],
                           t_cool=s["t_cool"], t_hot=s["t_hot"],
                           radii=adaptive_radii(x, radius, s["kernel_neighbours"], s["kernel_max_scale"]))


def test_exr_vdb_ply_beside_the_frames_listed_in_the_manifest(tmp_path):
    OpenEXR = pytest.importorskip("OpenEXR")
    plyfile = pytest.importorskip("plyfile")
    tinyvdb = pytest.importorskip("tinyvdb")
    out = tmp_path / "r"
    m = _render(out, formats="png,exr", exports="vdb,ply")
    assert m["exports"]["formats"] == ["png", "exr"] and m["exports"]["exports"] == ["vdb", "ply"]
    assert len(m["frames"]) == 3
    for i, frame in enumerate(m["frames"]):
        files = {f["format"]: f for f in frame["files"]}
        assert sorted(files) == ["exr", "ply", "png", "vdb"]
        assert files["png"]["file"] == frame["file"] == f"frame_{i:05d}.png"
        assert files["exr"] == {**files["exr"], "file": f"frame_{i:05d}.exr", "channels": ["R", "G", "B", "A"]}
        assert files["vdb"]["channels"] == ["density", "temperature", "flame"]
        assert files["ply"]["channels"] == ["x", "y", "z", "vx", "vy", "vz", "temperature", "density"]
        for f in files.values():
            assert (out / f["file"]).is_file()

        # EXR: the PNG's picture, linear and premultiplied (within 8-bit rounding, unclipped)
        png = np.asarray(Image.open(out / frame["file"]).convert("RGBA"), dtype=np.float64)
        with OpenEXR.File(str(out / files["exr"]["file"]), separate_channels=True) as exr:
            ch = exr.channels()
            assert all(ch[c].pixels.dtype == np.float16 for c in "RGBA")
            rgba = np.stack([ch[c].pixels for c in "RGBA"], axis=-1).astype(np.float64)
        assert rgba.shape == (48, 32, 4)
        a8 = png[..., 3]
        # the PNG's alpha is the opacity, or the light where that is brighter (to_srgb8)
        luminous = np.clip(np.maximum(rgba[..., 3], rgba[..., :3].max(axis=-1)), 0, 1)
        assert np.all(np.abs(luminous - a8 / 255) <= 0.6 / 255 + 1e-3 * luminous)
        assert (a8 > 0).sum() > 50  # the flame is in the picture
        s = png[..., :3]
        lo = srgb_to_linear(np.maximum(s - 0.6, 0) / 255) * np.maximum(a8 - 0.6, 0)[..., None] / 255
        hi = srgb_to_linear(np.minimum(s + 0.6, 255) / 255) * np.minimum(a8 + 0.6, 255)[..., None] / 255
        unclipped = (s < 255) & (a8 > 0)[..., None]
        eps = 1e-3 * rgba[..., :3] + 1e-5  # half float
        c = rgba[..., :3]
        assert np.all(((c >= lo - eps) & (c <= hi + eps))[unclipped])
        # transparent in the PNG: alpha below half a step, and the light at most the
        # exposure times it (a flame's light may exceed its opacity: render.exposure)
        exposure = m["render"]["transfer"]["exposure"]
        assert exposure > 1 and np.all(np.abs(c[a8 == 0]) <= exposure * 0.6 / 255)

        # VDB: the renderer's own volume, grid by grid and voxel by voxel (tinyvdb, leaf by
        # leaf: its grid-level view stops at 64 leaves under one internal node)
        vol = _frame_volume(m, frame)
        rho = vol.data[..., 0]
        f = tinyvdb.open(str(out / files["vdb"]["file"]))
        f.read_grids()
        grids = {f.grid(k).name: f.grid(k) for k in range(f.grid_count)}
        assert sorted(grids) == ["density", "flame", "temperature"]
        assert grids["density"].transform["voxel_size"] == pytest.approx((m["render"]["grid"]["voxel_m"],) * 3)
        tree = grids["density"].tree
        leaves = [tree.node(k) for k in range(tree.num_nodes) if tree.node(k).type == "leaf"]
        active = sum(leaf.active_voxel_count for leaf in leaves)
        assert active == int((rho > 0).sum()) == files["vdb"]["active_voxels"]
        stored = np.concatenate([np.frombuffer(leaf.data, dtype=np.float32) for leaf in leaves])
        np.testing.assert_array_equal(np.sort(stored[stored > 0]), np.sort(rho[rho > 0]))

        # PLY: every particle of the frame
        vertex = plyfile.PlyData.read(str(out / files["ply"]["file"]))["vertex"]
        assert vertex.count == frame["particles"] == files["ply"]["particles"]
        x, T = flame_cloud(300, seed=frame["step"], phase=frame["step"] / 200)
        np.testing.assert_allclose(vertex["y"], x[:, 1], rtol=1e-6)
        np.testing.assert_allclose(vertex["temperature"], T, rtol=1e-6)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["exports"]["vdb"]["voxel_m"] == m["render"]["grid"]["voxel_m"]
    # a second render into the folder replaces every one of these files and leaves none behind
    _render(out, overwrite=False)
    assert sorted(p.suffix for p in out.iterdir() if p.name.startswith(("frame_", "volume_", "particles_"))) \
        == [".png"] * 3


def test_exr_only_writes_no_png_and_needs_png_for_a_flipbook(tmp_path):
    pytest.importorskip("OpenEXR")
    out = tmp_path / "exr"
    m = _render(out, formats="exr")
    assert [f["file"] for f in m["frames"]] == [f"frame_{i:05d}.exr" for i in range(3)]
    assert not list(out.glob("*.png"))
    with pytest.raises(BadInput, match="add png to --format"):
        _render(tmp_path / "x", formats="exr", flipbook="1x2")
    with pytest.raises(BadInput, match="--motion-vectors needs --flipbook"):
        _render(tmp_path / "y", motion_vectors=True)
    with pytest.raises(BadInput, match="need exr frames"):
        _render(tmp_path / "z", exr_channels="Z")
    # the extra channels, through run_render
    m = _render(tmp_path / "extra", formats="exr", exr_channels="temperature,Z")
    (entry,) = m["frames"][0]["files"]
    assert entry["channels"] == ["R", "G", "B", "A", "temperature", "Z"]
    assert entry["pixel_type"]["Z"] == "float" and "K" in entry["units"]["temperature"]


@pytest.mark.parametrize("option, module, extra", [("--format=exr", "OpenEXR", "exr"),
                                                   ("--export=ply", "plyfile", "ply")])
def test_missing_library_exits_2_naming_the_extra_before_simulating(tmp_path, monkeypatch, option, module,
                                                                    extra):
    from flamecli.cli.flame import main

    monkeypatch.setitem(sys.modules, module, None)  # as if not installed: import raises ImportError
    result = CliRunner().invoke(main, ["render", "--out", str(tmp_path / "o"), "--steps", "2", "--every", "1",
                                       "--size", "32x48", "--renderer", "raymarch", "--quiet", option])
    assert result.exit_code == 2, result.output
    assert f"pip install 'flamecli[{extra}]'" in result.output
    assert "Traceback" not in result.output
    assert not (tmp_path / "o").exists()  # checked before anything was simulated or written

    def never():
        raise AssertionError("the simulation was started")

    with pytest.raises(BadInput, match=rf"flamecli\[{extra}\]"):
        run_render(never, **{**TINY, "out_dir": tmp_path / "p"},
                   **({"formats": "exr"} if extra == "exr" else {"exports": "ply"}))


class TranslatingSim(FakeSimulation):
    """One fixed cloud moving at a constant velocity (the state has velocities)."""

    velocity = np.array([80.0, 50.0, 0.0])  # m/s: 0.16 m and 0.1 m a frame (2 ms), a few pixels

    def _update(self) -> None:
        if not hasattr(self, "_x0"):
            self._x0, self._T0 = flame_cloud(self._n, seed=7)
        self.state = _State(self._x0 + self.velocity * self.time, self._T0)
        self.state.v = np.tile(self.velocity, (self._n, 1))


def test_motion_vector_sheet_of_a_translating_flame(tmp_path):
    from flamecli.export.motion import decode, project

    out = tmp_path / "mv"
    sim = TranslatingSim(n=400)
    m = _render(out, sim=sim, steps=4, every=2, flipbook="2x1", motion_vectors=True, size=(40, 56))
    sidecar = json.loads((out / "flipbook.json").read_text())
    mv = sidecar["motion_vectors"]
    assert mv["image"] == "flipbook_motion.png" and "R = 128 + 127 * dx / scale_px" in mv["encoding"]
    assert m["exports"]["motion"]["scale_px"] == mv["scale_px"]
    sheet = np.asarray(Image.open(out / mv["image"]).convert("RGBA"))
    frames_png = np.asarray(Image.open(out / "flipbook.png").convert("RGBA"))
    assert sheet.shape == frames_png.shape == (56, 80, 4)
    # what a translation by v * (time to the next frame) does on screen, at the flame's centre
    cam = Camera(**{k: (tuple(v) if k == "target" else v) for k, v in m["render"]["camera"].items()})
    view = cam.view((40, 56))
    dt = m["frames"][1]["sim_time"] - m["frames"][0]["sim_time"]
    centre = np.asarray(cam.target)
    expected = (project(view, (centre + sim.velocity * dt)[None]) - project(view, centre[None]))[0]
    assert np.linalg.norm(expected) > 2.0  # a few pixels: a real test
    for tile in range(2):
        vectors = decode(sheet[:, 40 * tile:40 * (tile + 1)], mv["scale_px"])
        alpha = frames_png[:, 40 * tile:40 * (tile + 1), 3]
        covered = alpha > 128
        assert covered.sum() > 100
        assert np.all(np.abs(vectors[covered] - expected) < 1.0), (vectors[covered].mean(axis=0), expected)
        assert np.all(vectors[alpha == 0] == 0)  # no gas, no motion
    # independently of our projection: frame 1 is frame 0 moved by the vectors (to a pixel)
    a0, a1 = (np.asarray(Image.open(out / f["file"]))[..., 3].astype(float) for f in m["frames"][:2])
    best = min(((np.sum((np.roll(np.roll(a0, dy, 0), dx, 1) - a1) ** 2), (dx, dy))
                for dx in range(-8, 9) for dy in range(-8, 9)))[1]
    assert np.all(np.abs(np.array(best) - expected) <= 1.0), (best, expected)


def test_flame_render_cli_with_every_export(tmp_path):
    pytest.importorskip("OpenEXR")
    pytest.importorskip("plyfile")
    from flamecli.cli.flame import main

    out = tmp_path / "cli"
    result = CliRunner().invoke(main, ["render", "--out", str(out), "--steps", "3", "--every", "1", "--size",
                                       "32x48", "--renderer", "raymarch", "--preroll", "0.02", "--quiet",
                                       "--format", "png,exr", "--export", "vdb,ply", "--flipbook", "1x2",
                                       "--motion-vectors", "--json"])
    assert result.exit_code == 0, result.output
    manifest = json.loads(result.stdout)
    names = {p.name for p in out.iterdir()}
    for i in range(3):
        expected = {f"frame_{i:05d}.png", f"frame_{i:05d}.exr", f"volume_{i:05d}.vdb", f"particles_{i:05d}.ply"}
        assert expected <= names
    assert {"flipbook.png", "flipbook.json", "flipbook_motion.png", "manifest.json"} <= names
    assert not [n for n in names if n.endswith(".part")]
    assert manifest["exports"]["motion"]["scale_px"] >= 1.0
    assert manifest["stage_seconds"]["export"] > 0
