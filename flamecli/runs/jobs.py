"""Job specifications: one flame run (``render``, ``simulate`` or ``measure``) described as
data, validated against the same declarations the command line uses, and turned back into
a ``flame`` command line.  ``flame serve`` (HTTP) and ``flame batch`` (a file of jobs) share
this module, so a job means the same thing everywhere.

A job is a JSON-like mapping; every field but ``kind`` is optional::

    {"kind": "render", "preset": "default", "knobs": {"height": 0.6},
     "set": {"cg.rtol": 1e-6}, "seed": 1, "control": false,
     "options": {"duration": 1, "fps": 30, "size": "256x384", "renderer": "raymarch"}}

``preset`` is a built-in preset name or, inline, the same object a preset file holds.
``options`` take the command's own option names (render: duration, fps, size, renderer,
ramp, camera, preview, flipbook, preroll, steps, every, format, export, motion_vectors; simulate: steps; measure: window,
seeds).  One source of truth: knobs and ``set`` keys are checked by the scene's
:class:`~flamecli.config.params.ParamSpace` declarations, presets by :mod:`flamecli.config.presets`,
render options by the parse functions of :mod:`flamecli.render.run`; the messages are
theirs, prefixed with the field (``knobs.height``, ``set.cg.rtol``, ``options.size``).

:class:`Limits` are what an operator allows (frame size, frames, simulated seconds,
particles, seeds); a job over a limit fails validation like any bad value.  Paths on the
machine that runs the job (a preset or ramp file, ``calibrated.file``) are refused unless
``allow_paths=True``: a job from the network must not name files on the server.
"""
from __future__ import annotations

import math
import os
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping

from ..config.params import BadInput, Param

KINDS = ("render", "simulate", "measure")
TOP_KEYS = ("kind", "preset", "knobs", "set", "seed", "control", "threads", "options")
OPTION_KEYS = {
    "render": ("duration", "fps", "size", "renderer", "ramp", "camera", "preview", "flipbook",
               "preroll", "steps", "every", "format", "export", "motion_vectors"),
    "simulate": ("steps",),
    "measure": ("window", "seeds"),
}
#: The CLI's defaults where a job leaves an option out (``flame render --help``).
RENDER_DEFAULT_DURATION = 4.0
RENDER_DEFAULT_FPS = 30.0
SIMULATE_DEFAULT_STEPS = 200
BUILTIN_RAMPS = ("blackbody", "thesis")


