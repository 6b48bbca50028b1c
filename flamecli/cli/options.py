"""Reusable pieces of the command line: the scene options every command shares, error
handling (exit codes 0 / 1 / 2, one JSON object with ``--json``), progress on stderr and
atomic file writes."""
from __future__ import annotations

import errno
import functools
import json
import math
import os
import signal
import sys
import warnings
from typing import Any, Callable

import click

from ..errors import FlameWarning, SimulationError
from ..config.params import BadInput, Param
from ..io import clean_json

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


# --------------------------------------------------------------------------- declared options
class _OptionBadInput(click.UsageError):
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
            raise _OptionBadInput(str(exc), ctx) from None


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


class FlameGroup(click.Group):
    """The ``flame`` group: click's own usage errors (an unknown option, a value click cannot
    convert) are reported in the project's form, exit 2, and as one JSON error object on
    stdout whenever ``--json`` is anywhere on the command line; an interrupt or SIGTERM at any
    moment is exit 130 without a traceback."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        argv = list(sys.argv[1:] if args is None else args)
        as_json = "--json" in argv
        handlers = _terminate_as_interrupt()
        try:
            return self._main(argv, as_json, prog_name, complete_var, standalone_mode, **extra)
        finally:
            for signum, handler in handlers.items():
                signal.signal(signum, handler)

    def _main(self, argv, as_json, prog_name, complete_var, standalone_mode, **extra):
        try:
            rv = super().main(argv, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.NoArgsIsHelpError as exc:
            exc.show()
            sys.exit(exc.exit_code)
        except click.UsageError as exc:
            message = exc.message if isinstance(exc, _OptionBadInput) else exc.format_message()
            if not isinstance(exc, _OptionBadInput) and exc.ctx is not None:
                message += f" (see `{exc.ctx.command_path} --help`)"
            _fail(as_json, _error("bad_input", message), EXIT_BAD_INPUT, standalone_mode)
            return EXIT_BAD_INPUT
        except click.ClickException as exc:
            if not standalone_mode:
                raise
            exc.show()
            sys.exit(exc.exit_code)
        except (click.Abort, KeyboardInterrupt, EOFError):
            _fail(as_json, _error("interrupted", "interrupted"), EXIT_INTERRUPTED, standalone_mode)
            return EXIT_INTERRUPTED
        if standalone_mode:
            sys.exit(rv if isinstance(rv, int) else 0)
        return rv


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C: the run stops cleanly with exit code 130."""


