"""Third-party plugins, from outside: one small distribution with its own entry points adds a
thermal solver, a neighbour search and a renderer (the examples of docs/plugins.md) that
`flame plugins` lists and `--thermal`, `--neighbours` and `--renderer NAME` run."""
import importlib.util
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

PYPROJECT = """
[build-system]
requires = ["setuptools"]
build-backend = "setuptools.build_meta"

[project]
name = "flame-examples"
version = "0.0.1"

[project.entry-points."flamecli.thermal"]
halfstep = "flame_halfstep:HalfStep"
broken = "flame_halfstep:DoesNotExist"

[project.entry-points."flamecli.neighbours"]
sweep = "flame_sweep:SweepNeighbours"

[project.entry-points."flamecli.renderer"]
npmarch = "flame_npmarch:NumpyMarch"

[tool.setuptools]
py-modules = ["flame_halfstep", "flame_sweep", "flame_npmarch"]
"""

HALFSTEP = '''
"""Two half backward-Euler steps: a toy implicit solver for the plugin test."""
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from flamecli.interfaces import HeatResult, Param


class HalfStep:
    name = "halfstep"
    implicit = True
    params = (Param("steps", 2, "sub-steps", "", 1, 10, kind=int),)

    def __init__(self, steps=2):
        self.steps = steps

    def solve(self, problem):
        A = (sp.identity(problem.L.shape[0]) + problem.L / self.steps).tocsc()
        T = problem.T_old
        for _ in range(self.steps):
            T = spla.spsolve(A, T)
        return HeatResult(np.asarray(T), iterations=self.steps)
'''

SWEEP = '''
"""Sort and sweep: the points sorted along the cloud's longest axis; a query's candidates are
the points whose coordinate on that axis lies within a window around its own, and the
neighbour contract (flamecli.interfaces) decides among them."""
import numpy as np

from flamecli.interfaces import NeighbourList, check_query, empty_list, reject_settings


class SweepNeighbours:
    name = "sweep"
    params = ()

    def __init__(self, **settings):
        reject_settings(self.name, settings)

    def find(self, points, radius, n_query):
        points, radius, n_query = check_query(points, radius, n_query)
        if n_query == 0:
            return empty_list(n_query)
        axis = int(np.ptp(points, axis=0).argmax())
        order = np.argsort(points[:, axis], kind="stable")
        key = points[order, axis]
        # The window is 2 radii each side: every pair the contract keeps is within 1 radius,
        # far inside it whatever the rounding of key +- 2 radius.
        q = points[:n_query, axis]
        lo = np.searchsorted(key, q - 2.0 * radius, side="left")
        hi = np.searchsorted(key, q + 2.0 * radius, side="right")
        counts = hi - lo
        rows = np.repeat(np.arange(n_query), counts)
        start = np.repeat(lo - (np.cumsum(counts) - counts), counts)  # window start - row start
        cols = order[np.arange(counts.sum()) + start]
        d = points[rows] - points[cols]  # dx = x_i - x_j
        d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]  # the contract's sum
        keep = (d2 < radius * radius) & (rows != cols)
        rows, cols = rows[keep], cols[keep]
        by_row = np.lexsort((cols, rows))  # rows in order, ascending j within each
        offsets = np.zeros(n_query + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=n_query), out=offsets[1:])
        return NeighbourList(offsets, cols[by_row].astype(np.int32))
'''

