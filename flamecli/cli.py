"""``flame``: the command line, a thin layer over the Python API (:mod:`flamecli.api`).

stdout carries results (a table, or exactly one JSON object with ``--json``); progress,
compile notices and warnings go to stderr.  Exit codes: 0 success, 1 the run failed,
2 bad input, 130 interrupted (Ctrl-C or SIGTERM).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def _interrupted_while_starting(signum, frame):
    """Ctrl-C or SIGTERM while the command's modules load (a second or more on a busy
    machine): exit 130 with the project's answer, not a traceback from inside an import."""
    if "--json" in sys.argv[1:]:
        print('{"error": {"kind": "interrupted", "message": "interrupted", "stage": null, "step": null}}',
              flush=True)
    sys.stderr.write("flame: interrupted\n")
    raise SystemExit(130)


_interrupted_while_starting.flame_startup = True
if sys.argv and sys.argv[0].endswith(("/flame", "flamecli/__main__.py")):  # the command, not an import
    import signal as _signal

    _signal.signal(_signal.SIGINT, _interrupted_while_starting)
    _signal.signal(_signal.SIGTERM, _interrupted_while_starting)
    if sys.argv[1:2] == ["serve"]:
        # `flame serve` needs none of the modules below (numpy and numba alone take most of a
        # CPU second): its own small group, with the same error handling, so that the server
        # answers sooner (docs/serve.md, the start-to-first-answer target)
        from .serve.command import run_alone as _serve_alone

        _serve_alone()

import click  # noqa: E402

from . import __version__
from .cli_common import (
    FlameGroup,
    MAX_MEMORY_OPTION,
    Progress,
    atomic_path,
    check_memory,
    declared_option,
    handle_errors,
    parse_memory,
    probe_folder,
    probe_writable,
    pop_scene_options,
    print_json,
    scene_from_options,
    scene_options,
)
from .distributed import cluster_option, for_command, scratch_dir
from .params import BadInput
from .recording import chain, check_rerun_options, pop_rerun_options, recorder_from_options, rerun_options

SCHEMA_VERSION = 1


class _recording:
    """The run's rerun recorder (or None), closed as complete only when the block succeeds."""

    def __init__(self, opts, sim=None):
        self.opts, self.sim, self.rec = opts, sim, None

    def __enter__(self):
        self.rec = recorder_from_options(self.opts, self.sim)
        return self.rec

    def __exit__(self, exc_type, exc, tb):
        if self.rec is not None:
            self.rec.close(ok=exc_type is None)
        return False


@click.group(cls=FlameGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="flame")
def main() -> None:
    """Simulate, measure and render art-directable particle flames (Position Based Fluids with
    implicit heat diffusion, after Tashiro 2021).

    Four visual parameters, each 0..1, direct the flame: --volume, --height, --spread and
    --turbulence. Start from a preset (`flame presets`), change the knobs, and simulate:

    \b
        flame simulate --preset default --steps 200 --json
        flame simulate --height 0.8 --turbulence 0.5 --steps 300
        flame params          # every parameter, its unit, default and range
        flame plugins         # neighbour searches, thermal solvers, renderers
    """


# --------------------------------------------------------------------------- simulate
@main.command()
@scene_options
@rerun_options
@declared_option("--steps", kind=int, default=200, low=0, high=10_000_000, show_default=True,
                 help="Time steps to simulate (0: resolve and report only).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@click.option("--save", type=click.Path(dir_okay=False), default=None, metavar="FILE.npz",
              help="Save the final particle state (positions, velocities, temperatures, densities).")
