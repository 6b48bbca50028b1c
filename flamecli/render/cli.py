"""The body of ``flame render``: option parsing helpers and :func:`run_render`.

The click command itself lives with the other commands (``flamecli/cli.py``) and stays a
thin layer: it builds a simulation factory from the scene options and passes the parsed
options here.  Everything a user can get wrong raises :class:`~flamecli.params.BadInput`
with the option, the value and what was expected.

A sequence: ``preroll`` steps (not rendered; the flame establishes itself), then
``steps`` more, rendering after every ``every`` steps, so frame ``i`` (from 0) shows the
state after ``preroll + (i + 1) * every`` steps and there are ``steps // every`` frames.
The voxel grid and the camera are fitted once, after the pre-roll.
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from .. import __version__
from ..params import BadInput
from . import output
from .camera import Camera, fit_camera
from .colour import Transfer, parse_ramp, to_srgb8
from .select import select_renderer
from .settings import resolve_settings
from .volume import VolumeGrid, splat_particles

MANIFEST_FORMAT = "flamecli.render/1"
SIZE_LIMITS = (8, 8192)
#: Warn when more than this fraction of the particles falls outside the fitted grid.
CLIP_WARN_FRACTION = 0.005


# --------------------------------------------------------------------------- parsing
def parse_size(text: Any) -> tuple[int, int]:
    """``--size WxH`` (e.g. ``512x512``) -> ``(width, height)``."""
    if isinstance(text, (tuple, list)) and len(text) == 2:
        w, h = text
    else:
        parts = str(text).lower().replace(" ", "").split("x")
        if len(parts) != 2 or not all(p.isdigit() for p in parts):
            raise BadInput(f"--size {text!r}: expected WIDTHxHEIGHT in pixels, e.g. 512x512")
        w, h = (int(p) for p in parts)
    lo, hi = SIZE_LIMITS
    if not (lo <= int(w) <= hi and lo <= int(h) <= hi):
        raise BadInput(f"--size {text!r}: width and height must each be in [{lo}, {hi}] pixels")
    return int(w), int(h)


_CAMERA_KEYS = ("distance", "elevation", "azimuth", "fov")


def parse_camera(text: Any) -> Camera:
    """``--camera distance=6,elevation=10,azimuth=30,fov=30`` -> :class:`Camera`; any subset
    of the keys, the rest default (distance ``auto``: fit the flame into the picture)."""
    if isinstance(text, Camera):
        return text
    if text is None or text == "":
        return Camera()
    if isinstance(text, Mapping):
        items = dict(text)
    else:
        items = {}
        for part in str(text).split(","):
            if not part.strip():
                continue
            if "=" not in part:
                raise BadInput(f"--camera {text!r}: expected KEY=VALUE pairs separated by commas "
                               f"(keys: {', '.join(_CAMERA_KEYS)}), e.g. distance=6,elevation=10")
            key, value = (s.strip() for s in part.split("=", 1))
            if key in items:
                raise BadInput(f"--camera {text!r}: {key!r} is given twice")
            items[key] = value
    unknown = set(items) - set(_CAMERA_KEYS)
    if unknown:
        raise BadInput(f"--camera {text!r}: unknown key(s) {', '.join(sorted(unknown))}; "
                       f"allowed: {', '.join(_CAMERA_KEYS)}")
    values: dict[str, Any] = {}
    for key, value in items.items():
        if key == "distance" and str(value).lower() == "auto":
            values[key] = None
            continue
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise BadInput(f"--camera {key}={value!r} is not a number"
                           + (" (or 'auto')" if key == "distance" else "")) from None
        if not math.isfinite(number):
            raise BadInput(f"--camera {key}={value!r} is not finite")
        values[key] = number
    try:
        return Camera(**values)
    except BadInput as exc:
        raise BadInput(f"--camera {text!r}: {exc}") from None


def parse_flipbook(text: Any) -> tuple[int, int] | None:
    """``--flipbook COLSxROWS`` (e.g. ``8x4``) -> ``(cols, rows)``; None/empty: no sheet."""
    if text is None or text == "":
        return None
    if isinstance(text, (tuple, list)) and len(text) == 2:
        cols, rows = text
    else:
        parts = str(text).lower().replace(" ", "").split("x")
        if len(parts) != 2 or not all(p.isdigit() for p in parts):
            raise BadInput(f"--flipbook {text!r}: expected COLSxROWS, e.g. 8x4")
        cols, rows = (int(p) for p in parts)
    if not (1 <= int(cols) <= 256 and 1 <= int(rows) <= 256):
        raise BadInput(f"--flipbook {text!r}: columns and rows must each be in [1, 256]")
    return int(cols), int(rows)


def parse_preview(text: Any) -> str | None:
    """``--preview gif|apng`` (or none)."""
    if text is None or text == "" or str(text).lower() == "none":
        return None
    kind = str(text).lower()
    if kind not in output.PREVIEWS:
        raise BadInput(f"--preview {text!r}: expected one of {', '.join(output.PREVIEWS)} (or none)")
    return kind


def _positive_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise BadInput(f"{name} {value!r}: expected an integer >= {minimum}")
    return int(value)


# --------------------------------------------------------------------------- the run
def run_render(sim_factory: Callable[[], Any], *, steps: int, every: int = 1, preroll: int = 100,
               out_dir: str | Path, size: Any = (512, 512), renderer: str = "auto",
               ramp: Any = "blackbody", camera: Any = None, fps: float = 30.0,
               preview: Any = None, flipbook: Any = None, overwrite: bool = False,
               quiet: bool = False, settings: Mapping[str, Any] | None = None,
               ramp_base_dir: str | Path | None = None, on_start: Callable | None = None,
               step_callback: Callable | None = None, on_frame: Callable | None = None) -> dict:
    """Simulate and render a sequence into ``out_dir``; returns the manifest (also written
    to ``out_dir/manifest.json``, last).

    ``settings`` holds prefixed parameter values (``render.opacity``, ``gl.slices``,
    ``raymarch.step``) on top of those in the simulation's resolved ``params``.
    ``ramp`` is a built-in name, a PNG strip path or a list of ``[t, r, g, b]`` stops.
    Hooks (for recording the run): ``on_start(sim)`` once the simulation exists,
    ``step_callback(sim)`` after every step, ``on_frame(rgba8, sim)`` after every frame.
    """
    t_start = time.perf_counter()
    steps = _positive_int("--steps", steps, 1)
    every = _positive_int("--every", every, 1)
    preroll = _positive_int("--preroll", preroll, 0)
    n_frames = steps // every
    if n_frames < 1:
        raise BadInput(f"--steps {steps} with --every {every} renders no frame: --steps must be at least --every")
    width, height = parse_size(size)
    cam_spec = parse_camera(camera)
    sheet = parse_flipbook(flipbook)
    preview_kind = parse_preview(preview)
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise BadInput(f"--fps {fps!r} is not a number") from None
    if not (math.isfinite(fps) and 0 < fps <= 1000):
        raise BadInput(f"--fps {fps!r} is out of range: allowed (0, 1000] frames per second")
    if sheet is not None:
        output.flipbook_frames(n_frames, *sheet)  # too few frames fails now, not after the run
    colour_ramp = parse_ramp(ramp, base_dir=ramp_base_dir)
    say = output.stderr_say(quiet)
    out = output.prepare_out_dir(out_dir, overwrite)

    sim = sim_factory()
    if on_start is not None:
        on_start(sim)
    values = {**dict(getattr(sim, "params", {}) or {}), **dict(settings or {})}
    rs = resolve_settings(values, sim.params, float(sim.h))
    transfer = Transfer(colour_ramp, rs.opacity)
    engine, engine_info = select_renderer(renderer, values, say=say)
    stage = {"preroll": 0.0, "simulate": 0.0, "splat": 0.0, "render": 0.0, "encode": 0.0,
             "preview": 0.0, "flipbook": 0.0}
    frames: list[dict] = []
    clip_warned = False
    try:
        t0 = time.perf_counter()
        if preroll:
            sim.run(preroll, callback=step_callback)
        stage["preroll"] = time.perf_counter() - t0
        time_after_preroll = float(sim.time)
        x0 = np.asarray(sim.state.x)
        if len(x0) == 0:
            raise BadInput(f"no particles after a pre-roll of {preroll} steps: the render grid is "
                           f"fitted to the flame then; increase --preroll")
        grid = VolumeGrid.fit(x0, float(sim.h), rs.voxel_size, rs.margin)
        # the camera frames the whole render grid, not just the flame after the pre-roll: a
        # tip that flickers higher later stays inside the picture (what leaves the grid is
        # cut off, and warned about below)
        cam = fit_camera(cam_spec, grid.lo, grid.hi, (width, height))
        splat_args = dict(support_radius=float(sim.h), particle_mass=float(sim.params["particle_mass"]),
                          rest_density=float(sim.params["rest_density"]), t_cool=rs.t_cool, t_hot=rs.t_hot)

        from ..cli_common import Progress

        progress = Progress(n_frames, "rendering", quiet=quiet)
        try:
            for i in range(n_frames):
                t0 = time.perf_counter()
                sim.run(every, callback=step_callback)
                t1 = time.perf_counter()
                x, T = np.asarray(sim.state.x), np.asarray(sim.state.T)
                volume = splat_particles(grid, x, T, **splat_args)
                t2 = time.perf_counter()
                image = engine.render(volume, cam, transfer, (width, height))
                t3 = time.perf_counter()
                name = output.FRAME_PATTERN.format(i)
                rgba8 = to_srgb8(image)
                output.write_png(out / name, rgba8)
                t4 = time.perf_counter()
                if on_frame is not None:
                    on_frame(rgba8, sim)
                stage["simulate"] += t1 - t0
                stage["splat"] += t2 - t1
                stage["render"] += t3 - t2
                stage["encode"] += t4 - t3
                frames.append({"file": name, "step": int(sim.step_index), "time": float(sim.time),
                               "particles": int(len(x)), "clipped_particles": volume.clipped})
                if not clip_warned and len(x) and volume.clipped > CLIP_WARN_FRACTION * len(x):
                    clip_warned = True
                    output.stderr_warn(
                        f"flame render: frame {i} (step {sim.step_index}): {volume.clipped} of {len(x)} "
                        f"particles are outside the render grid fitted after the pre-roll and are cut "
                        f"off; raise render.margin or --preroll")
                progress.update(1)
        finally:
            progress.close()
        runtime_info = dict(getattr(engine, "info", {}) or {})
    finally:
        close = getattr(engine, "close", None)
        if close is not None:
            close()

    seconds_per_frame = (frames[-1]["time"] - time_after_preroll) / n_frames
    preview_name = None
    if preview_kind:
        t0 = time.perf_counter()
        preview_name = output.write_preview(out, [f["file"] for f in frames], preview_kind, fps).name
        stage["preview"] = time.perf_counter() - t0
    sheet_meta = None
    if sheet is not None:
        t0 = time.perf_counter()
        sheet_meta = output.write_flipbook(out, frames, *sheet, fps=fps,
                                           simulated_seconds_per_frame=seconds_per_frame,
                                           warn=output.stderr_warn)
        stage["flipbook"] = time.perf_counter() - t0
    stage["total"] = time.perf_counter() - t_start

    scene = sim.scene.to_preset()
    scene.setdefault("plugins", {})["renderer"] = engine_info["name"]  # as resolved, not "auto"
    manifest = {
        "format": MANIFEST_FORMAT,
        "flamecli_version": __version__,
        "scene": scene,
        "seed": _seed(sim),
        "plugins": _plugin_versions(sim, engine_info),
        "renderer": {**engine_info, "info": runtime_info},
        "render": {
            "size": [width, height],
            "camera": cam.as_dict(),
            "transfer": transfer.describe(),
            "settings": rs.as_dict(),
            "grid": grid.as_dict(),
            "colour": "8-bit sRGB RGBA, straight (un-premultiplied) alpha, transparent background",
        },
        "sequence": {"preroll_steps": preroll, "steps": steps, "every": every,
                     "frame_count": n_frames, "time_after_preroll": time_after_preroll},
        "fps": fps,
        "simulated_seconds_per_frame": seconds_per_frame,
        "simulated_seconds_per_playback_second": seconds_per_frame * fps,
        "frames": frames,
        "preview": preview_name,
        "flipbook": None if sheet_meta is None else {"image": output.FLIPBOOK_IMAGE,
                                                     "sidecar": output.FLIPBOOK_JSON,
                                                     "cols": sheet[0], "rows": sheet[1]},
        "stage_seconds": stage,
        "ms_per_frame": {k: 1e3 * stage[k] / n_frames for k in ("simulate", "splat", "render", "encode")},
        "simulation": _report(sim),
    }
    output.write_json(out / output.MANIFEST, manifest)
    return manifest


def _seed(sim) -> int | None:
    scene = getattr(sim, "scene", None)
    for value in (getattr(scene, "seed", None), getattr(sim, "seed", None)):
        if value is not None:
            return int(value)
    return None


def _report(sim) -> dict:
    report = getattr(sim, "report", None)
    try:
        return dict(report()) if callable(report) else {}
    except Exception as exc:  # the manifest must still be written
        return {"error": f"{type(exc).__name__}: {exc}"}


def _plugin_versions(sim, engine_info: dict) -> dict:
    """Name and version of every plugin the run used."""
    from ..plugins import registry

    used: dict[str, Any] = {}
    plugins = dict(getattr(getattr(sim, "scene", None), "plugins", {}) or {})
    plugins.pop("renderer", None)
    reg = registry()
    for kind, name in plugins.items():
        try:
            info = reg.get(kind, name)
            used[kind] = {"name": name, "distribution": info.origin, "version": info.version}
        except BadInput:
            used[kind] = {"name": name, "distribution": None, "version": None}
    used["renderer"] = {"name": engine_info["name"], "requested": engine_info["requested"],
                        "distribution": engine_info["distribution"],
                        "version": engine_info["distribution_version"],
                        "plugin_version": engine_info["plugin_version"]}
    return used
