"""Rendering (thesis section 2.6): synthetic volumes land where they should, the two
renderers draw the same picture, and ``run_render`` writes what the README documents.

GL tests skip with reason "no OpenGL context" where none can be created, unless
FLAMECLI_REQUIRE_GL=1, in which case they fail.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from flamecli.config.params import BadInput
from flamecli.render import Camera, Transfer, fit_camera, parse_ramp, ramp_from_stops, to_srgb8
from flamecli.render import output, select
from flamecli.render.bench import lit_mad
from flamecli.render.options import parse_camera, parse_flipbook, parse_size
from flamecli.render.run import run_render
from flamecli.render.colour import blackbody_ramp, linear_to_srgb, thesis_ramp
from flamecli.render.synthetic import FLAME_SUPPORT_RADIUS, FakeSimulation, column, flame_cloud, hot_sphere
from flamecli.render.volume import VolumeGrid, splat_particles
from flamecli_plugins.renderers.raymarch import RaymarchRenderer

#: Cool end pure red, hot end pure blue: which end of the ramp a pixel took is obvious.
RED_BLUE = ramp_from_stops([[0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 1.0]], name="red-blue")
SIZE = (128, 128)


def _fitted(volume, camera=Camera(), size=SIZE):
    return fit_camera(camera, volume.grid.content_lo, volume.grid.content_hi, size)


def _march(volume, transfer, camera=None, size=SIZE, step=0.5):
    cam = camera if camera is not None and camera.resolved else _fitted(volume, camera or Camera(), size)
    return RaymarchRenderer(step=step).render(volume, cam, transfer, size)


def _flame_volume(voxel_fraction=4):
    x, T = flame_cloud(1250, seed=1)
    grid = VolumeGrid.fit(x, FLAME_SUPPORT_RADIUS, FLAME_SUPPORT_RADIUS / voxel_fraction)
    return splat_particles(grid, x, T, support_radius=FLAME_SUPPORT_RADIUS, particle_mass=0.001,
                           rest_density=1.0, t_cool=650.0, t_hot=1000.0)


@pytest.fixture(scope="module")
def gl_probe():
    probe = select.probe_gl()
    if not probe.ok:
        if os.environ.get("FLAMECLI_REQUIRE_GL") == "1":
            pytest.fail(f"no OpenGL context (FLAMECLI_REQUIRE_GL=1): {probe.reason}")
        pytest.skip("no OpenGL context")
    return probe


@pytest.fixture(scope="module")
def gl(gl_probe):
    from flamecli_plugins.renderers.gl import GLRenderer

    renderers = {}

    def make(slices):
        if slices not in renderers:
            renderers[slices] = GLRenderer(slices=slices, platform=gl_probe.platform)
        return renderers[slices]

    yield make
    for r in renderers.values():
        r.close()


# --------------------------------------------------------------------------- where things land
def test_hot_sphere_lit_inside_its_projection_and_transparent_outside():
    vol = hot_sphere(radius=0.5, voxel=0.05)
    cam = _fitted(vol, Camera(elevation=0.0, fov=30.0))
    img = _march(vol, Transfer(RED_BLUE, 3.0), cam)
    h, w = img.shape[:2]
    # the silhouette of the gas: a circle of angular radius asin(R / d) about the image
    # centre, R the sphere's radius plus one voxel diagonal (trilinear interpolation's reach)
    reach = 0.5 + 0.05 * math.sqrt(3)
    radius_px = math.tan(math.asin(reach / cam.distance)) / math.tan(math.radians(15.0)) * h / 2
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(xx + 0.5 - w / 2, yy + 0.5 - h / 2)
    alpha = img[..., 3]
    assert np.all(alpha[r > radius_px + 1.0] == 0.0), "light outside the sphere's projection"
    assert np.all(alpha[r < 0.5 * radius_px] > 0.2), "the sphere's middle is not lit"
    assert (alpha > 0).sum() > 0.8 * (r < radius_px).sum(), "lit nearly everywhere inside"
    rgba8 = to_srgb8(img)
    assert np.all(rgba8[r > radius_px + 1.0] == 0), "background must be fully transparent"


def test_hot_core_takes_the_hot_end_of_the_ramp():
    vol = hot_sphere(radius=0.5, voxel=0.05)
    cam = _fitted(vol, Camera(elevation=0.0))
    img = to_srgb8(_march(vol, Transfer(RED_BLUE, 2.0), cam))
    h, w = img.shape[:2]
    centre = img[h // 2, w // 2].astype(int)
    assert centre[2] > centre[0] + 40, f"centre {centre} should be blue (hot end)"
    rim_row = img[h // 2]
    lit = np.flatnonzero(rim_row[:, 3] > 10)
    rim = rim_row[lit[0] + 1].astype(int)
    assert rim[0] > rim[2], f"rim {rim} should be red (cool end)"
    # blackbody: the hot core is brighter and bluer (whiter) than the cool rim
    bb = to_srgb8(_march(vol, Transfer(blackbody_ramp(), 2.0), cam))
    c, e = bb[h // 2, w // 2].astype(int), bb[h // 2, lit[0] + 1].astype(int)
    assert c[:3].sum() > e[:3].sum() and c[2] - c[0] > e[2] - e[0]


def test_upright_column_top_is_at_the_top_of_the_image():
    vol = column(radius=0.25, height=2.0, voxel=0.05)  # hot at the top
    img = to_srgb8(_march(vol, Transfer(RED_BLUE, 4.0), Camera()))
    h, w = img.shape[:2]
    rows = np.flatnonzero((img[..., 3] > 10).any(axis=1))
    cols = np.flatnonzero((img[..., 3] > 10).any(axis=0))
    assert rows[0] < 0.12 * h and rows[-1] > 0.88 * h, "the default camera frames it whole and large"
    assert (rows[-1] - rows[0]) > 3 * (cols[-1] - cols[0]), "upright: taller than wide"
    top, bottom = img[rows[0] + 3, w // 2].astype(int), img[rows[-1] - 3, w // 2].astype(int)
    assert top[2] > top[0] and bottom[0] > bottom[2], f"top {top} should be hot (blue), bottom {bottom} cool (red)"


def _blob_at_plus_x():
    from flamecli.render.volume import volume_from_fields

    n, v = 24, 0.1
    c = (np.arange(n) + 0.5) * v - n * v / 2
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    rho = np.clip(1 - ((x - 0.6) ** 2 + y ** 2 + z ** 2) / 0.3 ** 2, 0, None)
    return volume_from_fields(rho, np.ones_like(rho), (-n * v / 2,) * 3, v)


@pytest.mark.parametrize("azimuth, side", [(0.0, "right"), (180.0, "left")])
def test_camera_handedness(azimuth, side):
    vol = _blob_at_plus_x()
    img = _march(vol, Transfer(RED_BLUE, 3.0), Camera(azimuth=azimuth, elevation=0.0))
    cols = np.flatnonzero(img[..., 3].any(axis=0))
    mid = img.shape[1] / 2
    assert (cols.min() > mid) if side == "right" else (cols.max() < mid)


# --------------------------------------------------------------------------- gl == raymarch
@pytest.mark.gl
def test_gl_and_raymarch_agree_at_fine_settings(gl):
    cases = [
        (hot_sphere(voxel=0.05), Camera(elevation=0.0), blackbody_ramp(), 3.0),
        (column(voxel=0.05), Camera(elevation=25.0, azimuth=40.0, fov=40.0), thesis_ramp(), 4.0),
        (_flame_volume(), Camera(), blackbody_ramp(), 3.0),
        (_blob_at_plus_x(), Camera(elevation=-20.0, azimuth=180.0), RED_BLUE, 3.0),
    ]
    for vol, camera, ramp, opacity in cases:
        cam = _fitted(vol, camera, (160, 128))
        tr = Transfer(ramp, opacity)
        a = gl(256).render(vol, cam, tr, (160, 128))
        b = RaymarchRenderer(step=0.25).render(vol, cam, tr, (160, 128))
        assert a.shape == b.shape == (128, 160, 4)
        assert lit_mad(a, b) <= 0.02, f"{ramp.name}: gl and raymarch differ by {100 * lit_mad(a, b):.2f}%"
        both = (a[..., 3] > 0.05) & (b[..., 3] > 0.05)
        assert both.sum() > 0.9 * max((a[..., 3] > 0.05).sum(), (b[..., 3] > 0.05).sum())


@pytest.mark.gl
def test_gl_and_raymarch_converge_as_refined(gl):
    vol = _flame_volume()
    cam = _fitted(vol, Camera(elevation=20.0, azimuth=30.0))
    tr = Transfer(blackbody_ramp(), 6.0)
    reference = RaymarchRenderer(step=0.125).render(vol, cam, tr, SIZE)
    gl_err = [lit_mad(gl(n).render(vol, cam, tr, SIZE), reference) for n in (4, 16, 128)]
    rm_err = [lit_mad(RaymarchRenderer(step=s).render(vol, cam, tr, SIZE), reference) for s in (8.0, 2.0, 0.5)]
    assert gl_err[0] > gl_err[1] > gl_err[2], f"gl error does not fall with slices: {gl_err}"
    assert rm_err[0] > rm_err[1] > rm_err[2], f"raymarch error does not fall with step: {rm_err}"
    assert gl_err[2] < 0.005 and rm_err[2] < 0.005


@pytest.mark.gl
def test_gl_egl_surfaceless_fallback_draws_the_same_picture(tmp_path):
    probe = select.probe_gl(("egl",))
    if not probe.ok:
        if os.environ.get("FLAMECLI_REQUIRE_GL") == "1":
            pytest.fail(f"no OpenGL context (egl): {probe.reason}")
        pytest.skip("no OpenGL context")
    out = tmp_path / "egl.npy"
    code = (
        "import sys, numpy as np\n"
        "from flamecli.render import Camera, Transfer, fit_camera, blackbody_ramp\n"
        "from flamecli.render.synthetic import hot_sphere\n"
        "from flamecli_plugins.renderers.gl import GLRenderer\n"
        "v = hot_sphere(voxel=0.05)\n"
        "cam = fit_camera(Camera(), v.grid.content_lo, v.grid.content_hi, (96, 96))\n"
        "r = GLRenderer(slices=128, platform='egl')\n"
        "np.save(sys.argv[1], r.render(v, cam, Transfer(blackbody_ramp(), 3.0), (96, 96)))\n"
        "print(r.info['platform'])\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    proc = subprocess.run([sys.executable, "-c", code, str(out)], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith("egl")
    vol = hot_sphere(voxel=0.05)
    cam = _fitted(vol, Camera(), (96, 96))
    ref = RaymarchRenderer(step=0.25).render(vol, cam, Transfer(blackbody_ramp(), 3.0), (96, 96))
    assert lit_mad(np.load(out), ref) <= 0.02


def test_raymarch_is_deterministic_across_thread_counts():
    import numba

    vol = _flame_volume()
    tr = Transfer(blackbody_ramp(), 3.0)
    cam = _fitted(vol)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = RaymarchRenderer(step=1.0).render(vol, cam, tr, SIZE)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many = RaymarchRenderer(step=1.0).render(vol, cam, tr, SIZE)
    finally:
        numba.set_num_threads(before)
    assert np.array_equal(one, many)
    assert np.array_equal(many, RaymarchRenderer(step=1.0).render(vol, cam, tr, SIZE))


@pytest.mark.parametrize("step", [1.0, 0.37])
def test_raymarch_equals_its_previous_kernel_bit_for_bit(step):
    """The sample loop's unsigned indices and its skip of samples with 8 empty interpolation
    corners change no pixel: today's marcher equals the one before (tests/render/raymarch_before.py)."""
    import importlib.util
    from pathlib import Path

    from flamecli.render.raymarch import raymarch

    spec = importlib.util.spec_from_file_location("raymarch_before", Path(__file__).with_name("raymarch_before.py"))
    before = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(before)
    tr = Transfer(blackbody_ramp(), 6.0)
    volumes = [_flame_volume(), _flame_volume(voxel_fraction=2), hot_sphere(voxel=0.05)]
    cameras = [Camera(), Camera(elevation=60.0, azimuth=35.0), Camera(elevation=-30.0, azimuth=-120.0)]
    for vol in volumes:
        for camera in cameras:
            view = _fitted(vol, camera, (72, 96)).view((72, 96))
            want = before.raymarch(vol, view, tr, step)
            assert (want[..., 3] > 0.05).any()
            np.testing.assert_array_equal(raymarch(vol, view, tr, step), want)


