"""The options the commands share: options declared like parameters (one validation path,
range in the help), the scene options every flame command takes and the Scene they build,
and ``--max-memory``.  How a command ends (exit codes, errors, JSON output) is :mod:`.exits`."""
from __future__ import annotations

import math
from typing import Any, Callable

import click

from ..config.params import BadInput, Param


# --------------------------------------------------------------------------- declared options
class OptionBadInput(click.UsageError):
    """A value a declared option refuses; the message is already in the project's form."""


class Declared(click.ParamType):
    """A click type that converts through a :class:`~flamecli.config.params.Param`: one validation
    path for command options and parameters alike (range, NaN and infinities refused by name)."""

    def __init__(self, param: Param | Callable[[], Param], flag: str, kind: type = float):
        self._param, self.flag = param, flag
        self.name = "integer" if kind is int else "number"

    @property
    def param(self) -> Param:
        if not isinstance(self._param, Param):  # a scene parameter, looked up on first use
            self._param = self._param()
        return self._param

    def convert(self, value, param, ctx):
        if value is None:
            return None
        try:
            return self.param.coerce(value, where=self.flag)
        except BadInput as exc:
            raise OptionBadInput(str(exc), ctx) from None


def declared_option(flag: str, *, help: str, default: Any = None, low: float | None = None,
                    high: float | None = None, kind: type = float, unit: str = "",
                    open_low: bool = False, dest: str | None = None, metavar: str | None = None,
                    show_range: bool = True, **click_kwargs) -> Callable:
    """``click.option`` for a number declared like a parameter, e.g.
    ``declared_option("--preroll", low=0, high=600, unit="s", help=...)``; the help ends with
    the allowed range."""
    name = flag.lstrip("-").replace("-", "_")
    param = Param(name, default, help, unit, low, high, kind, open_low=open_low, group="option")
    text = help + (f" Allowed {param.range_text()}{' ' + unit if unit else ''}." if show_range else "")
    decls = (flag,) if dest is None else (flag, dest)
    return click.option(*decls, type=Declared(param, flag, kind), default=default, help=text,
                        metavar=metavar or ("N" if kind is int else "X"), **click_kwargs)


def _declared(name: str, flag: str, kind: type = float) -> Declared:
    """The type of an option that sets the scene parameter (or knob) ``name``: validated by
    that parameter's own declaration, looked up when first used (``flame --help`` stays fast)."""
    def lookup() -> Param:
        from ..config.scene import KNOB_SPACE, core_space

        return KNOB_SPACE[name] if name in KNOB_SPACE else core_space()[name]

    return Declared(lookup, f"{flag}: parameter '{name}'", kind)


def _knob_option(name: str, what: str):
    return click.option(f"--{name}", type=_declared(name, f"--{name}"), default=None, metavar="0..1",
                        help=f"Visual parameter: {what} (0..1; overrides the preset).")


def parse_memory(text: str | None) -> int | None:
    """``--max-memory`` as bytes: ``8G``, ``500M``, ``2.5GB`` or a plain number of bytes."""
    if text is None:
        return None
    raw = str(text).strip().upper().removesuffix("B")
    scale = 1
    for suffix, factor in (("K", 2 ** 10), ("M", 2 ** 20), ("G", 2 ** 30), ("T", 2 ** 40)):
        if raw.endswith(suffix):
            raw, scale = raw[:-1], factor
            break
    try:
        value = float(raw) * scale
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 2 ** 20):
        raise BadInput(f"--max-memory {text!r}: expected a size of at least 1M, e.g. 8G or 500M")
    return int(value)


MAX_MEMORY_OPTION = click.option(
    "--max-memory", "max_memory", default=None, metavar="SIZE",
    help="Refuse a run whose estimated memory is above SIZE (e.g. 8G, 500M; default: the memory "
         "available on this machine).")