@click.option("--save-preset", type=click.Path(dir_okay=False), default=None, metavar="FILE.toml",
              help="Save the run's scene as a preset; `--preset FILE.toml` runs it again.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@handle_errors
def simulate(steps: int, as_json: bool, save: str | None, save_preset: str | None, quiet: bool, **kwargs) -> None:
    """Simulate a flame for --steps time steps and report what happened.

    The report gives live particles, speed (wall_seconds exclude kernel compilation,
    reported as compile_seconds), the temperature range over every step, the flame's size
    (filtered bounding box normalised by the domain), deleted particles and the stages that
    ran, with their seconds.
    """
    from .solver import Simulation

    opts = pop_scene_options(kwargs)
    rerun_opts = pop_rerun_options(kwargs)
    if save is not None and not save.endswith(".npz"):
        raise BadInput(f"--save {save!r}: the file name must end in .npz")
    if save_preset is not None and not save_preset.endswith(".toml"):
        raise BadInput(f"--save-preset {save_preset!r}: the file name must end in .toml")
    check_rerun_options(rerun_opts)
    for flag, path in (("--save", save), ("--save-preset", save_preset)):
        if path is not None:
            probe_writable(path, flag)  # before the run, not after it
    scene = scene_from_options(opts)
    resolved = scene.resolve()
    check_memory(resolved.params, steps * resolved["dt"], opts)
    sim = Simulation(resolved, threads=opts.get("threads"))
    with _recording(rerun_opts, sim) as rec:
        progress = Progress(steps, "simulating", quiet)
        try:
            sim.run(steps, callback=chain(lambda s: progress.update(), rec))
        finally:
            progress.close()
    report = sim.report()
    if rec is not None:
        report["recording"] = {"file": rerun_opts.get("rerun"), "seconds": rec.seconds}
    result = {"schema_version": SCHEMA_VERSION, **report, "scene": sim.scene.to_preset(),
              "params": dict(sim.params)}
    if save is not None:
        import numpy as np

        with atomic_path(save) as tmp:
            np.savez(tmp, x=sim.state.x, v=sim.state.v, T=sim.state.T, rho=sim.state.rho,
                     step=sim.step_index, time=sim.time, params=json.dumps(sim.params))
        result["saved"] = save
    if save_preset is not None:
        from .presets import to_toml

        with atomic_path(save_preset) as tmp:
            tmp.write_text(to_toml(_saved_preset(sim, opts, save_preset)), encoding="utf-8")
        result["saved_preset"] = save_preset
    if as_json:
        print_json(result)
    else:
        _print_simulate_table(result)


def _saved_preset(sim, opts: dict, path: str) -> dict:
    """The run's scene as a preset named after its file, with the resolved values of every
    override and a description of what it changed (not the base preset's description)."""
    from pathlib import Path

    preset = sim.scene.to_preset()
    preset["params"] = {k: sim.params[k] for k in preset["params"]}
    changed = [f"--{k} {opts[k]:g}" for k in ("volume", "height", "spread", "turbulence", "dt", "conductivity")
               if opts.get(k) is not None]
    changed += [f"--{k} {opts[k]}" for k in ("mapper", "thermal", "neighbours") if opts.get(k)]
    changed += [f"--set {item}" for item in opts.get("sets") or ()]
    base = str(opts.get("preset") or "default")
    preset["description"] = (f"saved by `flame simulate` from preset {base!r}"
                             + (f" with {' '.join(changed)}" if changed else ""))
    preset["name"] = Path(path).stem
    return preset


def _print_simulate_table(r: dict) -> None:
    size = r["size"]
    rows = [
        ("particles", f"{r['particles']}"),
        ("steps", f"{r['steps']} ({r['simulated_seconds']:.4g} s simulated)"),
        ("speed", f"{r['steps_per_second'] or 0:.1f} steps/s, "
                  f"{r['particle_steps_per_second'] or 0:,.0f} particle-steps/s "
                  f"({r['threads']} threads)"),
        ("wall / compile", f"{r['wall_seconds']:.3f} s / {r['compile_seconds']:.3f} s"),
        ("temperature", f"{_num(r['temperature']['min'])} .. {_num(r['temperature']['max'])} K"),
        ("size (normalised)", f"lx {size['lx']:.4f}  ly {size['ly']:.4f}  lz {size['lz']:.4f}  "
                              f"width {size['width']:.4f}  spread {size['spread']:.4f}"),
        ("deleted", f"cooled {r['deleted']['cooled']}, walls {r['deleted']['walls']}"),
        ("finite", "yes" if r["finite"] else "NO"),
        ("stages run", ", ".join(r["stages_run"])),
    ]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        click.echo(f"{key:<{width}}  {value}")
    if "control" in r:
        for metric, loop in r["control"]["loops"].items():
            measured = "-" if loop["measured"] is None else f"{loop['measured']:.4f}"
            flag = "  SATURATED" if loop["saturated"] else ""
            param = "-" if loop["param_value"] is None else f"{loop['param_value']:.4g}"
            settled = "" if loop["settled_after_s"] is None else f", settled after {loop['settled_after_s']:.2f} s"
            click.echo(f"{'control ' + metric:<{width}}  {measured} (target {loop['target']:.4f}, "
                       f"via {loop['param']} = {param}{settled}){flag}")
    click.echo("stage seconds:")
    total = sum(r["stage_seconds"].values()) or 1.0
    for stage, secs in r["stage_seconds"].items():
        click.echo(f"  {stage:<20} {secs:9.4f}  {100 * secs / total:5.1f}%")


def _num(x) -> str:
    return "-" if x is None else f"{x:.2f}"


class _no_marker_only_folder:
    """A render that fails leaves no folder holding only the hidden ``.flamecli-render``
    marker: the marker goes, and so does the folder when this run made it."""

    def __init__(self, out_dir, existed: bool):
        self.out, self.existed = Path(out_dir), existed

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        from .render.output import MARKER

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
@main.command()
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

    from .measure import default_preroll
    from .render.cli import run_render
    from .solver import Simulation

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
    with _recording(rerun_opts) as rec, _no_marker_only_folder(out_dir, folder_existed):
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


# --------------------------------------------------------------------------- measure
@main.command()
@scene_options
@rerun_options
@click.option("--window", default="auto", show_default=True, metavar="auto|thesis|START:END",
              help="Steps measured: 'auto' starts after 4 particle lifetimes and lasts 10; 'thesis' is "
                   "steps 71-100 exactly; START:END in simulated seconds.")
@declared_option("--seeds", kind=int, low=1, high=1000, metavar="N",
                 help="Independent seeds --seed .. --seed+N-1 (default 5; 1 with --window thesis).")
@click.option("--sweep", default=None, metavar="NAME",
              help="Sweep a knob (volume, height, spread, turbulence) or any declared parameter; 'all' "
                   "sweeps every knob (the others at the scene's values) and reports linearity and "
                   "cross-talk as fractions of each metric's own range.")
@declared_option("--points", kind=int, default=11, low=2, high=1000, show_default=True, help="Points of a sweep.")
@click.option("--range", "value_range", default=None, metavar="LO:HI",
              help="Range of a parameter sweep (knobs: 0:1; parameters: 0.5x to 1.5x of the resolved value).")
@declared_option("--workers", kind=int, default=1, low=1, high=1024, show_default=True,
                 help="Processes for a sweep.")
@cluster_option
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@handle_errors
def measure(window, seeds, sweep, points, value_range, workers, cluster, as_json, quiet, **kwargs) -> None:
    """Measure a flame's size and turbulence (thesis 2.5.1), or sweep one knob or parameter.

    Size is the bounding box of the particles with at least 10% of N_max neighbours,
    normalised by the domain, per step over the window, reduced by the median and averaged
    over the seeds, each with its standard error over the seeds (the JSON key "stderr"; "-"
    for one seed, which has none). The turbulence metric is the RMS
    azimuthal (swirling) velocity in m/s. A sweep prints the thesis's table (3.4-3.6) with the
    straight-line R^2 of the knob's own metric and its cross-talk into the others.
    """
    from . import measure as m

    opts = pop_scene_options(kwargs)
    rerun_opts = pop_rerun_options(kwargs)
    scene = scene_from_options(opts)
    win = _checked_window(window)
    if seeds is None:
        seeds = 1 if win == "thesis" else m.DEFAULT_SEEDS
    check_rerun_options(rerun_opts)
    resolved = scene.resolve()
    check_memory(resolved.params, m.window_steps(win, resolved.params)[1] * resolved["dt"], opts)
    if sweep is None:
        with _recording(rerun_opts) as rec:
            # the recording follows the first seed's run
            state = {"first": None}

            def record(sim):
                if state["first"] is None:
                    state["first"] = sim
                    rec.begin(sim)
                if sim is state["first"]:
                    rec.log_step(sim)

            result = m.measure(scene, window=win, seeds=seeds, threads=opts.get("threads"),
                               callback=record if rec is not None else None)
        result.pop("per_seed")
        if len(result["seeds"]) < 2:  # one seed has no standard error: null, not 0
            result["stderr"] = {k: None for k in result["stderr"]}
        if as_json:
            print_json(result)
        else:
            _print_measure(result)
        return
    if rerun_opts.get("rerun") or rerun_opts.get("rerun_connect"):
        raise BadInput("--rerun records one run; it cannot be combined with --sweep")
    if sweep == "all":
        from . import calibration as cal

        ex = for_command(cluster, workers, scenes=[scene], quiet=quiet)  # local processes or a Dask cluster
        progress = Progress(4 * points, "sweeping every knob", quiet)
        try:
            checks = cal.check_sweeps(scene, points, seeds, ex, window=win, progress=progress.update)
        finally:
            progress.close()
            ex.close()
        summary = cal.summary_rows(checks)
        if as_json:
            print_json({"summary": summary, "sweeps": checks})
        else:
            _print_summary(summary)
        return
    values = _sweep_values(scene, sweep, points, value_range)
    from .scene import KNOBS

    for v in values:  # the sweep's largest flame must fit too
        at = scene.with_changes(knobs={sweep: v}) if sweep in KNOBS else scene.with_changes(overrides={sweep: v})
        p = at.resolve().params
        check_memory(p, m.window_steps(win, p)[1] * p["dt"], opts)
    ex = for_command(cluster, workers, scenes=[scene], quiet=quiet)
    progress = Progress(len(values), f"sweeping {sweep}", quiet)
    try:
        result = m.sweep(scene, sweep, values, window=win, seeds=seeds, workers=ex, progress=progress.update)
    finally:
        progress.close()
        ex.close()
    _cross_talk_of_range(result)
    if as_json:
        print_json(result)
    else:
        _print_sweep(result)


#: The longest simulated time any command runs (--window, --preroll, --duration), seconds.
MAX_SIM_SECONDS = 600.0


def _checked_window(text):
    """--window START:END within [0, MAX_SIM_SECONDS] seconds, NaN and infinities refused by name."""
    from .measure import parse_window
    from .params import Param

    parts = str(text).split(":")
    if len(parts) == 2:
        bound = Param("window", 0.0, "", "s", 0.0, MAX_SIM_SECONDS)
        for label, value in zip(("START", "END"), parts):
            bound.coerce(value.strip(), where=f"--window {text}: {label}")
    return parse_window(text)


def _sweep_values(scene, name, points, value_range):
    import numpy as np

    from .scene import KNOB_SPACE, KNOBS, full_space
    from .plugins import registry

    if name in KNOBS:
        lo, hi = 0.0, 1.0
    else:
        space = full_space(registry())
        param = space[name]
        if param.kind not in (int, float) or param.choices is not None:
            raise BadInput(f"--sweep {name}: only numeric parameters can be swept")
        base = scene.resolve()[name]
        lo, hi = 0.5 * base, 1.5 * base
    if value_range:
        try:
            lo, hi = (float(t) for t in value_range.split(":"))
        except ValueError:
            raise BadInput(f"--range {value_range!r}: expected LO:HI") from None
        declared = KNOB_SPACE[name] if name in KNOBS else param
        for label, value in (("LO", lo), ("HI", hi)):
            declared.coerce(value, where=f"--range {value_range}: {label} ({name})")
    values = np.linspace(lo, hi, points)
    if name not in KNOBS and param.kind is int:
        values = np.unique(np.round(values).astype(int))
    return [v.item() for v in values]


def _cross_talk_of_range(result) -> None:
    """Cross-talk as a fraction of each metric's range, as in --sweep all and the README: a
    one-knob sweep does not measure the other knobs, so the range is the one they aim at
    (:data:`flamecli.targets.RANGES`)."""
    from .targets import RANGES

    for metric, c in result["analysis"].get("cross_talk", {}).items():
        if c.get("of_own_range") is None and metric in RANGES:
            lo, hi = RANGES[metric]
            c["of_own_range"] = c["change"] / (hi - lo)


def _print_summary(rows) -> None:
    click.echo(f"  {'knob':<11} {'metric':<18} {'R^2':>7} {'max dev':>8}  cross-talk (fraction of own range)")
    for row in rows:
        ct = ", ".join(f"{m} {v:+.3f}" if v is not None else f"{m} -" for m, v in row["cross_talk"].items())
        click.echo(f"  {row['knob']:<11} {row['metric']:<18} {row['r2']:7.4f} {100 * row['max_deviation']:7.1f}%  {ct}")


def _print_measure(r):
    size, err = r["size"], r["stderr"]
    w = r["window"]
    click.echo(f"window  steps {w['start_step']}-{w['end_step']} ({w['start_seconds']:.3f}-{w['end_seconds']:.3f} s), "
               f"seeds {r['seeds'][0]}..{r['seeds'][-1]}")
    one_seed = len(r["seeds"]) < 2
    for k in ("lx", "ly", "lz", "width", "spread", "turbulence_metric"):
        value = size[k] if k in size else r[k]
        spread = "  +- -  (one seed: no standard error)" if one_seed else f"  +- {err[k]:.5f}"
        click.echo(f"{k:<18} {value:10.5f}{spread}")
    click.echo(f"{'steps/s':<18} {r['steps_per_second']:10.1f}")


def _print_sweep(r):
    cols = ("lx", "ly", "lz", "width", "spread", "turbulence_metric", "steps_per_second")
    widths = [max(10, len(c)) for c in cols]
    click.echo(f"{r['name']:>10} " + " ".join(f"{c:>{w}}" for c, w in zip(cols, widths)))
    for row in r["rows"]:
        click.echo(f"{row['value']:>10.4g} " + " ".join(f"{row[c]:>{w}.4f}" for c, w in zip(cols, widths)))
    a = r["analysis"]
    if "own_metric" in a:
        lin = a["linearity"]
        click.echo(f"\n{r['name']} -> {a['own_metric']}: R^2 {lin['r2']:.4f}, largest deviation from the line "
                   f"{100 * lin['max_deviation']:.1f}% of its range")
        for metric, c in a["cross_talk"].items():
            of_range = "-" if c.get("of_own_range") is None else f"{100 * c['of_own_range']:+.1f}% of its range"
            click.echo(f"cross-talk into {metric}: {c['change']:+.5f} over the sweep ({of_range})")


# --------------------------------------------------------------------------- calibrate
@main.command()
@click.option("--preset", default="default", show_default=True, metavar="NAME|PATH",
              help="Scene whose solver settings the calibration is fitted for.")
@click.option("--out", type=click.Path(dir_okay=False), default=None, metavar="FILE",
              help="Where to write the calibration (default: print the tables only, write nothing).")
@declared_option("--points", kind=int, default=6, low=3, high=100, show_default=True, help="Controlled runs per knob.")
@declared_option("--lifetimes", default=40.0, low=0.0, open_low=True, high=1000.0, show_default=True,
                 help="Length of each controlled run, in particle lifetimes.")
@declared_option("--grid-levels", kind=int, default=3, low=0, high=20, show_default=True,
              help="Also run controlled flames at every combination of the knobs at this many levels "
                   "(3: 0, 0.5, 1; 81 runs) for the interactions; 0: separable compensation only.")
@declared_option("--refine", dest="refine_passes", kind=int, default=1, low=0, high=100, show_default=True,
              help="Refinement passes: measure the open-loop flame at every grid node through the "
                   "new calibration and correct it onto the targets (81 measurements a pass).")
@declared_option("--refine-seeds", kind=int, default=5, low=1, high=1000, show_default=True,
              help="Seeds of each refinement measurement (the default window).")
@click.option("--plan", "plan", type=click.Path(exists=True, dir_okay=False), default=None, metavar="FILE.toml",
              help="Refinement plan: which grid nodes the passes measure (levels, one knob's own levels, "
                   "only some nodes, only new ones, full steps; see docs/calibration.md). Default: every "
                   "node at the levels so far.")
@declared_option("--jacobian-seeds", kind=int, default=4, low=0, high=1000, show_default=True,
              help="Seeds of the Jacobian measurement before the first refinement pass (18 "
                   "measurements; 0: the curves' secants instead). A --start-from file's is kept.")
@click.option("--start-from", "start_from", type=click.Path(exists=True, dir_okay=False), default=None,
              metavar="FILE", help="Skip the controlled runs: refine and check this calibration instead.")
@declared_option("--check-points", kind=int, default=6, low=0, high=1000, show_default=True,
              help="Points per knob of the before/after linearity sweeps (0: skip them).")
@declared_option("--check-seeds", kind=int, default=2, low=1, high=1000, show_default=True,
                 help="Seeds of the check sweeps.")
@declared_option("--workers", kind=int, low=1, high=1024, help="Processes (default: all cores).")
@MAX_MEMORY_OPTION
@cluster_option
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@handle_errors
def calibrate(preset, out, points, lifetimes, grid_levels, refine_passes, refine_seeds, plan, jacobian_seeds,
              start_from, check_points, check_seeds, workers, max_memory, cluster, as_json, quiet) -> None:
    """Fit the calibrated mapper to this solver, and show linearity before and after.

    For each knob, a sweep of flames held at the knobs' linear targets by the feedback
    controller (the other knobs at 0.5) records the physical parameters they need; monotone
    curves per knob with compensation for the knobs' interactions are fitted to those, and
    a grid of controlled runs over the knobs' combinations carries their interactions.
    Each refinement pass then measures the open-loop flame at every grid node and corrects
    the calibration there onto the targets (one Newton step, on a Jacobian measured first). Then each knob is swept with
    the thesis mapper (before) and the new calibration (after): straight-line R^2 of its
    own metric and cross-talk into the others, as a fraction of their own ranges. Use the result with --calibration FILE (or ship it as
    flamecli/data/calibration.json).
    """
    import os

    from . import calibration_run
    from .presets import load_preset

    if out:
        probe_writable(out, "--out")  # before the run (a full calibration takes over half an hour)
    settings = calibration_run.Settings(points, lifetimes, grid_levels, refine_passes, refine_seeds, jacobian_seeds,
                                        check_points, check_seeds)
    job = calibration_run.prepare(load_preset(preset), settings, plan=plan, start_from=start_from)
    check_memory(job.largest_params, job.memory_seconds, {"max_memory": max_memory})
    workers = for_command(cluster, workers or os.cpu_count() or 1, scenes=[job.scene], quiet=quiet)
    progress = Progress(job.total, "calibrating", quiet)
    try:
        data, result = calibration_run.run(job, workers, progress.update, scratch_dir(workers))
    finally:
        progress.close()
        workers.close()
    if out:
        with atomic_path(out) as tmp:
            tmp.write_text(json.dumps(data, indent=1))
        result["written"] = out
    if as_json:
        print_json(result)
        return
    for i, res in enumerate(result.get("refine_residuals", [])):
        click.echo(f"grid nodes before refinement pass {i + 1} (measured - target, % of range): "
                   + ", ".join(f"{m} rms {100 * r['rms']:.1f} max {100 * r['max']:.1f}" for m, r in res.items()))
    for label in ("before", "after"):
        if label not in result:
            continue
        click.echo(f"{label} ({'thesis mapper' if label == 'before' else 'calibrated mapper'}):")
        _print_summary(result[label])
    if result["saturated_runs"]:
        click.echo(f"saturated controlled runs: {len(result['saturated_runs'])}", err=True)
    if out:
        click.echo(f"written: {out}")


# --------------------------------------------------------------------------- params / plugins / presets
@main.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def params(as_json: bool) -> None:
    """List every declared parameter: name, unit, default, allowed range, description.

    Plugin parameters are listed as PLUGIN.KEY. Set any of them with --set KEY=VALUE or in
    a preset's [params] table.
    """
    from .plugins import registry
    from .scene import KNOB_SPACE, full_space

    space = full_space(registry())
    entries = [p.as_dict() for p in KNOB_SPACE] + [p.as_dict() for p in space]
    if as_json:
        print_json({"params": entries})
        return
    group = None
    for e in entries:
        if e["group"] != group:
            click.echo(f"{'' if group is None else chr(10)}[{e['group']}]")  # no blank first line
            group = e["group"]
        unit = f" {e['unit']}" if e["unit"] else ""
        click.echo(f"  {e['name']:<24} {e['default']!s:<10}{unit:<10} {e['range']}")
        click.echo(f"      {e['description']}")


@main.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def plugins(as_json: bool) -> None:
    """List every plugin by kind, with the package that registered it and its parameters.

    Plugins are found through the entry-point groups flamecli.neighbours, flamecli.thermal,
    flamecli.mapper and flamecli.renderer; a plugin that fails to load is listed with its
    error and the others still work.
    """
    from .plugins import KINDS, registry

    reg = registry()
    out = {kind: [] for kind in KINDS}
    for e in reg.all():
        out[e.kind].append({
            "name": e.name, "origin": e.origin, "version": e.version, "ok": e.ok, "error": e.error,
            "params": [dict(p.as_dict(), name=f"{e.name}.{p.name}") for p in getattr(e.cls, "params", ())],
            "description": (e.cls.__doc__ or "").strip().splitlines()[0] if e.ok and e.cls.__doc__ else "",
        })
    if as_json:
        print_json({"plugins": out})
        return
    for kind in KINDS:
        click.echo(f"{kind}:")
        for e in out[kind]:
            status = "" if e["ok"] else f"  FAILED TO LOAD: {e['error']}"
            click.echo(f"  {e['name']:<10} ({e['origin']} {e['version']}){status}")
            if e["description"]:
                click.echo(f"      {e['description']}")
            for p in e["params"]:
                click.echo(f"      {p['name']:<22} {p['default']!s:<10} {p['range']}  {p['description']}")


@main.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def presets(as_json: bool) -> None:
    """List the built-in presets with their descriptions (use with --preset NAME)."""
    from .presets import list_presets

    items = list_presets()
    if as_json:
        print_json({"presets": items})
        return
    width = max(len(i["name"]) for i in items)
    for i in items:
        click.echo(f"{i['name']:<{width}}  {i['description']}")


# --------------------------------------------------------------------------- bench
@main.group()
def bench() -> None:
    """Benchmarks: solver speed (`speed`), cost and memory as particles grow (`scale`), rendering
    speed (`render`), cost against error (`trade`), the look of every preset (`look`)."""


@bench.command("speed")
@click.option("--case", "cases", multiple=True, type=click.Choice(["default", "large", "dambreak"]),
              help="Case(s) to run (repeatable; default: all three).")
@declared_option("--particles", kind=int, low=8, high=50_000_000,
                 help="Particles for `large` (live, default 100000) and `dambreak` (default 80000).")
@declared_option("--iterations", kind=int, low=1, high=100,
                 help="PBF iterations (default: the case's own, 3 for flames, 4 for dambreak).")
@declared_option("--steps", kind=int, low=1, high=100_000, help="Timed steps per repeat (default per case).")
@declared_option("--repeats", kind=int, default=3, low=1, high=1000, show_default=True,
                 help="Repeats; the median is reported.")
@declared_option("--threads", kind=int, low=1, high=4096, help="Worker threads (default: all cores).")
@MAX_MEMORY_OPTION
@click.option("--peer-python", default=None, metavar="PATH",
              help="An interpreter with taichi installed, for Taichi's dam break beside ours (default: this one; "
                   "skipped where it has no taichi).")
@click.option("--json", "as_json", is_flag=True, help='Print one JSON object {"cases": {NAME: ...}}.')
@handle_errors
def bench_speed(cases, particles, iterations, steps, repeats, threads, max_memory, peer_python, as_json) -> None:
    """Particle-steps per second with the time split by stage (medians after warm-up), and the
    bytes of memory per particle (each case runs in a fresh process).

    \b
    default   the `thesis` preset's flame (about 1,250 live particles)
    large     the same flame scaled to --particles live particles (emitter R ~ sqrt(n), eq. 2.48)
    dambreak  PBF only: a cube of --particles fluid particles in a box, 4 iterations; Taichi's
              dam break (shared/peers/taichi_pbf3d.py) runs beside it when taichi is installed
    """
    from .bench import DAMBREAK_DEFAULT, run_measured, run_peer
    from .bench import check_memory as check_bench_memory

    names = list(dict.fromkeys(cases)) or ["default", "large", "dambreak"]
    for name in names:  # every case must fit before the first one starts
        check_bench_memory(name, particles, parse_memory(max_memory))
    results = {}
    for name in names:
        print(f"flame bench speed: {name} ...", file=sys.stderr, flush=True)
        r = run_measured(name, particles=particles, iterations=iterations, steps=steps, repeats=repeats,
                         threads=threads)
        if name == "dambreak":
            peer = run_peer(particles or DAMBREAK_DEFAULT, threads=r["threads"], python=peer_python)
            r["taichi"] = peer
            r["ratio_to_taichi"] = r["particle_steps_per_second"] / peer["psps"] if "psps" in peer else None
        results[name] = r
    if as_json:
        print_json({"cases": results})  # the same shape for one case or several
        return
    for name, r in results.items():
        click.echo(f"{name}: {r['particles']:,.0f} particles, {r['steps_per_second']:.1f} steps/s, "
                   f"{r['particle_steps_per_second']:,.0f} particle-steps/s ({r['threads']} threads), "
                   f"{r['memory']['bytes_per_particle'] or 0:,.0f} bytes/particle "
                   f"(peak {r['memory']['peak_bytes'] / 2 ** 20:,.0f} MiB)")
        total = sum(r["stage_seconds_per_step"].values()) or 1.0
        for stage, secs in r["stage_seconds_per_step"].items():
            click.echo(f"    {stage:<20} {1000 * secs:8.3f} ms/step  {100 * secs / total:5.1f}%")
        if "taichi" in r:
            peer = r["taichi"]
            click.echo(f"    taichi {peer.get('version', '')}: " + (f"{peer['psps']:,.0f} particle-steps/s; "
                       f"ours is x{r['ratio_to_taichi']:.2f}" if "psps" in peer else f"skipped: {peer['skipped']}"))


@bench.command("scale")
@click.option("--size", "sizes", multiple=True, type=int, metavar="N",
              help="Particle counts (repeatable; default 10000 30000 100000 300000 1000000).")
@click.option("--case", type=click.Choice(["large", "dambreak"]), default="large", show_default=True,
              help="The full flame step with heat (large) or PBF only (dambreak).")
@declared_option("--steps", kind=int, default=3, low=1, high=100_000, show_default=True, help="Timed steps per size.")
@declared_option("--preroll", kind=int, low=0, high=100_000,
                 help="Pre-roll steps of the flame before timing (default: the large case's 90).")
@declared_option("--threads", kind=int, low=1, high=4096, help="Worker threads (default: all cores).")
@MAX_MEMORY_OPTION
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def bench_scale(sizes, case, steps, preroll, threads, max_memory, as_json) -> None:
    """Particle-steps per second and peak memory as the particle count grows (each size in a
    fresh process): a flat cost per particle means no super-linear term."""
    from .bench import SCALE_SIZES, run_scale
    from .bench import check_memory as check_bench_memory

    sizes = tuple(sizes) or SCALE_SIZES
    for n in sizes:
        if n < 8:
            raise BadInput(f"--size {n}: at least 8 particles")
        check_bench_memory(case, n, parse_memory(max_memory))
    say = lambda row: print(f"flame bench scale: {row['particles']:,.0f} particles: "  # noqa: E731
                            f"{row['particle_steps_per_second']:,.0f} particle-steps/s", file=sys.stderr, flush=True)
    result = run_scale(sizes, case=case, steps=steps, threads=threads, preroll=preroll, progress=say)
    if as_json:
        print_json(result)
        return
    click.echo(f"{'particles':>10} {'particle-steps/s':>17} {'ns/particle-step':>17} {'ms/step':>9} "
               f"{'peak MiB':>9} {'bytes/particle':>15}")
    for row in result["sizes"]:
        click.echo(f"{row['particles']:>10,.0f} {row['particle_steps_per_second']:>17,.0f} "
                   f"{row['ns_per_particle_step']:>17,.0f} {row['ms_per_step']:>9.1f} "
                   f"{row['peak_bytes'] / 2 ** 20:>9,.0f} {row['bytes_per_particle'] or 0:>15,.0f}")


@bench.command("render")
@click.option("--size", "sizes", multiple=True, default=("256x256", "512x512"), show_default=True,
              help="Frame sizes (repeatable).")
@click.option("--renderer", "renderers", multiple=True, default=("raymarch", "gl"), show_default=True,
              help="Renderers (repeatable).")
@declared_option("--particles", kind=int, default=1250, low=1, high=10_000_000, show_default=True,
                 help="Particles of the flame-like cloud.")
@declared_option("--repeats", kind=int, default=10, low=1, high=10_000, show_default=True, help="Frames timed per case.")
@click.option("--default/--no-default", "default_render", default=True,
              help="Also time `flame render --preset default` (on by default) with its default options (JSON key `default`; "
                   "`default.realtime_factor`: its wall seconds, compilation excluded, over the simulated seconds "
                   "it covers, pre-roll plus duration).")
@click.option("--default-set", "default_sets", multiple=True, metavar="KEY=VALUE",
              help="A --set for that default render, e.g. --default-set resolution=8 (repeatable).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def bench_render_cmd(sizes, renderers, particles, repeats, default_render, default_sets, as_json) -> None:
    """Milliseconds per frame for each renderer and size, PNG encoding reported separately; and
    the default render's wall time against the simulated time it covers."""
    from .render.bench import bench_default_render, bench_render, format_bench
    from .render.cli import parse_size

    result = bench_render(tuple(parse_size(s) for s in sizes), tuple(renderers), particles=particles,
                          repeats=repeats)
    if default_render:
        print("flame bench render: timing flame render --preset default ...", file=sys.stderr, flush=True)
        result["default"] = bench_default_render(default_sets)
    if as_json:
        print_json(result)
    else:
        click.echo(format_bench(result))


def _register_inspect() -> None:
    from . import cli_inspect, cli_look

    cli_inspect.register(main, bench)
    cli_look.register(main, bench)


_register_inspect()


def _register_serve() -> None:
    # `flame serve` (flamecli/serve/command.py): only click here; FastAPI and uvicorn (the
    # [serve] extra) are imported when the command runs
    from .serve import command

    command.register(main)


_register_serve()


def _register_batch() -> None:
    # `flame batch FILE` (flamecli/cli_batch.py): jobs of flamecli.jobs, locally or on Dask
    from .cli_batch import register

    register(main)


_register_batch()


if __name__ == "__main__":  # python -m flamecli.cli
    sys.exit(main())