NPMARCH = '''
"""Emission-absorption ray marching in numpy, all pixels at once: the picture of the
built-in raymarch renderer (same rays, same samples, same transfer function), slower."""
import numpy as np
from scipy.ndimage import map_coordinates

from flamecli.interfaces import Param


class NumpyMarch:
    name = "npmarch"
    params = (Param("step", 1.0, "sample spacing along each ray", "voxels", 0.05, 16.0),)

    def __init__(self, step=1.0):
        self.step = float(step)

    def render(self, volume, camera, transfer, size):
        width, height = int(size[0]), int(size[1])
        out = np.zeros((height, width, 4), dtype=np.float32)
        if volume.empty:
            return out
        v, g = camera.view((width, height)), volume.grid
        # one ray through each pixel centre, row 0 at the top (flamecli.render.camera)
        sx = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * v.tan_x
        sy = (1.0 - 2.0 * (np.arange(height) + 0.5) / height) * v.tan_y
        d = v.forward + sx[None, :, None] * v.right + sy[:, None, None] * v.up
        d = (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)
        # each ray clipped to the occupied box (slab test), cut into n equal pieces
        with np.errstate(divide="ignore"):
            inv = np.where(np.abs(d) > 1e-12, 1.0 / d, 1e30)
        ta, tb = (volume.occupied_lo - v.eye) * inv, (volume.occupied_hi - v.eye) * inv
        t0 = np.maximum(np.minimum(ta, tb).max(axis=1), 0.0)
        t1 = np.maximum(ta, tb).min(axis=1)
        n = np.where(t1 > t0, np.ceil((t1 - t0) / (self.step * g.voxel)), 0).astype(int)
        ds = (t1 - t0) / np.maximum(n, 1)
        rho_field, rt_field = (volume.data[..., c].astype(np.float64) for c in (0, 1))
        lut, ramp = np.asarray(transfer.lut, dtype=np.float64), np.arange(len(transfer.lut))
        rgba = np.zeros((len(d), 4))
        for k in range(int(n.max())):
            ray = np.flatnonzero(k < n)
            p = v.eye + (t0[ray] + (k + 0.5) * ds[ray])[:, None] * d[ray]  # midpoints
            idx = ((p - g.lo) / g.voxel - 0.5)[:, ::-1].T  # voxel i's centre at i; data[z, y, x]
            rho = map_coordinates(rho_field, idx, order=1, mode="nearest")  # trilinear, clamped
            rt = map_coordinates(rt_field, idx, order=1, mode="nearest")
            lit = rho > 1e-12
            ray, rho, rt = ray[lit], rho[lit], rt[lit]
            u = np.clip(rt / rho, 0.0, 1.0) * (len(lut) - 1)  # density-weighted temperature
            colour = np.stack([np.interp(u, ramp, lut[:, c]) for c in range(4)], axis=1)
            alpha = 1.0 - np.exp(-transfer.opacity * rho * colour[:, 3] * ds[ray])
            w = (1.0 - rgba[ray, 3]) * alpha  # front-to-back "over", premultiplied
            rgba[ray, :3] += w[:, None] * colour[:, :3]
            rgba[ray, 3] += w
        out[:] = rgba.reshape(height, width, 4)
        return out

    def close(self):
        pass
'''

MODULES = {"flame_halfstep": HALFSTEP, "flame_sweep": SWEEP, "flame_npmarch": NPMARCH}


@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory):
    src = tmp_path_factory.mktemp("src")
    (src / "pyproject.toml").write_text(PYPROJECT)
    for module, text in MODULES.items():
        (src / f"{module}.py").write_text(textwrap.dedent(text))
    target = tmp_path_factory.mktemp("site")
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                    "--target", str(target), str(src)], check=True, capture_output=True, timeout=300)
    return target


def installed(plugin_dir, module):
    """The installed example module, imported in this process (without touching sys.path)."""
    spec = importlib.util.spec_from_file_location(module, plugin_dir / f"{module}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run_flame(plugin_dir, *args):
    env = dict(os.environ, PYTHONPATH=str(plugin_dir) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "flamecli", *args], capture_output=True, text=True, env=env,
                          timeout=300)


def test_external_plugins_listed_and_broken_one_reported(plugin_dir):
    proc = run_flame(plugin_dir, "plugins", "--json")
    assert proc.returncode == 0, proc.stderr
    listed = json.loads(proc.stdout)["plugins"]
    thermal = {p["name"]: p for p in listed["thermal"]}
    assert thermal["halfstep"]["ok"] and thermal["halfstep"]["origin"] == "flame-examples"
    assert thermal["halfstep"]["params"][0]["name"] == "halfstep.steps"
    assert not thermal["broken"]["ok"] and "DoesNotExist" in thermal["broken"]["error"]
    assert thermal["cg"]["ok"]  # the others still work
    for kind, name in (("neighbours", "sweep"), ("renderer", "npmarch")):
        plugin = {p["name"]: p for p in listed[kind]}[name]
        assert plugin["ok"] and plugin["origin"] == "flame-examples", plugin
    renderer = {p["name"]: p for p in listed["renderer"]}["npmarch"]
    assert [p["name"] for p in renderer["params"]] == ["npmarch.step"]