def _terminate_as_interrupt() -> dict:
    """SIGTERM raises :class:`Terminated`; returns the handlers to restore afterwards."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}
    saved = {signal.SIGINT: signal.getsignal(signal.SIGINT), signal.SIGTERM: signal.getsignal(signal.SIGTERM)}
    if getattr(saved[signal.SIGINT], "flame_startup", False):  # flamecli.cli.flame's, while modules loaded
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if saved[signal.SIGTERM] in (signal.SIG_DFL, None) or getattr(saved[signal.SIGTERM], "flame_startup", False):
        def on_term(signum, frame):
            raise Terminated()

        signal.signal(signal.SIGTERM, on_term)
    return {k: v for k, v in saved.items() if v is not None}


def _interrupted(exc: BaseException) -> bool:
    """An interrupt, possibly wrapped: Ctrl-C while numba loads a cached kernel surfaces as
    ``SystemError(... returned a result with an exception set)`` caused by it."""
    seen = 0
    while exc is not None and seen < 10:
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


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
    click.option("--mapper", default=None, metavar="NAME", help="Visual-to-physical mapper plugin."),
    click.option("--thermal", default=None, metavar="NAME",
                 help="Thermal solver plugin: none, explicit, cg, amg (see `flame plugins`)."),
    click.option("--neighbours", default=None, metavar="NAME",
                 help="Neighbour search plugin: grid, kdtree, brute."),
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


def print_json(obj: Any) -> None:
    text = json.dumps(clean_json(obj), indent=2, allow_nan=False)
    try:
        click.echo(text)
    except OSError as exc:  # stdout on a full disk, or closed
        exc.flame_path = "standard output"
        _silence_stdout()
        raise


def _silence_stdout() -> None:
    """After stdout failed, later writes (and the flush at exit) must not fail again."""
    try:
        sys.stdout = open(os.devnull, "w")
    except OSError:
        pass


def warn(message: str) -> None:
    click.echo(message, err=True)


def _error(kind: str, message: str, stage: str | None = None, step: int | None = None) -> dict:
    return {"kind": kind, "message": message, "stage": stage, "step": step}


def _show_warning(others, message, category, filename, lineno, file=None, line=None) -> None:
    if issubclass(category, FlameWarning):
        warn(f"flamecli: warning: {message}")
    else:
        others(message, category, filename, lineno, file, line)


def handle_errors(fn: Callable) -> Callable:
    """Map errors to exit codes: BadInput -> 2, SimulationError and OSError (kind ``io``,
    naming the path) -> 1, an interrupt -> 130 (kind ``interrupted``).  With ``--json`` the
    error is also the one JSON object on stdout.  No traceback, ever: anything else is
    kind ``internal`` (``FLAMECLI_DEBUG=1`` shows the traceback)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        as_json = bool(kwargs.get("as_json"))
        try:
            with warnings.catch_warnings():  # the library's own warnings, once each, on stderr
                warnings.simplefilter("default", FlameWarning)
                warnings.showwarning = functools.partial(_show_warning, warnings.showwarning)
                return fn(*args, **kwargs)
        except BadInput as exc:
            _fail(as_json, _error("bad_input", str(exc)), EXIT_BAD_INPUT)
        except SimulationError as exc:
            _fail(as_json, exc.as_dict(), EXIT_FAILED)
        except KeyboardInterrupt as exc:
            _ignore_interrupts()
            what = "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted"
            _fail(as_json, _error("interrupted", what), EXIT_INTERRUPTED)
        except OSError as exc:
            if exc.errno == errno.EPIPE:  # stdout closed by the reader (| head): nothing to say
                _silence_stdout()
                sys.exit(EXIT_FAILED)
            if exc.filename is None and getattr(exc, "flame_path", None) is None:
                try:  # was it stdout itself (a table on a full disk, a closed terminal)?
                    sys.stdout.flush()
                except OSError:
                    exc.flame_path = "standard output"
                    _silence_stdout()
            _fail(as_json, _error("io", io_message(exc)), EXIT_FAILED)
        except (click.exceptions.Exit, click.ClickException, click.Abort):
            raise  # click's own control flow: FlameGroup answers these
        except MemoryError:
            _fail(as_json, _error("memory", "out of memory (see --max-memory and the estimate "
                                            "the run is checked against)"), EXIT_FAILED)
        except Exception as exc:
            if _interrupted(exc):
                _ignore_interrupts()
                _fail(as_json, _error("interrupted", "interrupted"), EXIT_INTERRUPTED)
            if os.environ.get("FLAMECLI_DEBUG"):
                raise
            _fail(as_json, _error("internal", f"{type(exc).__name__}: {exc} (a bug: please report it; "
                                              "FLAMECLI_DEBUG=1 shows where)"), EXIT_FAILED)

    return wrapper


def io_message(exc: OSError) -> str:
    path = getattr(exc, "flame_path", None) or exc.filename
    reason = exc.strerror or str(exc)
    return f"cannot write {path}: {reason}" if path is not None else f"input/output error: {reason}"


def _ignore_interrupts() -> None:
    """A second Ctrl-C while the error is reported must not print a traceback."""
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    except ValueError:  # not the main thread
        pass


def _fail(as_json: bool, error: dict, code: int, exit: bool = True) -> None:
    if as_json:
        try:
            print_json({"error": error})
        except OSError:  # stdout itself failed: stderr still says what happened
            pass
    label = {EXIT_BAD_INPUT: "error", EXIT_INTERRUPTED: "interrupted"}.get(code, "failed")
    where = ""
    if error.get("stage"):
        where = f" [stage {error['stage']}, step {error['step']}]"
    if code == EXIT_INTERRUPTED:
        warn(f"flame: {error['message']}")
    else:
        warn(f"flame: {label}: {error['message']}{where}")
    if exit:
        sys.exit(code)


