"""The look meter (flamecli.render.look, `flame look`) on synthetic frame folders with known answers."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from flamecli.cli.flame import main
from flamecli.render.look import dominant_frequency, look_of_folder, metrics_from_luminance, metrics_from_masks
from flamecli.render.look_particles import look_of_particle_snapshots, net_radiance, particle_images
from flamecli.render.camera import Camera

W, H = 64, 96


def write_folder(path, frames, times, emitter_radius=None):
    """Frames given as boolean silhouettes become white-on-transparent RGBA PNGs."""
    path.mkdir(parents=True, exist_ok=True)
    entries = []
    for i, (mask, t) in enumerate(zip(frames, times)):
        rgba = np.zeros(mask.shape + (4,), np.uint8)
        rgba[mask] = (255, 255, 255, 255)
        name = f"frame_{i:05d}.png"
        Image.fromarray(rgba, "RGBA").save(path / name)
        entries.append({"file": name, "time": t})
    manifest = {"frames": entries}
    if emitter_radius is not None:
        manifest["simulation"] = {"params": {"emitter_radius": emitter_radius}}
    (path / "manifest.json").write_text(json.dumps(manifest))
    return path


def cone(height=80, base_row=90, half_width=20):
    """A triangle standing on row ``base_row``: its half width falls linearly to 0 at the top."""
    m = np.zeros((H, W), bool)
    for k in range(height):  # k rows above the base
        half = half_width * (1 - k / height) + 0.5
        cols = np.arange(W) + 0.5 - W / 2
        m[base_row - k, np.abs(cols) <= half] = True
    return m


def column_mask(top, bottom=90, half=10):
    m = np.zeros((H, W), bool)
    m[top:bottom + 1, W // 2 - half:W // 2 + half] = True
    return m


def test_cone_taper_and_tip_width_known_to_a_pixel(tmp_path):
    folder = write_folder(tmp_path / "cone", [cone()] * 5, [i / 30 for i in range(5)])
    r = look_of_folder(folder)
    assert r["height_px"] == 80 == cone().any(axis=1).sum()
    # rows 0.8 H = 64 and 0.95 H = 76 above the base; the widest row is the base (40 px)
    widest = cone()[90].sum()
    assert r["taper"] == pytest.approx(cone()[90 - 64].sum() / widest)
    assert r["tip_width"] == pytest.approx(cone()[90 - 76].sum() / widest)
    assert abs(r["taper"] - 0.2) <= 1 / widest, "a cone narrows linearly"
    assert r["flicker_cv"] == 0 and r["intermittent_band"] == 0 and r["overlap"] == 1.0
    assert r["pieces"] == 1.0


def test_steady_column_has_no_flicker_and_no_band_and_uniform_brightness(tmp_path):
    folder = write_folder(tmp_path / "col", [column_mask(20)] * 20, [i / 30 for i in range(20)])
    r = look_of_folder(folder)
    assert r["taper"] == 1.0 and r["tip_width"] == 1.0
    assert r["flicker_cv"] == 0.0 and r["intermittent_band"] == 0.0 and r["overlap"] == 1.0
    assert r["low_high"] == pytest.approx(1.0)
    assert r["flicker_hz"] is None, "no variation: no strongest frequency"


def test_oscillating_height_found_within_one_bin_and_band_measured(tmp_path):
    fps, n, f0 = 30.0, 120, 2.5
    times = np.arange(n) / fps
    tops = np.rint(40 + 15 * np.sin(2 * math.pi * f0 * times)).astype(int)
    folder = write_folder(tmp_path / "osc", [column_mask(t) for t in tops], list(times), emitter_radius=0.28)
    r = look_of_folder(folder)
    bin_width = 1.0 / (times[-1] - times[0])
    assert abs(r["flicker_hz"] - f0) <= bin_width
    heights = 90 - tops + 1
    assert r["flicker_cv"] == pytest.approx(heights.std() / heights.mean())
    # lit in >= 10% of frames from about row 26, in >= 90% from about row 52
    assert 0.3 < r["intermittent_band"] < 0.55
    assert r["f_law_hz"] == pytest.approx(1.5 / math.sqrt(0.56))
    assert 0 < r["overlap"] < 1


def test_two_blobs_are_two_pieces_and_small_specks_do_not_count(tmp_path):
    m = np.zeros((H, W), bool)
    m[60:80, 10:25] = True
    m[20:35, 40:55] = True
    m[5:8, 5:8] = True  # 9 pixels: under the 20-pixel floor
    folder = write_folder(tmp_path / "blobs", [m] * 3, [0, 1 / 30, 2 / 30])
    assert look_of_folder(folder)["pieces"] == 2.0
    diag = np.zeros((H, W), bool)
    for k in range(30):  # a diagonal chain touches only at corners: 4-connected, 30 pieces of 1
        diag[60 - k, 10 + k] = True
    assert metrics_from_masks([diag], [0.0])["pieces"] == 0.0


def test_low_high_and_threshold_use_premultiplied_luminance(tmp_path):
    # bright bottom half, dim top half (above 10% of the 99.5th percentile, so lit)
    path = tmp_path / "grad"
    path.mkdir()
    rgba = np.zeros((H, W, 4), np.uint8)
    rgba[50:91, 20:40] = (255, 255, 255, 255)
    rgba[11:50, 20:40] = (255, 255, 255, 128)  # half alpha: premultiplied Y is half
    Image.fromarray(rgba, "RGBA").save(path / "f.png")
    (path / "manifest.json").write_text(json.dumps({"frames": [{"file": "f.png", "time": 0.0}]}))
    r = look_of_folder(path)
    assert r["height_px"] == 80
    assert r["low_high"] == pytest.approx(255 / 128, rel=0.02)


def test_dominant_frequency_needs_16_frames_and_ignores_the_trend():
    t = np.arange(15) / 30
    assert dominant_frequency(np.sin(2 * math.pi * 3 * t), t) is None
    t = np.arange(90) / 30
    y = 5 * t + np.sin(2 * math.pi * 4 * t)  # a drift plus 4 Hz
    assert abs(dominant_frequency(y, t) - 4.0) <= 1 / 3


def test_particle_silhouette_matches_the_known_projection():
    # a camera on +z looking at the origin; one particle at the target projects to the
    # image centre as a disc of radius h / (d tan(fov/2)) * H/2 pixels
    cam = Camera(distance=10.0, elevation=0.0, azimuth=0.0, fov=30.0, target=(0.0, 0.0, 0.0))
    view = cam.view((W, H))
    h = 0.5
    (mask,) = particle_images([np.array([[0.0, 0.0, 0.0]])], view, h)
    rad = h / (10.0 * math.tan(math.radians(15))) * H / 2
    assert abs((mask > 0).sum() - math.pi * rad ** 2) < 2 * math.pi * rad, "area of the disc"
    # shaded as the projected poly6 kernel, (1 - q^2)^(7/2): its integral over the disc is
    # pi rad^2 / (9/2)
    assert mask.sum() == pytest.approx(math.pi * rad ** 2 / 4.5, rel=0.1)
    assert mask.max() == pytest.approx(1.0, abs=0.05)
    rows, cols = np.nonzero(mask)
    assert abs(rows.mean() - (H / 2 - 0.5)) < 0.5 and abs(cols.mean() - (W / 2 - 0.5)) < 0.5
    # a particle 1 m to the right moves right by 1 / (d tan_x) * W/2 pixels
    (m2,) = particle_images([np.array([[1.0, 0.0, 0.0]])], view, h)
    shift = 1.0 / (10.0 * view.tan_x) * W / 2
    assert abs(np.nonzero(m2)[1].mean() - cols.mean() - shift) < 0.5
    # and one 1 m up moves up (to smaller rows)
    (m3,) = particle_images([np.array([[0.0, 1.0, 0.0]])], view, h)
    assert np.nonzero(m3)[0].mean() < rows.mean() - 5
    # overlapping discs count; a lone disc beside a dense cloud falls under the threshold
    cloud = np.vstack([np.zeros((30, 3)), [[2.0, 0.0, 0.0]]])
    (img,) = particle_images([cloud], view, h)
    assert img.max() == pytest.approx(30 * mask.max())
    r = metrics_from_luminance([img], [0.0])
    assert r["pieces"] == 1.0, "the lone particle's disc (count 1 of 30) is under 10%"


def test_particle_discs_weigh_their_gas_glow():
    """Weighted discs sum their weights; the net radiance is (T^4 - T_amb^4) / (T0^4 - T_amb^4):
    a cool cloud beside a hot one of the same size falls under the threshold, counted it would
    not."""
    assert net_radiance(np.array([300.0, 1000.0, 1200.0, 200.0]), 300.0, 1000.0).tolist() == [0.0, 1.0, 1.0, 0.0]
    assert net_radiance(np.array([650.0]), 300.0, 1000.0)[0] == pytest.approx((650 ** 4 - 300 ** 4) / (1000 ** 4 - 300 ** 4))
    cam = Camera(distance=10.0, elevation=0.0, azimuth=0.0, fov=30.0, target=(0.0, 0.0, 0.0))
    view = cam.view((W, H))
    (img,) = particle_images([np.zeros((4, 3))], view, 0.5, [np.array([0.5, 0.25, 0.125, 0.125])])
    assert img.max() == pytest.approx(1.0, abs=0.05)
    hot, cool = np.zeros((10, 3)), np.zeros((10, 3)) + [1.5, 0.0, 0.0]
    T = np.concatenate([np.full(10, 1000.0), np.full(10, 520.0)])  # glow 6.6% of the hot one's
    both = np.vstack([hot, cool])
    counted = look_of_particle_snapshots([both], [T], 500.0, view, 0.5, [0.0])
    weighed = look_of_particle_snapshots([both], [T], 500.0, view, 0.5, [0.0], radiance=(300.0, 1000.0))
    assert counted["pieces"] == 2.0 and weighed["pieces"] == 1.0


def test_look_command_prints_one_json_object_and_refuses_a_folder_without_manifest(tmp_path):
    folder = write_folder(tmp_path / "cone", [cone()] * 3, [0.0, 0.1, 0.2])
    res = CliRunner().invoke(main, ["look", str(folder), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["height_px"] == 80
    (tmp_path / "empty").mkdir()
    res = CliRunner().invoke(main, ["look", str(tmp_path / "empty")])
    assert res.exit_code == 2 and "manifest.json" in res.output


def test_render_look_pixels_and_particles_agree_on_a_real_render(tmp_path):
    res = CliRunner().invoke(main, ["render", "--preset", "default", "--duration", "1", "--fps", "30",
                                    "--size", "48x72", "--renderer", "raymarch", "--out", str(tmp_path / "r"),
                                    "--json", "--quiet"])
    assert res.exit_code == 0, res.output
    m = json.loads(res.stdout)
    times = [f["time"] for f in m["frames"]]
    assert len(times) == 30 and np.allclose(np.diff(times), 1 / 30, atol=m["sequence"]["dt"])
    look = look_of_folder(tmp_path / "r")
    assert look == pytest.approx({k: v for k, v in m["look"].items() if k != "particles"})
    res = CliRunner().invoke(main, ["look", "--particles", str(tmp_path / "r"), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["taper"] == pytest.approx(m["look"]["particles"]["taper"])
