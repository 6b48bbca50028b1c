"""``flame render``: simulate and write frames (the work is :mod:`flamecli.render.run`)."""
from __future__ import annotations

from pathlib import Path

import click

from .options import check_memory, declared_option, pop_scene_options, scene_from_options, scene_options
from .exits import handle_errors, print_json
from ..io import probe_folder
from .rerun import check_rerun_options, pop_rerun_options, rerun_options
from .shared import MAX_SIM_SECONDS, run_recording


class _no_marker_only_folder:
    """A render that fails leaves no folder holding only the hidden ``.flamecli-render``
    marker: the marker goes, and so does the folder when this run made it."""

    def __init__(self, out_dir, existed: bool):
        self.out, self.existed = Path(out_dir), existed

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        from ..render.output import MARKER

        if exc_type is None or not self.out.is_dir():
            return False
        try:
            if [p.name for p in self.out.iterdir()] == [MARKER]:
                (self.out / MARKER).unlink()
                if not self.existed:
                    self.out.rmdir()
        except OSError:
            pass
        return False


# --------------------------------------------------------------------------- render
@click.command()
@scene_options
@rerun_options
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="Folder for frame_00000.png ..., manifest.json and the optional preview and flipbook.")
@declared_option("--duration", low=0.0, open_low=True, high=600.0, metavar="SECONDS", show_range=False,
                 help="Simulated seconds to render, in (0, 600]  [default: 4].")
@declared_option("--fps", default=30.0, low=0.0, open_low=True, high=240.0, show_default=True, show_range=False,
                 help="Frames per simulated second, in (0, 240]: frame k is the flame k/fps seconds after "
                      "the pre-roll, so playing the frames at this rate shows it at its real speed.")
@declared_option("--steps", kind=int, low=1, high=10_000_000, metavar="N",
                 help="Expert override: simulate N steps after the pre-roll (instead of --duration).")
@declared_option("--every", kind=int, low=1, high=10_000_000, metavar="K",
                 help="Expert override: render a frame every K steps (instead of 1/fps seconds).")
@declared_option("--preroll", low=0.0, high=600.0, unit="s", metavar="SECONDS",
                 help="Simulated seconds before the first frame (default: 4 particle lifetimes, a settled flame).")
@click.option("--size", default="auto", show_default=True, metavar="WxH|auto",
              help="Frame size in pixels; auto: the longer side 512, the other following the flame's aspect.")
@click.option("--renderer", default=None, metavar="NAME",
              help="gl (OpenGL texture slices, OSMesa/EGL), raymarch (CPU) or auto (gl where a context "
                   "can be created, else raymarch). Default: the preset's, else auto.")
@click.option("--ramp", default=None, metavar="NAME|FILE",
              help="Colour ramp: blackbody (default), thesis (bluer when hotter), or a PNG strip.")
@click.option("--camera", default=None, metavar="KEY=VALUE,...",
              help="distance=METRES|auto, elevation=DEGREES (above the horizon), azimuth=DEGREES (about "
                   "the vertical axis), fov=DEGREES (vertical field of view); e.g. "
                   "--camera elevation=15,azimuth=30,fov=35. Default: the flame upright and whole.")
@click.option("--preview", default=None, metavar="gif|apng", help="Also write an animated preview.")
@click.option("--flipbook", default=None, metavar="COLSxROWS",
              help="Also write a sprite sheet (flipbook.png + flipbook.json) of the last COLS*ROWS frames.")
@click.option("--format", "formats", default="png", show_default=True, metavar="png|exr|png,exr",
              help="Frame files: png (8-bit sRGB, straight alpha), exr (linear light, half float, "
                   "premultiplied alpha, for compositors; needs flamecli[exr]) or both.")
@click.option("--export", "exports", default=None, metavar="vdb,ply",
              help="Also write, per frame: vdb (OpenVDB volume: grids density, temperature, flame, "
                   "velocity) and/or ply (the particles: x y z vx vy vz temperature density; needs "
                   "flamecli[ply]).")