# --------------------------------------------------------------------------- volume and colour
def test_splat_conserves_mass_and_weights_temperature_by_density():
    x, _ = flame_cloud(1250, seed=2)
    h = FLAME_SUPPORT_RADIUS
    grid = VolumeGrid.fit(x, h, h / 4)
    assert np.all(x - h >= grid.lo) and np.all(x + h <= grid.hi)
    vol = splat_particles(grid, x, np.full(len(x), 860.0), support_radius=h, particle_mass=0.001,
                          rest_density=1.0, t_cool=650.0, t_hot=1000.0)
    # Poly6 (eq. 2.14) integrates to one: the grid holds the particles' mass (to discretisation)
    mass = vol.data[..., 0].sum() * grid.voxel ** 3 * 1.0
    assert mass == pytest.approx(1250 * 0.001, rel=0.02)
    rho, rt = vol.data[..., 0], vol.data[..., 1]
    filled = rho > 1e-3
    assert np.allclose(rt[filled] / rho[filled], (860.0 - 650.0) / 350.0, atol=1e-5)
    assert vol.clipped == 0
    moved = splat_particles(grid, x + [5.0, 0, 0], np.full(len(x), 860.0), support_radius=h,
                            particle_mass=0.001, rest_density=1.0, t_cool=650.0, t_hot=1000.0)
    assert moved.clipped == len(x) and moved.empty