def test_external_thermal_solver_runs(plugin_dir):
    proc = run_flame(plugin_dir, "simulate", "--steps", "15", "--thermal", "halfstep", "--set", "halfstep.steps=3",
                     "--json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert data["heat"]["solver"] == "halfstep" and data["heat"]["iterations_total"] == 3 * 15
    assert "heat" in data["stages_run"]


# --------------------------------------------------------------------------- neighbour search
def test_external_neighbour_search_keeps_the_contract(plugin_dir):
    # The clouds built to break a search (tests/plugins/test_neighbours.py), boundary points
    # included: the example returns the contract's rows exactly.
    from test_neighbours import CLOUDS, assert_matches_contract

    search = installed(plugin_dir, "flame_sweep").SweepNeighbours()
    for name, cloud in CLOUDS.items():
        points, radius = cloud(np.random.default_rng(7))
        assert_matches_contract(search, points, radius)
        assert_matches_contract(search, points, radius, len(points) * 2 // 3)


def test_external_neighbour_search_runs_bit_identical_to_brute(plugin_dir, tmp_path):
    # The contract fixes the rows bit for bit and the particles' storage order does not depend
    # on the search (tests/solver/test_cell_order.py), so the whole run is identical.
    states = {}
    for name in ("brute", "sweep"):
        out = tmp_path / f"{name}.npz"
        proc = run_flame(plugin_dir, "simulate", "--steps", "15", "--seed", "3", "--neighbours", name,
                         "--save", str(out), "--json", "--quiet")
        assert proc.returncode == 0, proc.stderr
        assert json.loads(proc.stdout)["plugins"]["neighbours"] == name
        states[name] = np.load(out)
    assert states["brute"]["x"].shape[0] > 100
    for key in ("x", "v", "T", "rho"):
        assert np.array_equal(states["sweep"][key], states["brute"][key]), key


# --------------------------------------------------------------------------- renderer
@pytest.mark.parametrize("opacity", [3.0, 30.0])
def test_external_renderer_draws_the_raymarch_picture(plugin_dir, opacity):
    # Same inputs, same picture (the Renderer Protocol): the example against the built-in
    # marcher at the same step, on a synthetic column seen from above the horizon, thin gas
    # (no ray becomes opaque) and thick.
    from flamecli.render import Camera, Transfer, fit_camera
    from flamecli.render.colour import blackbody_ramp
    from flamecli.render.raymarch import OPAQUE
    from flamecli.render.synthetic import column
    from flamecli_plugins.renderers.raymarch import RaymarchRenderer

    volume = column()
    size = (40, 72)
    cam = fit_camera(Camera(elevation=20.0, azimuth=30.0), volume.grid.content_lo, volume.grid.content_hi, size)
    transfer = Transfer(blackbody_ramp(), opacity, exposure=1.5)
    got = installed(plugin_dir, "flame_npmarch").NumpyMarch(step=0.5).render(volume, cam, transfer, size)
    want = RaymarchRenderer(step=0.5).render(volume, cam, transfer, size)
    assert got.dtype == np.float32 and got.shape == (72, 40, 4)
    assert want[..., 3].max() > 0.5  # a picture worth comparing
    if want[..., 3].max() < OPAQUE:
        bound = 1e-6  # the same samples summed in the same order: float32 rounding (measured 0)
    else:
        # The built-in marcher stops a ray once its alpha passes OPAQUE, leaving out less than
        # 1 - OPAQUE of the brightest colour (measured 1.25e-3 at opacity 30, bound 1.46e-3).
        bound = (1.0 - OPAQUE) * transfer.lut[:, :3].max()
        assert want[..., 3].max() > OPAQUE - 0.01  # this case does reach it
    assert np.abs(got - want).max() <= bound


def test_external_renderer_writes_frames(plugin_dir, tmp_path):
    from PIL import Image

    out = tmp_path / "frames"
    proc = run_flame(plugin_dir, "render", "--steps", "4", "--every", "2", "--preroll", "0.3", "--size", "48x64",
                     "--renderer", "npmarch", "--set", "npmarch.step=2", "--out", str(out), "--json", "--quiet")
    assert proc.returncode == 0, proc.stderr
    manifest = json.loads(proc.stdout)
    used = manifest["plugins"]["renderer"]
    assert used["name"] == "npmarch" and used["distribution"] == "flame-examples"
    assert len(manifest["frames"]) == 2
    rgba = np.asarray(Image.open(out / manifest["frames"][-1]["file"]))
    assert rgba.shape == (64, 48, 4)
    alpha = rgba[..., 3]
    assert alpha[20:50, 16:32].max() > 100  # the flame, lit in the middle of the frame
    border = np.concatenate([alpha[0], alpha[-1], alpha[:, 0], alpha[:, -1]])
    assert border.max() == 0  # and a transparent background around it
