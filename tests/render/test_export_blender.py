"""A real client: Blender (Debian's 3.4.1, headless) opens what ``flame render`` exports.

It imports each VDB with ``bpy.ops.object.volume_import`` (the grids density, temperature,
flame and the vector grid velocity load without error, on our transform), loads the EXR with
``bpy.data.images.load`` (same size, same pixels) and imports the PLY (every particle where we
put it).  Skipped with
a reason where ``blender`` is not installed, unless FLAMECLI_REQUIRE_BLENDER=1 (CI), where
it fails instead.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).with_name("blender_import.py")


@pytest.fixture(scope="module")
def blender():
    path = shutil.which("blender")
    if path is None:
        if os.environ.get("FLAMECLI_REQUIRE_BLENDER") == "1":
            pytest.fail("blender is not installed (FLAMECLI_REQUIRE_BLENDER=1): apt-get install blender")
        pytest.skip("blender is not installed (apt-get install blender)")
    return path


def run_blender(blender, report: Path, *items: str, timeout: float = 300) -> dict:
    proc = subprocess.run([blender, "-b", "--factory-startup", "--python", str(SCRIPT), "--",
                           str(report), *items], capture_output=True, text=True, timeout=timeout)
    assert report.exists(), (f"blender wrote no report (exit {proc.returncode}):\n"
                             f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    result = json.loads(report.read_text())
    assert result["errors"] == [], result["errors"]
    return result


def test_blender_opens_vdb_exr_and_ply(blender, tmp_path):
    pytest.importorskip("OpenEXR")
    pytest.importorskip("plyfile")
    from flamecli.export.exr import write_exr
    from flamecli.export.ply import particle_array, write_ply
    from flamecli.export.motion import voxel_velocity
    from flamecli.export.vdb import FloatGrid, volume_grids, write_vdb
    from flamecli.render.synthetic import FLAME_SUPPORT_RADIUS, flame_cloud
    from flamecli.render.volume import VolumeGrid, splat_particles

    x, T = flame_cloud(800, seed=4)
    grid = VolumeGrid.fit(x, FLAME_SUPPORT_RADIUS, FLAME_SUPPORT_RADIUS / 4)
    splat = dict(support_radius=FLAME_SUPPORT_RADIUS, particle_mass=0.001, rest_density=1.0)
    volume = splat_particles(grid, x, T, t_cool=650.0, t_hot=1000.0, **splat)
    translation = grid.lo + 0.5 * grid.voxel
    grids = volume_grids(volume, 650.0, 1000.0)
    velocity = voxel_velocity(grid, x, np.tile([0.0, 1.5, 0.2], (len(x), 1)), splat)
    grids.append(FloatGrid("velocity", velocity.transpose(2, 1, 0, 3), grids[0].active))
    vdbs = [write_vdb(tmp_path / f"volume_{c}.vdb", grids, grid.voxel, translation, c) for c in ("zip", "none")]

    rng = np.random.default_rng(5)
    image = rng.random((12, 20, 4)).astype(np.float32)
    image[..., :3] *= image[..., 3:]
    image[2, 3] = (1.75, 0.5, 0.25, 1.0)  # above 1: an EXR keeps it
    exr = write_exr(tmp_path / "frame.exr", image)

    class State:
        pass

    state = State()
    state.x, state.v = x, rng.normal(size=x.shape)
    state.T, state.rho = T, np.full(len(T), 0.8)

    class Sim:
        params = {"rest_density": 1.0}

    sim = Sim()
    sim.state = state
    ply = write_ply(tmp_path / "particles.ply", particle_array(sim))

    report = run_blender(blender, tmp_path / "report.json", *(f"vdb={p}" for p in vdbs), f"exr={exr}",
                         f"ply={ply}")
    assert report["blender"].startswith("3.")

    active = volume.data[..., 0] > 0
    idx = np.argwhere(active)[:, ::-1]  # (x, y, z) voxel indices of the gas
    for info in report["vdb"]:
        assert info["loaded"] and info["error"] == ""
        grids = {g["name"]: g for g in info["grids"]}
        assert sorted(grids) == ["density", "flame", "temperature", "velocity"]
        for name, g in grids.items():
            assert g["loaded"]
            expected = ("VECTOR_FLOAT", 3) if name == "velocity" else ("FLOAT", 1)
            assert (g["data_type"], g["channels"]) == expected
            m = np.array(g["matrix"])
            np.testing.assert_allclose(np.diag(m)[:3], grid.voxel, rtol=1e-6)
            np.testing.assert_allclose(m[:3, 3], translation, rtol=1e-6, atol=1e-6)
        # Blender's bounds cover the leaves (8^3 blocks) holding the gas: all of them loaded
        box = np.array(info["bound_box"])
        lo_leaf = idx.min(axis=0) // 8 * 8
        hi_leaf = idx.max(axis=0) // 8 * 8 + 7
        np.testing.assert_allclose(box.min(axis=0), translation + grid.voxel * lo_leaf, atol=1e-5)
        np.testing.assert_allclose(box.max(axis=0), translation + grid.voxel * hi_leaf, atol=1e-5)

    (img,) = report["exr"]
    assert img["size"] == [20, 12] and img["is_float"] and img["file_format"] == "OPEN_EXR"
    pixels = np.array(img["pixels"], dtype=np.float64).reshape(12, 20, 4)[::-1]  # bottom row first
    np.testing.assert_allclose(pixels, image.astype(np.float16).astype(np.float64), rtol=0, atol=1e-6)

    (points,) = report["ply"]
    assert points["vertices"] == len(x)
    np.testing.assert_allclose(np.array(points["positions"]), x, rtol=0, atol=1e-6)