def test_ramps():
    bb = blackbody_ramp().at(np.linspace(0, 1, 5))
    assert np.all(np.diff((bb[:, 1] + bb[:, 2]) / bb[:, 0]) > 0), "blackbody whitens as it gets hotter"
    assert np.all(np.diff(bb[:, :3].sum(axis=1)) > 0), "and brightens"
    th = thesis_ramp().at([0.0, 1.0])
    assert th[0, 0] > th[0, 2] and th[1, 2] > th[1, 0], "thesis ramp: red when cool, blue when hot"
    stops = parse_ramp([[0, 1, 0, 0], [0.5, 0, 1, 0], [1, 0, 0, 1]])
    assert np.allclose(stops.at(0.5)[:3], [0, 1, 0], atol=0.01) and np.allclose(stops.at(1.0)[:3], [0, 0, 1])
    for bad in ([[0, 1, 0, 0]], [[0, 1, 0, 0], [0, 0, 0, 1]], [[0, 255, 0, 0], [1, 0, 0, 1]], [[0, 1, 0], [1, 0, 0, 1]]):
        with pytest.raises(BadInput):
            parse_ramp(bad)
    with pytest.raises(BadInput, match="unknown colour ramp"):
        parse_ramp("rainbow")


def test_ramp_from_png_strip(tmp_path):
    strip = np.zeros((4, 64, 3), dtype=np.uint8)
    strip[:, :32] = (255, 0, 0)
    strip[:, 32:] = (0, 0, 255)
    Image.fromarray(strip).save(tmp_path / "strip.png")
    ramp = parse_ramp(str(tmp_path / "strip.png"))
    assert np.allclose(ramp.at(0.0)[:3], [1, 0, 0], atol=1e-3) and np.allclose(ramp.at(1.0)[:3], [0, 0, 1], atol=1e-3)
    with pytest.raises(BadInput, match="does not exist"):
        parse_ramp(str(tmp_path / "missing.png"))