@dataclass(frozen=True)
class Limits:
    """What an operator allows one job (``flame serve --max-...``); sane defaults."""

    max_side: int = 1024            # pixels, each of width and height
    max_frames: int = 600           # frames of a render
    max_duration: float = 20.0      # simulated seconds (render duration, pre-roll, simulate, window end)
    max_particles: int = 200_000    # estimated live particles: emission rate x lifetime
    max_seeds: int = 10             # seeds of a measurement

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class JobError(BadInput):
    """A job that does not validate: ``field`` names the part (``knobs.height``)."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name
        self.message = message

    def as_dict(self) -> dict[str, str]:
        return {"kind": "bad_input", "field": self.field, "message": self.message}


@dataclass(frozen=True)
class Job:
    """A validated job.  ``preset`` is a built-in name, a path (only with ``allow_paths``)
    or an inline preset dict; ``set`` values are coerced by their declarations; ``options``
    hold only what the job gave, normalised (size ``"WxH"``, camera ``"k=v,..."``).
    ``frames`` is the render's frame count (None for other kinds); ``estimate`` holds the
    simulated seconds and particles the limits were checked on."""

    kind: str
    preset: Any = "default"
    knobs: Mapping[str, float] = field(default_factory=dict)
    set: Mapping[str, Any] = field(default_factory=dict)
    seed: int | None = None
    control: bool | None = None
    threads: int | None = None
    options: Mapping[str, Any] = field(default_factory=dict)
    frames: int | None = None
    estimate: Mapping[str, Any] = field(default_factory=dict)
    #: the plugins the job's scene runs ({"neighbours": "grid", "thermal": "cg", ...}): what a
    #: cluster's workers warm before the jobs arrive (not part of :meth:`spec`)
    plugins: Mapping[str, str] = field(default_factory=dict)

    def spec(self) -> dict[str, Any]:
        """The job as data again (what :func:`validate_job` accepts)."""
        out: dict[str, Any] = {"kind": self.kind, "preset": self.preset}
        for key in ("knobs", "set", "options"):
            if getattr(self, key):
                out[key] = dict(getattr(self, key))
        for key in ("seed", "control", "threads"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return out


# --------------------------------------------------------------------------- validation
def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _typed(field_name: str, param: Param, value: Any) -> Any:
    """JSON values must already have the declared type (no "0.5" for a number)."""
    kind = param.kind
    if param.choices is not None or kind is str:
        ok = isinstance(value, str)
        expected = "text" if param.choices is None else param.range_text()
    elif kind is bool:
        ok, expected = isinstance(value, bool), "true or false"
    elif kind is int:
        ok = _is_number(value) and float(value).is_integer()
        expected = f"an integer in {param.range_text()}"
    else:
        ok, expected = _is_number(value), f"a number in {param.range_text()}"
    if not ok:
        raise JobError(field_name, f"{value!r} has the wrong type: expected {expected}")
    try:
        return param.coerce(value)
    except BadInput as exc:
        raise JobError(field_name, str(exc)) from None


def _mapping(field_name: str, value: Any) -> dict:
    if not isinstance(value, Mapping):
        raise JobError(field_name, f"expected an object, got {type(value).__name__}")
    return dict(value)


def _int(field_name: str, value: Any, low: int, high: int | None = None) -> int:
    if not _is_number(value) or not float(value).is_integer():
        raise JobError(field_name, f"{value!r} is not an integer")
    value = int(value)
    if value < low or (high is not None and value > high):
        hi = "inf" if high is None else str(high)
        raise JobError(field_name, f"{value} is out of range: allowed [{low}, {hi}]")
    return value


def _float(field_name: str, value: Any, low: float, high: float, low_open: bool = False,
           unit: str = "") -> float:
    if not _is_number(value) or not math.isfinite(float(value)):
        raise JobError(field_name, f"{value!r} is not a finite number")
    value = float(value)
    if (value <= low if low_open else value < low) or value > high:
        bracket = "(" if low_open else "["
        raise JobError(field_name, f"{value:g} is out of range: allowed {bracket}{low:g}, {high:g}]"
                       + (f" {unit}" if unit else ""))
    return value


def _refuse_path(field_name: str, text: str, allow_paths: bool, what: str) -> None:
    if not allow_paths:
        raise JobError(field_name, f"{text!r}: a job may name only {what}, not a file on the machine "
                                   f"that runs it")


def _check_preset(value: Any, allow_paths: bool):
    """-> (preset as stored in the Job, Scene)."""
    from ..config.presets import builtin, load_preset, normalise, preset_from_dict

    if value is None:
        value = "default"
    if isinstance(value, str):
        if normalise(value) not in builtin():
            if not (value.endswith(".toml") or Path(value).exists()):
                raise JobError("preset", f"unknown preset {value!r}; available: {', '.join(builtin())} "
                                         f"(or an inline preset object)")
            _refuse_path("preset", value, allow_paths, "a built-in preset or an inline preset object")
        try:
            return value, load_preset(value)
        except BadInput as exc:
            raise JobError("preset", str(exc)) from None
    if isinstance(value, Mapping):
        data = dict(value)
        if not allow_paths:
            ramp = data.get("ramp")
            if isinstance(ramp, str) and ramp not in BUILTIN_RAMPS:
                _refuse_path("preset.ramp", ramp, False, f"a built-in ramp ({', '.join(BUILTIN_RAMPS)}) "
                                                         f"or a list of [t, r, g, b] stops")
            params = data.get("params")
            if isinstance(params, Mapping) and "calibrated.file" in params:
                _refuse_path("preset.params.calibrated.file", str(params["calibrated.file"]), False,
                             "the shipped calibration")
        try:
            return data, preset_from_dict(data, "<inline preset>")
        except BadInput as exc:
            raise JobError("preset", str(exc).replace("preset <inline preset>: ", "")) from None
    raise JobError("preset", f"expected a preset name or a preset object, got {type(value).__name__}")


def validate_job(data: Any, limits: Limits | None = None, *, allow_paths: bool = False) -> Job:
    """Check a job given as data and return it as a :class:`Job`; any problem raises
    :class:`JobError` naming the field and the allowed values or range."""
    from ..plugins import registry
    from ..config.scene import KNOB_SPACE, full_space

    limits = limits or Limits()
    data = _mapping("job", data)
    unknown = sorted(set(data) - set(TOP_KEYS))
    if unknown:
        raise JobError(unknown[0], f"unknown key(s) {unknown}; allowed: {', '.join(TOP_KEYS)}")
    if "kind" not in data:
        raise JobError("kind", f"missing; one of {', '.join(KINDS)}")
    kind = data["kind"]
    if kind not in KINDS:
        raise JobError("kind", f"{kind!r} is not allowed: expected one of {', '.join(KINDS)}")

    preset, scene = _check_preset(data.get("preset"), allow_paths)

    knobs_in = _mapping("knobs", data.get("knobs", {}))
    knobs = {}
    for key, value in knobs_in.items():
        if key not in KNOB_SPACE:
            raise JobError(f"knobs.{key}", f"unknown knob; knobs are {', '.join(p.name for p in KNOB_SPACE)}")
        knobs[key] = _typed(f"knobs.{key}", KNOB_SPACE[key], value)

    reg = registry()
    space = full_space(reg)
    sets = {}
    for key, value in _mapping("set", data.get("set", {})).items():
        if key not in space:
            raise JobError(f"set.{key}", space.unknown_message(key))
        param = space[key]
        sets[key] = _typed(f"set.{key}", param, value)
        if param.kind is str and param.choices is None:
            _refuse_path(f"set.{key}", str(value), allow_paths, "a value, not a path")

    seed = data.get("seed")
    if seed is not None:
        seed = _int("seed", seed, 0, 2**32 - 1)
    control = data.get("control")
    if control is not None and not isinstance(control, bool):
        raise JobError("control", f"{control!r} has the wrong type: expected true or false")
    threads = data.get("threads")
    if threads is not None:
        threads = _int("threads", threads, 1, 1024)

    try:
        changed = scene.with_changes(knobs=knobs, overrides=sets, seed=seed, control=control)
        resolved = changed.resolve(reg)
    except BadInput as exc:
        raise JobError("set" if sets else "preset", str(exc)) from None
    params = resolved.params

    options_in = _mapping("options", data.get("options", {}))
    allowed = OPTION_KEYS[kind]
    bad = sorted(set(options_in) - set(allowed))
    if bad:
        raise JobError(f"options.{bad[0]}", f"unknown option for a {kind} job; allowed: {', '.join(allowed)}")
    check = {"render": _render_options, "simulate": _simulate_options, "measure": _measure_options}[kind]
    options, frames, seconds = check(options_in, params, limits, allow_paths, reg)

    from ..lab.measure import lifetime

    tau = lifetime(params)
    particles = float(params["emission_rate"]) * (tau if math.isfinite(tau) else seconds)
    if particles > limits.max_particles:
        raise JobError("set.emission_rate" if "emission_rate" in sets else ("knobs.volume" if "volume" in knobs
                                                                            else "preset"),
                       f"about {particles:,.0f} live particles (emission_rate x lifetime) is over the "
                       f"limit of {limits.max_particles:,}: lower volume or emission_rate")
    return Job(kind=kind, preset=preset, knobs=knobs, set=sets, seed=seed, control=control, threads=threads,
               options=options, frames=frames,
               estimate={"simulated_seconds": seconds, "particles": round(particles)},
               plugins=dict(changed.plugins))


def _render_options(opts: dict, params, limits: Limits, allow_paths: bool, reg):
    from ..render import run as render_cli
    from ..render.run import parse_camera, parse_flipbook, parse_preview, parse_size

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
    fps_low, fps_high = getattr(render_cli, "FPS_RANGE", (0.0, 240.0))
    if "fps" in opts:
        out["fps"] = _float("options.fps", opts["fps"], fps_low, fps_high, low_open=True,
                            unit="frames per second")
    fps = out.get("fps", getattr(render_cli, "DEFAULT_FPS", RENDER_DEFAULT_FPS))
    if "duration" in opts and ("steps" in opts or "every" in opts):
        raise JobError("options.duration", "give duration (and fps), or the expert steps/every, not both")
    if "steps" in opts or "every" in opts:
        for key in ("steps", "every"):
            if key in opts:
                out[key] = _int(f"options.{key}", opts[key], 1)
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
            out["duration"] = _float("options.duration", opts["duration"], 0.0, limits.max_duration,
                                     low_open=True, unit="simulated seconds")
        seconds = out.get("duration", getattr(render_cli, "DEFAULT_DURATION_S", RENDER_DEFAULT_DURATION))
        if seconds > limits.max_duration:
            raise JobError("options.duration", f"the default of {seconds:g} s is over the limit of "
                                               f"{limits.max_duration:g} simulated seconds")
        frames = max(1, int(round(seconds * fps)))  # render.cli.frame_schedule: round(duration * fps)
    if frames > limits.max_frames:
        raise JobError("options.duration" if "duration" in out else "options.steps",
                       f"{frames} frames is over the limit: at most {limits.max_frames}")
    if "preroll" in opts:
        out["preroll"] = _float("options.preroll", opts["preroll"], 0.0, limits.max_duration,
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
            _refuse_path("options.ramp", ramp, allow_paths, f"a built-in ramp ({', '.join(BUILTIN_RAMPS)})")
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
            out["camera"] = ",".join(f"{k}={_text(v)}" for k, v in items.items())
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
    out.update(_export_options(opts, out))
    return out, frames, seconds + preroll


def _export_options(opts: dict, render_opts: dict) -> dict:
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


def _simulate_options(opts: dict, params, limits: Limits, allow_paths: bool, reg):
    out = {}
    if "steps" in opts:
        out["steps"] = _int("options.steps", opts["steps"], 0)
    steps = out.get("steps", SIMULATE_DEFAULT_STEPS)
    seconds = steps * float(params["dt"])
    if seconds > limits.max_duration:
        raise JobError("options.steps", f"{steps} steps of {params['dt']:g} s is {seconds:g} simulated "
                                        f"seconds, over the limit of {limits.max_duration:g}")
    return out, None, seconds


def _measure_options(opts: dict, params, limits: Limits, allow_paths: bool, reg):
    from ..lab.measure import default_window, parse_window

    out: dict[str, Any] = {}
    window = opts.get("window", "auto")
    if isinstance(window, list) and len(window) == 2 and all(_is_number(v) for v in window):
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
        out["seeds"] = _int("options.seeds", opts["seeds"], 1, limits.max_seeds)
    return out, None, end


# --------------------------------------------------------------------------- command line
def _text(value: Any) -> str:
    """A value as the command line takes it (floats exactly, booleans as true/false)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if value is None:
        return "auto"
    return str(value)


