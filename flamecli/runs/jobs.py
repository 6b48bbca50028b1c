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

A job's words (kinds, option names, limits, the error) are :mod:`.job_values`; the checks of
each kind's options, :mod:`.job_options`.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from ..config.params import BadInput
from .job_values import KINDS, OPTION_KEYS, TOP_KEYS, JobError, Limits, cli_text, integer, mapping, refuse_path, typed

__all__ = ["KINDS", "OPTION_KEYS", "Job", "JobError", "Limits", "job_args", "job_argv", "validate_job",
           "warm_render", "warm_validators"]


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
def check_preset(value: Any, allow_paths: bool):
    """-> (preset as stored in the Job, Scene)."""
    from ..config.presets import builtin, load_preset, normalise, preset_from_dict
    from ..render.colour import BUILTIN_RAMPS

    if value is None:
        value = "default"
    if isinstance(value, str):
        if normalise(value) not in builtin():
            if not (value.endswith(".toml") or Path(value).exists()):
                raise JobError("preset", f"unknown preset {value!r}; available: {', '.join(builtin())} "
                                         f"(or an inline preset object)")
            refuse_path("preset", value, allow_paths, "a built-in preset or an inline preset object")
        try:
            return value, load_preset(value)
        except BadInput as exc:
            raise JobError("preset", str(exc)) from None
    if isinstance(value, Mapping):
        data = dict(value)
        if not allow_paths:
            ramp = data.get("ramp")
            if isinstance(ramp, str) and ramp not in BUILTIN_RAMPS:
                refuse_path("preset.ramp", ramp, False, f"a built-in ramp ({', '.join(BUILTIN_RAMPS)}) "
                                                         f"or a list of [t, r, g, b] stops")
            params = data.get("params")
            if isinstance(params, Mapping) and "calibrated.file" in params:
                refuse_path("preset.params.calibrated.file", str(params["calibrated.file"]), False,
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
    data = mapping("job", data)
    unknown = sorted(set(data) - set(TOP_KEYS))
    if unknown:
        raise JobError(unknown[0], f"unknown key(s) {unknown}; allowed: {', '.join(TOP_KEYS)}")
    if "kind" not in data:
        raise JobError("kind", f"missing; one of {', '.join(KINDS)}")
    kind = data["kind"]
    if kind not in KINDS:
        raise JobError("kind", f"{kind!r} is not allowed: expected one of {', '.join(KINDS)}")

    preset, scene = check_preset(data.get("preset"), allow_paths)

    knobs_in = mapping("knobs", data.get("knobs", {}))
    knobs = {}
    for key, value in knobs_in.items():
        if key not in KNOB_SPACE:
            raise JobError(f"knobs.{key}", f"unknown knob; knobs are {', '.join(p.name for p in KNOB_SPACE)}")
        knobs[key] = typed(f"knobs.{key}", KNOB_SPACE[key], value)

    reg = registry()
    space = full_space(reg)
    sets = {}
    for key, value in mapping("set", data.get("set", {})).items():
        if key not in space:
            raise JobError(f"set.{key}", space.unknown_message(key))
        param = space[key]
        sets[key] = typed(f"set.{key}", param, value)
        if param.kind is str and param.choices is None:
            refuse_path(f"set.{key}", str(value), allow_paths, "a value, not a path")

    seed = data.get("seed")
    if seed is not None:
        seed = integer("seed", seed, 0, 2**32 - 1)
    control = data.get("control")
    if control is not None and not isinstance(control, bool):
        raise JobError("control", f"{control!r} has the wrong type: expected true or false")
    threads = data.get("threads")
    if threads is not None:
        threads = integer("threads", threads, 1, 1024)

    try:
        changed = scene.with_changes(knobs=knobs, overrides=sets, seed=seed, control=control)
        resolved = changed.resolve(reg)
    except BadInput as exc:
        raise JobError("set" if sets else "preset", str(exc)) from None
    params = resolved.params

    options_in = mapping("options", data.get("options", {}))
    allowed = OPTION_KEYS[kind]
    bad = sorted(set(options_in) - set(allowed))
    if bad:
        raise JobError(f"options.{bad[0]}", f"unknown option for a {kind} job; allowed: {', '.join(allowed)}")
    from .job_options import CHECKS

    options, frames, seconds = CHECKS[kind](options_in, params, limits, allow_paths, reg)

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



# --------------------------------------------------------------------------- command line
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
        args += [f"--{key}", cli_text(value)]
    for key, value in job.set.items():
        args += ["--set", f"{key}={cli_text(value)}"]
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
                args += [f"--{key}", cli_text(opts[key])]
    else:
        for key in OPTION_KEYS[job.kind]:
            if key in opts:
                args += [f"--{key}", cli_text(opts[key])]
    return args + ["--json", "--quiet"]


def job_argv(job: Job, out_dir: str | os.PathLike, *, preset_file: str | os.PathLike | None = None,
             python: str | None = None) -> list[str]:
    """A command line that runs ``job`` as a process: ``python -m flamecli <job_args>``."""
    return [python or sys.executable, "-m", "flamecli", *job_args(job, out_dir, preset_file=preset_file)]


# --------------------------------------------------------------------------- warm-up
def warm_validators() -> None:
    """Import the validators and load the plugin registry once (a server before its first
    POST, a worker before its first claim); a failure here shows on the first real job."""
    try:
        validate_job({"kind": "render"})
    except Exception:
        pass


def warm_render() -> None:
    """A worker's extra warm-up: one tiny render job, so the render kernels are in the node's
    numba cache before the jobs' renders start side by side."""
    job = validate_job({"kind": "render", "options": {"duration": 0.05, "fps": 20, "size": "16x16",
                                                       "renderer": "raymarch", "preroll": 0.01}})
    with tempfile.TemporaryDirectory(prefix="flamecli-warm-") as tmp:
        subprocess.run(job_argv(job, os.path.join(tmp, "frames")), capture_output=True, check=False)