def test_to_srgb8_straight_alpha():
    p = np.zeros((1, 3, 4), dtype=np.float32)
    p[0, 1] = (0.25, 0.1, 0.0, 0.5)  # premultiplied: colour (0.5, 0.2, 0) at alpha 0.5
    out = to_srgb8(p)
    assert tuple(out[0, 0]) == (0, 0, 0, 0)
    expected = np.rint(linear_to_srgb(np.array([0.5, 0.2, 0.0])) * 255)
    assert np.array_equal(out[0, 1, :3], expected) and out[0, 1, 3] == 128
    # light brighter than the opacity (exposure): the alpha rises to it, so that over black
    # the pixel is the light itself
    p[0, 2] = (0.6, 0.3, 0.1, 0.2)
    out = to_srgb8(p)
    assert out[0, 2, 3] == round(0.6 * 255)  # straight colour (1, 0.5, 1/6) at alpha 0.6
    assert np.allclose(np.rint(linear_to_srgb(np.array([1.0, 0.5, 1 / 6])) * 255), out[0, 2, :3], atol=1)


# --------------------------------------------------------------------------- option parsing
def test_parse_helpers():
    assert parse_size("640x360") == (640, 360)
    for bad in ("640", "640x", "axb", "0x10", "100000x10", "-5x5"):
        with pytest.raises(BadInput, match="--size"):
            parse_size(bad)
    cam = parse_camera("distance=6, elevation=20,azimuth=-30,fov=45")
    assert (cam.distance, cam.elevation, cam.azimuth, cam.fov) == (6.0, 20.0, -30.0, 45.0)
    assert parse_camera("distance=auto").distance is None and parse_camera(None) == Camera()
    for bad, msg in (("zoom=2", "unknown key"), ("fov=wide", "not a number"), ("elevation=95", "elevation"),
                     ("distance=-1", "distance"), ("fov", "KEY=VALUE"), ("fov=0.5", "fov")):
        with pytest.raises(BadInput, match=msg):
            parse_camera(bad)
    assert parse_flipbook("8x4") == (8, 4) and parse_flipbook(None) is None
    with pytest.raises(BadInput, match="--flipbook"):
        parse_flipbook("8by4")