def job_args(job: Job, out_dir: str | os.PathLike, *, preset_file: str | os.PathLike | None = None) -> list[str]:
    """The arguments after ``flame`` that run ``job``: ``render`` writes into ``out_dir``;
    every kind prints one JSON object on stdout (``--json --quiet``).

    An inline preset is written (atomically) to ``preset_file``, by default
    ``<out_dir>.preset.toml`` beside the output folder (the folder itself must stay the
    render's own)."""
    args = [job.kind]
    if isinstance(job.preset, Mapping):
        from ..io import atomic_path
        from ..config.presets import preset_from_dict, to_toml

        path = Path(preset_file) if preset_file is not None else Path(f"{os.fspath(out_dir).rstrip('/')}.preset.toml")
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            tmp.write_text(to_toml(preset_from_dict(job.preset, "<inline preset>").to_preset()), encoding="utf-8")
        args += ["--preset", str(path)]
    else:
        args += ["--preset", str(job.preset)]
    for key, value in job.knobs.items():
        args += [f"--{key}", _text(value)]
    for key, value in job.set.items():
        args += ["--set", f"{key}={_text(value)}"]
    if job.seed is not None:
        args += ["--seed", str(job.seed)]
    if job.control is not None:
        args.append("--control" if job.control else "--no-control")
    if job.threads is not None:
        args += ["--threads", str(job.threads)]
    opts = dict(job.options)
    if job.kind == "render":
        args += ["--out", os.fspath(out_dir)]
        for key in OPTION_KEYS["render"]:
            if key == "motion_vectors":
                args += ["--motion-vectors"] if opts.get(key) else []
            elif key in opts:
                args += [f"--{key}", _text(opts[key])]
    else:
        for key in OPTION_KEYS[job.kind]:
            if key in opts:
                args += [f"--{key}", _text(opts[key])]
    return args + ["--json", "--quiet"]


def job_argv(job: Job, out_dir: str | os.PathLike, *, preset_file: str | os.PathLike | None = None,
             python: str | None = None) -> list[str]:
    """A command line that runs ``job`` as a process: ``python -m flamecli <job_args>``."""
    return [python or sys.executable, "-m", "flamecli", *job_args(job, out_dir, preset_file=preset_file)]