SCENE_OPTIONS = [
    click.option("--preset", default="default", show_default=True, metavar="NAME|PATH",
                 help="Built-in preset name (see `flame presets`; case, spaces and hyphens do not "
                      "matter) or a preset .toml file."),
    _knob_option("volume", "size of the flame's base"),
    _knob_option("height", "flame height"),
    _knob_option("spread", "sideways spread of the flame's body"),
    _knob_option("turbulence", "visible disorder"),
    click.option("--mapper", default=None, metavar="NAME",
                 help="Visual-to-physical mapper plugin: calibrated, thesis (see `flame plugins`)."),
    click.option("--thermal", default=None, metavar="NAME",
                 help="Thermal solver plugin: none, explicit, cg, amg (see `flame plugins`)."),
    click.option("--neighbours", default=None, metavar="NAME",
                 help="Neighbour search plugin: grid, kdtree, brute (see `flame plugins`)."),
    click.option("--dt", type=_declared("dt", "--dt"), default=None, metavar="SECONDS",
                 help="Time step (s; the parameter dt, see `flame params`)."),
    click.option("--conductivity", type=_declared("conductivity", "--conductivity"), default=None, metavar="K",
                 help="Thermal conductivity k (W/(m K)); 0 switches heat diffusion off."),
    click.option("--resolution", type=_declared("resolution", "--resolution"), default=None, metavar="F",
                 help="Particle-count multiplier: F times the particles for the same flame, finer "
                      "(1: preview, 8: final; the parameter resolution)."),
    declared_option("--seed", kind=int, low=0, high=2 ** 63 - 1, metavar="N", show_range=False,
                    help="Random seed for emission (0 or more)."),
    declared_option("--threads", kind=int, low=1, high=4096, metavar="N", show_range=False,
                    help="Worker threads (default: all cores)."),
    click.option("--calibration", default=None, metavar="FILE",
                 help="Calibration for the calibrated mapper (from `flame calibrate --out FILE`)."),
    click.option("--control/--no-control", default=None,
                 help="Closed-loop control: measure the flame while it runs and adjust cooling, "
                      "buoyancy and vorticity so its sizes follow the knobs' targets."),
    click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
                 help="Set any declared parameter (see `flame params`), plugin ones as PLUGIN.KEY, "
                      "e.g. --set cg.rtol=1e-6. Repeatable; wins over values the mapper derives."),
    MAX_MEMORY_OPTION,
]

#: the scene options' keys besides the knobs (scene.KNOBS, imported where they are needed)
SCENE_KEYS = ("preset", "mapper", "thermal", "neighbours", "dt", "conductivity", "resolution", "seed", "threads",
              "calibration", "control", "sets", "max_memory")


def scene_options(fn: Callable) -> Callable:
    for option in reversed(SCENE_OPTIONS):
        fn = option(fn)
    return fn


def parse_sets(sets: tuple[str, ...]) -> dict[str, str]:
    out = {}
    for item in sets:
        if "=" not in item:
            raise BadInput(f"--set {item!r}: expected KEY=VALUE, e.g. --set cg.rtol=1e-6")
        key, value = item.split("=", 1)
        key = key.strip()
        if not key:
            raise BadInput(f"--set {item!r}: empty key")
        out[key] = value.strip()
    return out


def scene_from_options(opts: dict[str, Any]):
    """Build the Scene the scene options describe: the preset, then the command line on top."""
    from ..config.presets import load_preset

    scene = load_preset(opts["preset"])
    from ..config.scene import KNOBS

    knobs = {k: opts[k] for k in KNOBS if opts.get(k) is not None}
    plugins = {k: opts[k] for k in ("mapper", "thermal", "neighbours") if opts.get(k)}
    overrides = parse_sets(opts.get("sets") or ())
    for key in overrides:
        if key in knobs_and_options():
            raise BadInput(f"--set {key}=...: {key} is {knobs_and_options()[key]}, not a parameter: "
                           f"use --{key} {overrides[key]}")
    for key in ("dt", "conductivity", "resolution"):
        if opts.get(key) is not None:
            overrides[key] = opts[key]
    if opts.get("calibration"):
        overrides["calibrated.file"] = opts["calibration"]
    if opts.get("threads") is not None:
        import numba

        if opts["threads"] > numba.config.NUMBA_NUM_THREADS:
            raise BadInput(f"--threads {opts['threads']} is out of range: allowed [1, "
                           f"{numba.config.NUMBA_NUM_THREADS}] (the cores numba may use)")
    if opts.get("seed") is not None and opts["seed"] < 0:
        raise BadInput(f"--seed {opts['seed']}: must be a non-negative integer")
    return scene.with_changes(knobs=knobs, overrides=overrides, plugins=plugins, seed=opts.get("seed"),
                              control=opts.get("control"))


def knobs_and_options() -> dict[str, str]:
    """Names that are command options, not ``--set`` keys, and what they are."""
    from ..config.scene import KNOBS

    return {**{k: "a visual knob (0..1)" for k in KNOBS},
            **{k: "an option" for k in ("seed", "threads", "mapper", "thermal", "neighbours", "preset",
                                         "control", "calibration")}}


def check_memory(params, seconds: float, opts: dict[str, Any], driver: str | None = None) -> dict:
    """Refuse, before anything is allocated, a flame run of ``seconds`` simulated seconds whose
    estimated memory (:mod:`flamecli.runs.limits`) exceeds ``--max-memory`` or the machine's."""
    from ..runs import limits

    return limits.check_flame(params, seconds, parse_memory(opts.get("max_memory")), driver)


def pop_scene_options(kwargs: dict[str, Any]) -> dict[str, Any]:
    from ..config.scene import KNOBS

    return {k: kwargs.pop(k) for k in SCENE_KEYS + KNOBS if k in kwargs}
