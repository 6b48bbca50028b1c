"""The ``options`` of a job, one check per kind (render, simulate, measure), each against the
declarations of the command it runs: the render options by the parse functions of
:mod:`flamecli.render.run` and :mod:`flamecli.export`, the measure window by
:mod:`flamecli.lab.measure`.  Each returns ``(options, frames, simulated seconds)``: what
the job keeps, normalised, and what :func:`flamecli.runs.jobs.validate_job` checks the
limits on."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from ..config.params import BadInput
from .job_values import (SIMULATE_DEFAULT_STEPS, JobError, Limits,
                         cli_text, integer, is_number, number, refuse_path)

def render_options(opts: dict, params, limits: Limits, allow_paths: bool, reg):
    from ..render import options as render_cli
    from ..render.colour import BUILTIN_RAMPS
    from ..render.options import parse_camera, parse_flipbook, parse_preview, parse_size

    out: dict[str, Any] = {}
    dt = float(params["dt"])
    if "size" in opts:
        size = opts["size"]
        if not isinstance(size, (str, list)):
            raise JobError("options.size", f"{size!r} has the wrong type: expected \"WxH\", [W, H] or auto")
        try:
            w, h = (0, 0) if size == "auto" else parse_size(size)  # auto: the longer side 512
        except BadInput as exc:
            raise JobError("options.size", str(exc)) from None
        if w > limits.max_side or h > limits.max_side:
            raise JobError("options.size", f"{w}x{h} is over the limit: width and height must each be in "
                                           f"[8, {limits.max_side}] pixels")
        out["size"] = "auto" if size == "auto" else f"{w}x{h}"
    fps_low, fps_high = render_cli.FPS_RANGE
    if "fps" in opts:
        out["fps"] = number("options.fps", opts["fps"], fps_low, fps_high, low_open=True,
                            unit="frames per second")
    fps = out.get("fps", render_cli.DEFAULT_FPS)
    if "duration" in opts and ("steps" in opts or "every" in opts):
        raise JobError("options.duration", "give duration (and fps), or the expert steps/every, not both")
    if "steps" in opts or "every" in opts:
        for key in ("steps", "every"):
            if key in opts:
                out[key] = integer(f"options.{key}", opts[key], 1)
        every = out.get("every", 1)
        steps = out.get("steps", every)
        frames = steps // every
        if frames < 1:
            raise JobError("options.steps", f"{steps} with every {every} renders no frame: steps must be "
                                            f"at least every")
        seconds = steps * dt
        if seconds > limits.max_duration:
            raise JobError("options.steps", f"{steps} steps of {dt:g} s is {seconds:g} simulated seconds, "
                                            f"over the limit of {limits.max_duration:g}")
    else:
        if "duration" in opts:
            out["duration"] = number("options.duration", opts["duration"], 0.0, limits.max_duration,
                                     low_open=True, unit="simulated seconds")
        seconds = out.get("duration", render_cli.DEFAULT_DURATION_S)
        if seconds > limits.max_duration:
            raise JobError("options.duration", f"the default of {seconds:g} s is over the limit of "
                                               f"{limits.max_duration:g} simulated seconds")
        frames = max(1, int(round(seconds * fps)))  # render.cli.frame_schedule: round(duration * fps)
    if frames > limits.max_frames:
        raise JobError("options.duration" if "duration" in out else "options.steps",
                       f"{frames} frames is over the limit: at most {limits.max_frames}")
    if "preroll" in opts:
        out["preroll"] = number("options.preroll", opts["preroll"], 0.0, limits.max_duration,
                                unit="simulated seconds")
    from ..lab.measure import default_preroll

    preroll = out.get("preroll", default_preroll(params))
    if preroll > limits.max_duration:
        raise JobError("options.preroll", f"the default pre-roll of {preroll:g} s (4 lifetimes) is over the "
                                          f"limit of {limits.max_duration:g} s: give a shorter preroll")
    if "renderer" in opts:
        name = opts["renderer"]
        if not isinstance(name, str):
            raise JobError("options.renderer", f"{name!r} has the wrong type: expected a renderer name")
        if name != "auto":
            try:
                reg.get("renderer", name)
            except BadInput as exc:
                raise JobError("options.renderer", f"{exc} (or auto)") from None
        out["renderer"] = name
    if "ramp" in opts:
        ramp = opts["ramp"]
        if not isinstance(ramp, str):
            raise JobError("options.ramp", f"{ramp!r} has the wrong type: expected a ramp name "
                                           f"({', '.join(BUILTIN_RAMPS)})")
        if ramp not in BUILTIN_RAMPS:
            refuse_path("options.ramp", ramp, allow_paths, f"a built-in ramp ({', '.join(BUILTIN_RAMPS)})")
            if not Path(ramp).is_file():
                raise JobError("options.ramp", f"unknown colour ramp {ramp!r}: expected one of "
                                               f"{', '.join(BUILTIN_RAMPS)} or a .png strip")
        out["ramp"] = ramp
    if "camera" in opts:
        cam = opts["camera"]
        if not isinstance(cam, (str, Mapping)):
            raise JobError("options.camera", f"{cam!r} has the wrong type: expected \"key=value,...\" or an "
                                             f"object (distance, elevation, azimuth, fov)")
        try:
            parse_camera(cam)
        except BadInput as exc:
            raise JobError("options.camera", str(exc)) from None
        items = dict(cam) if isinstance(cam, Mapping) else dict(
            (s.strip() for s in part.split("=", 1)) for part in cam.split(",") if part.strip())
        if items:
            out["camera"] = ",".join(f"{k}={cli_text(v)}" for k, v in items.items())
    if "preview" in opts:
        try:
            kind = parse_preview(opts["preview"]) if isinstance(opts["preview"], (str, type(None))) else 0
        except BadInput as exc:
            raise JobError("options.preview", str(exc)) from None
        if kind == 0:
            raise JobError("options.preview", f"{opts['preview']!r} has the wrong type: expected gif or apng")
        if kind:
            out["preview"] = kind
    if "flipbook" in opts:
        if not isinstance(opts["flipbook"], (str, list, type(None))):
            raise JobError("options.flipbook", f"{opts['flipbook']!r} has the wrong type: expected \"COLSxROWS\"")
        try:
            sheet = parse_flipbook(opts["flipbook"])
        except BadInput as exc:
            raise JobError("options.flipbook", str(exc)) from None
        if sheet is not None:
            if sheet[0] * sheet[1] > frames:
                raise JobError("options.flipbook", f"{sheet[0]}x{sheet[1]} needs {sheet[0] * sheet[1]} frames; "
                                                   f"the render has {frames}")
            out["flipbook"] = f"{sheet[0]}x{sheet[1]}"
    out.update(export_options(opts, out))
    return out, frames, seconds + preroll


def export_options(opts: dict, render_opts: dict) -> dict:
    """``format`` (png, exr or both), ``export`` (vdb, ply or both), ``motion_vectors`` (with a
    flipbook): checked as ``flame render`` checks them (docs/exports.md), libraries included."""
    from ..export import check_available, parse_exports, parse_formats

    out: dict = {}
    for key, parse in (("format", parse_formats), ("export", parse_exports)):
        if key not in opts:
            continue
        if not isinstance(opts[key], (str, list)):
            raise JobError(f"options.{key}", f"{opts[key]!r} has the wrong type: expected a comma-separated text")
        try:
            names = parse(",".join(opts[key]) if isinstance(opts[key], list) else opts[key])
            for name in names:
                if name != "png":
                    check_available(name)
        except BadInput as exc:
            raise JobError(f"options.{key}", str(exc)) from None
        if names:
            out[key] = ",".join(names)
    if "motion_vectors" in opts:
        if not isinstance(opts["motion_vectors"], bool):
            raise JobError("options.motion_vectors", f"{opts['motion_vectors']!r} has the wrong type: expected "
                                                     f"true or false")
        if opts["motion_vectors"] and "flipbook" not in render_opts:
            raise JobError("options.motion_vectors", "motion vectors are a sheet beside the flipbook: give "
                                                     "options.flipbook too")
        if opts["motion_vectors"]:
            out["motion_vectors"] = True
    return out


def simulate_options(opts: dict, params, limits: Limits, allow_paths: bool, reg):
    out = {}
    if "steps" in opts:
        out["steps"] = integer("options.steps", opts["steps"], 0)
    steps = out.get("steps", SIMULATE_DEFAULT_STEPS)
    seconds = steps * float(params["dt"])
    if seconds > limits.max_duration:
        raise JobError("options.steps", f"{steps} steps of {params['dt']:g} s is {seconds:g} simulated "
                                        f"seconds, over the limit of {limits.max_duration:g}")
    return out, None, seconds


def measure_options(opts: dict, params, limits: Limits, allow_paths: bool, reg):
    from ..lab.measure import default_window, parse_window

    out: dict[str, Any] = {}
    window = opts.get("window", "auto")
    if isinstance(window, list) and len(window) == 2 and all(is_number(v) for v in window):
        window = f"{window[0]:g}:{window[1]:g}"
    if not isinstance(window, str):
        raise JobError("options.window", f"{window!r} has the wrong type: expected auto, thesis or START:END")
    try:
        win = parse_window(window)
    except BadInput as exc:
        raise JobError("options.window", str(exc)) from None
    if "window" in opts:
        out["window"] = window
    end = 0.1 if win == "thesis" else (default_window(params)[1] if win == "auto" else win[1])
    if end > limits.max_duration:
        raise JobError("options.window", f"the window ends at {end:g} simulated seconds, over the limit of "
                                         f"{limits.max_duration:g}")
    if "seeds" in opts:
        out["seeds"] = integer("options.seeds", opts["seeds"], 1, limits.max_seeds)
    return out, None, end


#: the check of each kind's options
CHECKS = {"render": render_options, "simulate": simulate_options, "measure": measure_options}