@click.option("--motion-vectors", is_flag=True,
              help="With --flipbook: also write flipbook_motion.png, each pixel's screen-space motion to "
                   "the next frame, in the flipbook's layout (encoding in flipbook.json).")
@click.option("--overwrite", is_flag=True, help="Allow writing into a non-empty folder this command did not make.")
@click.option("--json", "as_json", is_flag=True, help="Print the manifest as one JSON object on stdout.")
@click.option("--quiet", is_flag=True, help="No progress bar and no renderer notice.")
@handle_errors
def render(out_dir, duration, fps, steps, every, preroll, size, renderer, ramp, camera, preview, flipbook,
           formats, exports, motion_vectors, overwrite, as_json, quiet, **kwargs) -> None:
    """Simulate a flame and render it to PNG frames (RGBA, sRGB, straight alpha, transparent).

    By default 4 simulated seconds at 30 frames per second (--duration, --fps), after a
    pre-roll that lets the flame settle. The whole sequence is simulated first, so the
    voxel grid and the camera frame the flame's extent over all of it. Every file is
    written under a temporary name and renamed; manifest.json (the resolved scene, loadable
    as a preset, plugins and versions, timings, each frame's step and time, and the look
    metrics of `flame look`) is written last. --format exr, --export vdb,ply and
    --motion-vectors add files for compositors, renderers and game engines (docs/exports.md).
    """
    import math

    from ..lab.measure import default_preroll
    from ..render.run import run_render
    from ..solver import Simulation

    opts = pop_scene_options(kwargs)
    rerun_opts = pop_rerun_options(kwargs)
    check_rerun_options(rerun_opts)
    folder_existed = Path(out_dir).exists()
    probe_folder(out_dir, "--out")  # before the run, not after it
    scene = scene_from_options(opts)
    resolved = scene.resolve()
    dt = resolved["dt"]
    if preroll is None:
        preroll = min(default_preroll(resolved.params), MAX_SIM_SECONDS)
    check_memory(resolved.params, preroll + (steps * dt if steps is not None else duration or 4.0), opts)
    with run_recording(rerun_opts) as rec, _no_marker_only_folder(out_dir, folder_existed):
        manifest = run_render(
            lambda: Simulation(resolved, threads=opts.get("threads")),
            duration=duration, steps=steps, every=every, preroll=int(math.ceil(preroll / dt - 1e-9)),
            out_dir=out_dir, size=size,
            renderer=renderer or scene.plugins.get("renderer") or "auto", ramp=ramp or scene.ramp or "blackbody",
            camera=camera, fps=fps, preview=preview, flipbook=flipbook, overwrite=overwrite, quiet=quiet,
            settings=dict(resolved.params), formats=formats, exports=exports, motion_vectors=motion_vectors,
            on_start=None if rec is None else rec.begin,
            step_callback=rec,
            on_frame=None if rec is None else (lambda img, frame: rec.log_frame(img, frame["step"], sim_time=frame["sim_time"])))
    if rec is not None:
        manifest["recording"] = {"seconds": rec.seconds}
    if as_json:
        print_json(manifest)
        return
    ms = manifest["ms_per_frame"]
    click.echo(f"{manifest['sequence']['frame_count']} frames in {out_dir} ({manifest['renderer']['name']}, "
               f"{manifest['render']['size'][0]}x{manifest['render']['size'][1]})")
    click.echo(f"ms per frame: simulate {ms['simulate']:.1f}, splat {ms['splat']:.1f}, render {ms['render']:.1f}, "
               f"encode {ms['encode']:.1f}")
    click.echo(f"playback: {manifest['fps']:g} fps shows {manifest['simulated_seconds_per_playback_second']:.4g} "
               f"simulated seconds per second")
    exported = manifest.get("exports") or {}
    extra = [f for f in exported.get("formats", []) if f != "png"] + exported.get("exports", []) \
        + (["motion vectors"] if exported.get("motion_vectors") else [])
    if extra:
        click.echo(f"exports: {', '.join(extra)} (listed in manifest.json; docs/exports.md)")