# --------------------------------------------------------------------------- run_render outputs
def _render(out, **kw):
    args = dict(steps=24, every=3, preroll=5, out_dir=out, size=(64, 48), renderer="raymarch",
                ramp="blackbody", camera=None, fps=24.0, preview=None, flipbook=None,
                overwrite=False, quiet=True)
    args.update(kw)
    return run_render(lambda: FakeSimulation(n=400), **args)


def test_run_render_writes_frames_manifest_preview_and_flipbook(tmp_path, capsys):
    out = tmp_path / "render"
    m = _render(out, preview="gif", flipbook="3x2")
    names = sorted(p.name for p in out.iterdir())
    frames = [f"frame_{i:05d}.png" for i in range(8)]
    assert names == sorted(frames + [".flamecli-render", "manifest.json", "particles.npz", "preview.gif",
                                     "flipbook.png", "flipbook.json"])
    with Image.open(out / frames[0]) as im:
        assert im.mode == "RGBA" and im.size == (64, 48)
        rgba = np.asarray(im)
    assert rgba[..., 3].max() > 100 and rgba[0, 0, 3] == 0, "lit flame on a transparent background"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest == json.loads(json.dumps(m))
    assert [f["step"] for f in manifest["frames"]] == [5 + 3 * (i + 1) for i in range(8)]
    assert manifest["frames"][0]["time"] == pytest.approx(0.003), "seconds after the pre-roll"
    assert manifest["frames"][0]["sim_time"] == pytest.approx(0.008)
    assert manifest["simulated_seconds_per_frame"] == pytest.approx(0.003)
    assert manifest["simulated_seconds_per_playback_second"] == pytest.approx(0.003 * 24)
    assert manifest["fps"] == 24.0 and manifest["seed"] == 0
    assert manifest["plugins"]["renderer"]["name"] == "raymarch" and manifest["plugins"]["renderer"]["version"]
    assert manifest["flamecli_version"] and manifest["scene"]["name"] == "synthetic"
    for stage in ("preroll", "simulate", "splat", "render", "encode", "look", "preview", "flipbook", "total"):
        assert manifest["stage_seconds"][stage] >= 0
    with Image.open(out / "preview.gif") as im:
        assert im.n_frames == 8 and im.size == (64, 48)
    sheet = json.loads((out / "flipbook.json").read_text())
    assert (sheet["cols"], sheet["rows"], sheet["frame_width"], sheet["frame_height"]) == (3, 2, 64, 48)
    assert sheet["fps"] == 24.0 and sheet["simulated_seconds_per_frame"] == pytest.approx(0.003)
    assert [f["file"] for f in sheet["frames"]] == frames[2:], "the last COLS*ROWS frames"
    with Image.open(out / "flipbook.png") as im:
        assert im.size == (3 * 64, 2 * 48)
        tile = np.asarray(im)[48:96, 128:192]
    with Image.open(out / frames[-1]) as im:
        assert np.array_equal(tile, np.asarray(im)), "bottom-right tile is the last frame"
    assert "using the last 6" in capsys.readouterr().err


