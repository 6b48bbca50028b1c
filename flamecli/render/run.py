"""The body of ``flame render``: :func:`run_render` (its options are parsed in :mod:`.options`).

The click command itself lives with the other commands (``flamecli/cli/flame.py``) and stays a
thin layer: it builds a simulation factory from the scene options and passes the parsed
options here.  Everything a user can get wrong raises :class:`~flamecli.config.params.BadInput`
with the option, the value and what was expected.

A sequence: ``preroll`` steps (not rendered; the flame establishes itself), then
``--duration`` simulated seconds at ``--fps`` frames per second: frame ``k`` is the state
``k / fps`` seconds after the pre-roll (the nearest step; ``frames[].time`` in the manifest
is the actual time after the pre-roll, ``frames[].sim_time`` the simulation's clock), so
playing the frames at ``--fps`` shows the flame at its simulated speed.  ``--steps`` and
``--every`` are the expert override (frame ``i`` after ``(i + 1) * every`` steps).  The
voxel grid and the camera are fitted once, to the flame's extent over the whole sequence.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from .. import __version__
from ..export.session import ExportSession
from ..config.params import BadInput
from . import output
from .camera import Camera, box_corners, fit_camera
from .colour import Transfer, parse_ramp, to_srgb8
from .select import select_renderer
from ..config.render import resolve_settings
from .volume import VolumeGrid, adaptive_radii, motion_samples, splat_particles
from .options import (DEFAULT_FPS, FPS_RANGE, SIZE_LIMITS, frame_schedule, number_in, parse_camera, parse_flipbook,
                      parse_preview, parse_size, positive_int)

MANIFEST_FORMAT = "flamecli.render/1"
#: Warn when more than this fraction of the particles falls outside the fitted grid.
CLIP_WARN_FRACTION = 0.005


# --------------------------------------------------------------------------- framing
#: ``--size auto``: the longer side in pixels; the other follows the flame's aspect.
AUTO_LONG_SIDE = 512
#: The grid and the camera frame the box of this percentile (and 100 minus it) of the
#: framed gas's splats (:func:`framed_gas`) over the whole sequence, but for its top, the
#: highest framed splat (decision: the tip is the flame's intermittent tongues, the highest
#: 0.1% of its gas, and the percentile flattened them against the frame's top edge;
#: docs/look.md, decision 13).
FRAME_PERCENTILE = 99.9
#: ... grown by this fraction of its size on every side (decision: the flickering tip pokes
#: above the percentile box for a frame or two; at resolution 4 the support radius alone, the
#: old margin, left it touching the frame's top edge)
FRAME_PAD = 0.05
#: A render keeps every frame's particles (float32 positions and temperatures) so that the
#: grid and the camera frame the whole sequence; refuse a render that would need more.
SNAPSHOT_BYTES_LIMIT = 4 * 2 ** 30
#: The camera frames gas whose light, at the centre of its splat, is at least this fraction
#: of the hottest thin gas's.
FRAME_GLOW = 0.01


def framed_gas(T: np.ndarray, spread: np.ndarray, transfer: Transfer, rs, t_vis: float) -> np.ndarray:
    """Which particles the camera frames: hotter than ``t_vis`` (what the look meter counts as
    visible), or glowing, at the centre of a splat widened ``spread`` times, with at least
    ``FRAME_GLOW`` of the hottest thin gas's light (the splat's central column ``1 / spread^2``)."""
    t = np.clip((np.asarray(T, np.float64) - rs.t_cool) / (rs.t_hot - rs.t_cool), 0.0, 1.0)
    return (np.asarray(T) > t_vis) | (transfer.glow(t) >= FRAME_GLOW * np.asarray(spread, np.float64) ** 2)


def auto_size(lo, hi, camera: Camera, long_side: int = AUTO_LONG_SIDE) -> tuple[int, int]:
    """A frame size whose aspect follows the box ``[lo, hi]`` as the camera sees it: the
    longer side ``long_side`` pixels, the other rounded to a multiple of 8."""
    _, right, up = camera.basis()
    corners = box_corners(lo, hi)
    w = float(np.ptp(corners @ right))
    h = float(np.ptp(corners @ up))
    if not (w > 0 and h > 0):
        return long_side, long_side
    lo_px, hi_px = SIZE_LIMITS
    if h >= w:
        return max(lo_px, min(hi_px, 8 * max(1, round(long_side * w / h / 8)))), long_side
    return long_side, max(lo_px, min(hi_px, 8 * max(1, round(long_side * h / w / 8))))


# --------------------------------------------------------------------------- the run
def run_render(sim_factory: Callable[[], Any], *, steps: int | None = None, every: int | None = None,
               duration: float | None = None, preroll: int = 100, out_dir: str | Path,
               size: Any = "auto", renderer: str = "auto", ramp: Any = "blackbody", camera: Any = None,
               fps: float = DEFAULT_FPS, preview: Any = None, flipbook: Any = None, overwrite: bool = False,
               quiet: bool = False, settings: Mapping[str, Any] | None = None,
               ramp_base_dir: str | Path | None = None, on_start: Callable | None = None,
               step_callback: Callable | None = None, on_frame: Callable | None = None,
               formats: Any = None, exports: Any = None, motion_vectors: bool = False,
               vdb_compression: str = "zip", vdb_velocity: bool = True, exr_channels: Any = ()) -> dict:
    """Simulate and render a sequence into ``out_dir``; returns the manifest (also written
    to ``out_dir/manifest.json``, last).

    The frames are ``--duration`` seconds at ``--fps`` (see :func:`frame_schedule`; ``steps``
    and ``every`` override).  The whole sequence is simulated first, keeping each frame's
    particles, so that the voxel grid and the camera frame the flame's extent over the whole
    sequence (a tip that flickers higher later is never cut off); then every frame is
    rendered with that one grid, camera and exposure.  ``size`` ``auto`` follows the flame's
    aspect (longer side :data:`AUTO_LONG_SIDE`).

    ``settings`` holds prefixed parameter values (``render.opacity``, ``gl.slices``,
    ``raymarch.step``) on top of those in the simulation's resolved ``params``.
    ``ramp`` is a built-in name, a PNG strip path or a list of ``[t, r, g, b]`` stops.
    Hooks (for recording the run): ``on_start(sim)`` once the simulation exists,
    ``step_callback(sim)`` after every step, ``on_frame(rgba8, frame)`` after every frame
    (``frame`` is the manifest's entry: file, step, time, particles).

    Exports (:mod:`flamecli.export`, docs/exports.md): ``formats`` ``png`` (default), ``exr``
    or both; ``exports`` ``vdb``, ``ply`` or both; ``motion_vectors`` (with ``flipbook``); each
    file is listed in its frame's ``files`` with format and channels (``vdb_compression``
    ``zip`` or ``none``; ``vdb_velocity`` adds a velocity grid; ``exr_channels``: extra EXR
    channels ``temperature``, ``Z``).  A missing library is a
    ``BadInput`` naming the extra to install, raised before the simulation starts.
    """
    from .look import PARTICLES_FILE, luminance, metrics_from_luminance

    t_start = time.perf_counter()
    preroll = positive_int("--preroll", preroll, 0)
    auto = size is None or str(size).lower() == "auto"
    width, height = (0, 0) if auto else parse_size(size)
    cam_spec = parse_camera(camera)
    sheet = parse_flipbook(flipbook)
    preview_kind = parse_preview(preview)
    # the exporters' libraries are checked here, before anything is simulated
    session = ExportSession.from_options(formats, exports, motion_vectors, flipbook=sheet, preview=preview_kind,
                                         vdb_compression=vdb_compression, vdb_velocity=vdb_velocity,
                                         exr_channels=exr_channels)
    fps = number_in("--fps", fps, *FPS_RANGE, "frames per second")
    colour_ramp = parse_ramp(ramp, base_dir=ramp_base_dir)
    say = output.stderr_say(quiet)

    sim = sim_factory()
    schedule = frame_schedule(float(sim.dt), duration=duration, fps=fps, steps=steps, every=every)
    n_frames = len(schedule)
    if sheet is not None:
        output.flipbook_frames(n_frames, *sheet)  # too few frames fails now, not after the run
    out = output.prepare_out_dir(out_dir, overwrite)
    session.start(out, n_frames, sheet)
    if on_start is not None:
        on_start(sim)
    values = {**dict(getattr(sim, "params", {}) or {}), **dict(settings or {})}
    rs = resolve_settings(values, sim.params, float(sim.h))
    splat_radius = float(sim.h) * rs.kernel_scale  # the render's reconstruction kernel
    transfer = Transfer(colour_ramp, rs.opacity, rs.exposure)
    # the temperature the picture makes visible (the look meter's particle silhouette)
    t_vis = rs.visible_temperature or rs.t_cool + transfer.visible_fraction() * (rs.t_hot - rs.t_cool)
    engine, engine_info = select_renderer(renderer, values, say=say)
    stage = {"preroll": 0.0, "simulate": 0.0, "splat": 0.0, "render": 0.0, "encode": 0.0,
             "export": 0.0, "preview": 0.0, "flipbook": 0.0}
    frames: list[dict] = []
    clip_warned = False
    from ..io import Progress

    # Speed (docs/speed.md): a helper thread writes the PNGs and computes the look meter (the
    # particle look from the fitted camera on, each frame's luminance as it is rendered) while
    # this thread renders; the same functions on the same arrays, so the same files and metrics.
    # The PNG encoder, zlib and the particle look's disc kernel release the GIL, and the
    # default flame's simulation and splat leave the second core idle.
    helper = ThreadPoolExecutor(max_workers=1, thread_name_prefix="flame-render")
    try:
        t0 = time.perf_counter()
        if preroll:
            sim.run(preroll, callback=step_callback)
        stage["preroll"] = time.perf_counter() - t0
        time_after_preroll = float(sim.time)
        start_step = int(sim.step_index)
        if sim.state.n == 0:
            raise BadInput(f"no particles after a pre-roll of {preroll} steps: increase --preroll")
        estimate = 16 * int(sim.state.n) * n_frames
        if estimate > SNAPSHOT_BYTES_LIMIT:
            raise BadInput(f"{n_frames} frames of about {sim.state.n:,} particles need about "
                           f"{estimate / 2 ** 30:.1f} GiB to keep while the sequence is framed "
                           f"(limit {SNAPSHOT_BYTES_LIMIT / 2 ** 30:.0f} GiB): shorten --duration or lower --fps")
        # pass 1: simulate the whole sequence, keeping each frame's particles
        snaps_x: list[np.ndarray] = []
        snaps_T: list[np.ndarray] = []
        snaps_r: list[np.ndarray] = []  # each frame's kernel radii (the particle silhouette's too)
        snaps_w: list[np.ndarray] = []  # each sample's share of its particle's gas (motion blur)
        # the camera's shutter, open for render.shutter of each frame's interval (docs/look.md, 15)
        interval = 1.0 / fps if steps is None and every is None else (schedule[1] - schedule[0] if n_frames > 1
                                                                          else schedule[0]) * float(sim.dt)
        shutter_time = rs.shutter * interval
        progress = Progress(n_frames, "simulating", quiet=quiet)
        try:
            for offset in schedule:
                t0 = time.perf_counter()
                sim.run(start_step + offset - int(sim.step_index), callback=step_callback)
                stage["simulate"] += time.perf_counter() - t0
                x_now = np.asarray(sim.state.x, dtype=np.float32).astype(np.float64)
                r_now = adaptive_radii(x_now, splat_radius, rs.kernel_neighbours, rs.kernel_max_scale)
                v_now = getattr(sim.state, "v", None)  # a plugin's state may have none: no blur
                if v_now is None and shutter_time > 0.0:
                    output.stderr_warn("flame render: the simulation state has no velocities: no motion blur")
                    shutter_time = 0.0
                x_now, owner, share = motion_samples(x_now, v_now if v_now is not None else np.zeros_like(x_now),
                                                     r_now, shutter_time)
                snaps_x.append(x_now.astype(np.float32))
                snaps_T.append(np.asarray(sim.state.T, dtype=np.float32)[owner])
                snaps_r.append(r_now[owner])
                snaps_w.append(share)
                frames.append({"file": output.FRAME_PATTERN.format(len(frames)), "step": int(sim.step_index),
                               "time": float(sim.time) - time_after_preroll, "sim_time": float(sim.time),
                               "particles": int(sim.state.n)})
                t0 = time.perf_counter()
                session.particles(len(frames) - 1, frames[-1], sim)  # PLY files; motion keeps velocities
                stage["export"] += time.perf_counter() - t0
                progress.update(1)
        finally:
            progress.close()
        # the grid and the camera hold the gas that glows in the picture: what the look meter
        # counts as visible, and the faint glow above it down to 1% of the hottest gas's light
        # (it must not touch the frame's edge), as the splat spreads it (a widened kernel shines
        # 1 / s^2 as bright at its centre): a cold particle flung far away, or a sparse wisp
        # high above the tip, must not shrink the flame in the picture (docs/look.md, 13)
        framed = [framed_gas(t, r / splat_radius, transfer, rs, t_vis) for t, r in zip(snaps_T, snaps_r)]
        visible = [x[m] for x, m in zip(snaps_x, framed)]
        glowing = any(len(x) for x in visible)
        if not glowing:  # nothing glows: frame all the gas
            framed = [np.ones(len(x), dtype=bool) for x in snaps_x]
        if not any(m.any() for m in framed):
            raise BadInput("the flame has no particles in any frame: nothing to render")
        # the grid and the camera frame the flame's extent over the whole sequence (fitted
        # once), less the rarest outliers: the box of the 0.1 to 99.9th percentile of the
        # glowing gas's splats (each out to its own kernel radius; a stray outside it is cut
        # off, and warned about below)
        gas = np.concatenate(visible if glowing else snaps_x)
        reach = np.concatenate([r[m] for r, m in zip(snaps_r, framed)])[:, None]
        box = np.stack([np.percentile(gas - reach, 100 - FRAME_PERCENTILE, axis=0),
                        np.percentile(gas + reach, FRAME_PERCENTILE, axis=0)])
        box[1, 1] = (gas[:, 1] + reach[:, 0]).max()  # the top: the highest glowing gas of the sequence (the tip)
        box = box + np.array([[-1.0], [1.0]]) * FRAME_PAD * (box[1] - box[0])
        # the grid holds every splat (out to the widest kernel radius); the camera frames the box
        widest = max((float(r.max()) for r in snaps_r if len(r)), default=splat_radius)  # radii >= splat_radius
        grid = VolumeGrid.fit(box, widest, rs.voxel_size, rs.margin, reach=0.0)
        if auto:
            width, height = auto_size(grid.content_lo, grid.content_hi, cam_spec)
        cam = fit_camera(cam_spec, grid.content_lo, grid.content_hi, (width, height))
        splat_args = dict(support_radius=splat_radius, particle_mass=float(sim.params["particle_mass"]),
                          rest_density=float(sim.params["rest_density"]), t_cool=rs.t_cool, t_hot=rs.t_hot)

        session.begin(grid=grid, camera=cam, size=(width, height), settings=rs, transfer=transfer,
                      engine=engine, frames=frames)
        times = [f["time"] for f in frames]
        radius = float(sim.params.get("emitter_radius", 0.0)) or None
        particle_look = helper.submit(_particle_look, snaps_x, snaps_T, t_vis, cam.view((width, height)),
                                      splat_radius, times, radius, (rs.t_cool, rs.t_hot), snaps_r, snaps_w)
        # pass 2: render every frame with the one grid, camera and transfer
        progress = Progress(n_frames, "rendering", quiet=quiet)
        writes, frame_luminance = [], []  # the helper's jobs, in frame order
        try:
            for i, frame in enumerate(frames):
                t1 = time.perf_counter()
                x, T = snaps_x[i].astype(np.float64), snaps_T[i].astype(np.float64)
                volume = splat_particles(grid, x, T, radii=snaps_r[i], weights=snaps_w[i], **splat_args)
                frame["clipped_particles"] = volume.clipped
                t2 = time.perf_counter()
                image = engine.render(volume, cam, transfer, (width, height))
                t3 = time.perf_counter()
                rgba8 = to_srgb8(image)
                if session.png:
                    writes.append(helper.submit(output.write_png, out / frame["file"], rgba8))
                frame_luminance.append(helper.submit(luminance, rgba8))
                t4 = time.perf_counter()
                session.frame(i, frame, image, volume)  # EXR from the float image, VDB from the voxels
                stage["export"] += time.perf_counter() - t4
                if on_frame is not None:
                    on_frame(rgba8, frame)
                stage["splat"] += t2 - t1
                stage["render"] += t3 - t2
                stage["encode"] += t4 - t3
                xv = visible[i]
                cut = int(np.any((xv < grid.lo) | (xv > grid.hi), axis=1).sum()) if len(xv) else 0
                if not clip_warned and len(xv) and cut > CLIP_WARN_FRACTION * len(xv) + 1:
                    clip_warned = True
                    output.stderr_warn(
                        f"flame render: frame {i} (step {frame['step']}): {cut} of {len(xv)} visible "
                        f"particles are outside the render grid and are cut off; raise render.margin")
                progress.update(1)
        finally:
            progress.close()
        t0 = time.perf_counter()
        for job in writes:  # every frame on disk (or its error raised) before anything reads them
            job.result()
        stage["encode"] += time.perf_counter() - t0
        runtime_info = dict(getattr(engine, "info", {}) or {})
        t0 = time.perf_counter()
        exports_meta = session.end()  # the motion-vector sheet
        stage["export"] += time.perf_counter() - t0
    except BaseException:
        helper.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        close = getattr(engine, "close", None)
        if close is not None:
            close()

    span = frames[-1]["time"] - frames[0]["time"]
    seconds_per_frame = span / (n_frames - 1) if n_frames > 1 else (frames[0]["time"] or float(sim.dt))
    t0 = time.perf_counter()
    try:  # what the look meter's two parts still take once the frames are rendered
        look = metrics_from_luminance([job.result() for job in frame_luminance], times, radius)  # look_of_frames
        look_particles, particles_file = particle_look.result()
    finally:
        helper.shutdown(wait=True, cancel_futures=True)
    output.atomic_write(out / PARTICLES_FILE, lambda fh: fh.write(particles_file))
    stage["look"] = time.perf_counter() - t0
    del frame_luminance, particle_look, particles_file, snaps_x, snaps_T, snaps_r, snaps_w, visible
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
                                           warn=output.stderr_warn, motion_vectors=exports_meta.get("motion"))
        stage["flipbook"] = time.perf_counter() - t0
    stage["total"] = time.perf_counter() - t_start

    scene = sim.scene.to_preset()
    scene.setdefault("plugins", {})["renderer"] = engine_info["name"]  # as resolved, not "auto"
    simulated = frames[-1]["time"] + seconds_per_frame
    manifest = {
        "format": MANIFEST_FORMAT,
        "flamecli_version": __version__,
        "scene": scene,
        "seed": _seed(sim),
        "params": dict(sim.params),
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
        "sequence": {"preroll_steps": preroll, "time_after_preroll": time_after_preroll,
                     "dt": float(sim.dt), "frame_count": n_frames,
                     "duration": None if steps is not None or every is not None else n_frames / fps,
                     "steps": int(sim.step_index) - start_step,
                     "every": None if n_frames < 2 else (schedule[1] - schedule[0])},
        "fps": fps,
        "simulated_seconds_per_frame": seconds_per_frame,
        "simulated_seconds_per_playback_second": seconds_per_frame * fps,
        "frames": frames,
        "particles_file": PARTICLES_FILE,
        "look": {**look, "particles": look_particles},
        "preview": preview_name,
        "exports": exports_meta,
        "flipbook": None if sheet_meta is None else {"image": output.FLIPBOOK_IMAGE,
                                                     "sidecar": output.FLIPBOOK_JSON,
                                                     "cols": sheet[0], "rows": sheet[1]},
        "stage_seconds": stage,
        "realtime_factor": stage["total"] / simulated if simulated > 0 else None,
        "ms_per_frame": {k: 1e3 * stage[k] / n_frames for k in ("simulate", "splat", "render", "encode")},
        "simulation": _report(sim),
    }
    output.write_json(out / output.MANIFEST, manifest)
    return manifest


def _particle_look(snaps_x, snaps_T, t_vis: float, view, splat_radius: float, times, radius,
                   glow: tuple[float, float], snaps_r, snaps_w) -> tuple[dict, bytes]:
    """The look meter's particle silhouette of the sequence, and the bytes of ``particles.npz``
    for ``flame look --particles`` (written once every frame is: a failed render leaves
    neither); ``glow``: the ramp's range, as its opacity (nothing at the cool end)."""
    from .look_particles import look_of_particle_snapshots, particles_npz

    look = look_of_particle_snapshots(snaps_x, snaps_T, t_vis, view, splat_radius, times, radius, glow,
                                      snaps_r, snaps_w)
    return look, particles_npz(snaps_x, snaps_T, t_vis, splat_radius, glow, snaps_r, snaps_w)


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