def test_run_render_apng_preview_and_too_small_flipbook(tmp_path):
    out = tmp_path / "apng"
    _render(out, preview="apng", steps=9)
    with Image.open(out / "preview.apng") as im:
        assert im.n_frames == 3 and im.mode == "RGBA"
    with pytest.raises(BadInput, match="needs 12 frames but the render makes 3"):
        _render(tmp_path / "few", steps=9, flipbook="4x3")
    assert not any((tmp_path / "few").glob("frame_*")), "fails before rendering anything"


def test_out_dir_rules(tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(BadInput, match="not empty"):
        _render(foreign)
    _render(foreign, overwrite=True)
    assert (foreign / "notes.txt").read_text() == "mine", "other files are never touched"
    ours = tmp_path / "ours"
    _render(ours, steps=24)
    (ours / ".frame_00009.png.999.part").write_bytes(b"left by a killed run")
    _render(ours, steps=6)  # a folder this command made may be reused; stale frames go
    assert sorted(p.name for p in ours.glob("frame_*")) == ["frame_00000.png", "frame_00001.png"]
    assert not list(ours.glob("*.part"))


def test_unwritable_out_dir_is_bad_input(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(BadInput, match="output folder"):
        _render(blocker / "sub")
    with pytest.raises(BadInput, match="not a folder"):
        _render(blocker)
    if os.geteuid() != 0:  # root may write anywhere
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        try:
            with pytest.raises(BadInput, match="cannot write"):
                _render(locked / "out")
        finally:
            locked.chmod(0o700)


def test_interrupted_write_leaves_no_partial_file(tmp_path, monkeypatch):
    def failing_save(self, fp, *args, **kwargs):
        fp.write(b"\x89PNG partial")
        raise RuntimeError("encoder failed")

    monkeypatch.setattr(Image.Image, "save", failing_save)
    with pytest.raises(RuntimeError, match="encoder failed"):
        output.write_png(tmp_path / "frame_00000.png", np.zeros((4, 4, 4), np.uint8))
    assert list(tmp_path.iterdir()) == []
    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match="encoder failed"):
        _render(out)
    assert sorted(p.name for p in out.iterdir()) == [".flamecli-render"], "no frame, no manifest, no temp file"


def test_duration_and_fps_give_frames_at_k_over_fps(tmp_path):
    # FakeSimulation steps 1 ms; 30 fps does not divide into whole steps: the nearest step
    m = _render(tmp_path / "timed", steps=None, every=None, duration=1.0, fps=30.0, preroll=7)
    times = [f["time"] for f in m["frames"]]
    assert len(times) == 30 and times[0] == 0.0
    assert np.allclose(np.diff(times), 1 / 30, atol=0.001 + 1e-12), "1/30 s apart within dt"
    assert np.allclose(times, np.arange(30) / 30, atol=0.0005 + 1e-12), "the nearest step"
    assert m["frames"][0]["step"] == 7 and m["sequence"]["duration"] == pytest.approx(1.0)
    assert m["simulated_seconds_per_playback_second"] == pytest.approx(1.0, rel=0.01), "real speed"
    for bad in ({"duration": 0}, {"duration": 601}, {"fps": 0}, {"fps": 241}, {"duration": float("nan")}):
        with pytest.raises(BadInput, match="out of range"):
            _render(tmp_path / "bad", steps=None, every=None, **bad)


def test_auto_size_follows_the_flame_and_the_camera_frames_the_whole_sequence(tmp_path):
    from flamecli.render.run import auto_size

    assert auto_size([-1, 0, -1], [1, 4, 1], Camera(elevation=0.0)) == (256, 512), "tall: 1:2"
    assert auto_size([-2, 0, -1], [2, 1, 1], Camera(elevation=0.0)) == (512, 128), "wide: 4:1"
    m = _render(tmp_path / "auto", size="auto")
    w, h = m["render"]["size"]
    assert h == 512 and w < h and w % 8 == 0, "the flame cloud is taller than wide"
    grid = m["render"]["grid"]
    # every frame's particles lie inside the fitted grid (fitted over the whole sequence)
    assert all(f["clipped_particles"] == 0 for f in m["frames"])
    assert grid["content_hi_m"][1] > 2.0, "the box holds the flame's tallest frames"


# --------------------------------------------------------------------------- selection
def test_auto_selection_says_which(monkeypatch, capsys):
    monkeypatch.setattr(select, "probe_gl", lambda *a, **k: select.GLProbe(False, reason="test: none"))
    renderer, info = select.select_renderer("auto", say=lambda m: print(m, file=sys.stderr))
    assert info["name"] == "raymarch" and renderer.name == "raymarch"
    assert "auto -> raymarch" in capsys.readouterr().err
    with pytest.raises(BadInput, match="needs an OpenGL context"):
        select.select_renderer("gl")
    monkeypatch.setattr(select, "probe_gl", lambda *a, **k: select.GLProbe(True, "osmesa", {"renderer": "x"}))
    renderer, info = select.select_renderer("auto", {"gl.slices": 12}, say=lambda m: print(m, file=sys.stderr))
    assert info["name"] == "gl" and renderer.slices == 12 and renderer.platform == "osmesa"
    assert "auto -> gl" in capsys.readouterr().err
    with pytest.raises(BadInput, match="raymarch.step"):
        select.select_renderer("raymarch", {"raymarch.step": -1})


def test_probe_and_discovery_never_import_opengl_in_the_main_process():
    code = ("import sys\n"
            "from flamecli.plugins import registry\n"
            "assert registry().get('renderer', 'gl').ok\n"
            "from flamecli.render.select import probe_gl\n"
            "p = probe_gl()\n"
            "print(p.ok, 'OpenGL' in sys.modules)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split()[-1] == "False"


def test_run_render_with_the_real_simulation(tmp_path):
    from flamecli.config.presets import load_preset, preset_from_dict
    from flamecli.solver import Simulation

    # a pre-roll of about 4 lifetimes (the command's default): the flame has settled, so it
    # stays inside the grid and the camera fitted after it
    # (at resolution 1, whose 10 ms step these step counts are for; the presets render at 4)
    scene = load_preset("default").with_changes(overrides={"resolution": 1.0})
    m = run_render(lambda: Simulation(scene), steps=4, every=2, preroll=230,
                   out_dir=tmp_path / "real", size=(48, 64), renderer="raymarch", quiet=True)
    assert [f["step"] for f in m["frames"]] == [232, 234]
    dt = m["sequence"]["dt"]  # 10 ms at the default time scale
    assert m["frames"][1]["sim_time"] == pytest.approx(234 * dt)
    assert m["frames"][1]["time"] == pytest.approx(4 * dt)
    scene = preset_from_dict(m["scene"])  # the manifest's scene loads back as a preset
    assert scene.plugins["renderer"] == "raymarch" and scene.name == "default"
    assert m["plugins"]["thermal"]["name"] and m["plugins"]["thermal"]["version"]
    assert m["simulation"]["stage_seconds"], "the simulation's own per-stage timings are kept"
    with Image.open(tmp_path / "real" / "frame_00001.png") as im:
        a = np.asarray(im)[..., 3]
    # lit inside; at the border no visible light (the camera frames gas down to 1% of the
    # hottest gas's light; what is fainter may reach the edge at under 1% of white)
    assert a.max() > 100 and a[0].max() <= 2 and a[:, 0].max() <= 2, "lit inside, clear border"
