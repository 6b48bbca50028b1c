"""Reusable pieces of the command line: the scene options every command shares, error
handling (exit codes 0 / 1 / 2, one JSON object with ``--json``), progress on stderr and
atomic file writes."""
from __future__ import annotations

import functools
import json
import math
import os
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

import click

from .errors import SimulationError
from .params import BadInput

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def _knob_option(name: str, what: str):
    return click.option(f"--{name}", type=float, default=None, metavar="0..1",
                        help=f"Visual parameter: {what} (0..1; overrides the preset).")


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
    click.option("--dt", type=float, default=None, metavar="SECONDS", help="Time step (s)."),
    click.option("--conductivity", type=float, default=None, metavar="K",
                 help="Thermal conductivity k (W/(m K)); 0 switches heat diffusion off."),
    click.option("--seed", type=int, default=None, metavar="N", help="Random seed for emission."),
    click.option("--threads", type=int, default=None, metavar="N",
                 help="Worker threads (default: all cores)."),
    click.option("--calibration", default=None, metavar="FILE",
                 help="Calibration for the calibrated mapper (from `flame calibrate --out FILE`)."),
    click.option("--control/--no-control", default=None,
                 help="Closed-loop control: measure the flame while it runs and adjust cooling, "
                      "buoyancy and vorticity so its sizes follow the knobs' targets."),
    click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
                 help="Set any declared parameter (see `flame params`), plugin ones as PLUGIN.KEY, "
                      "e.g. --set cg.rtol=1e-6. Repeatable; wins over values the mapper derives."),
]

SCENE_KEYS = ("preset", "volume", "height", "spread", "turbulence", "mapper", "thermal",
              "neighbours", "dt", "conductivity", "seed", "threads", "calibration", "control", "sets")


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
    from .presets import load_preset

    scene = load_preset(opts["preset"])
    knobs = {k: opts[k] for k in ("volume", "height", "spread", "turbulence") if opts.get(k) is not None}
    plugins = {k: opts[k] for k in ("mapper", "thermal", "neighbours") if opts.get(k)}
    overrides = parse_sets(opts.get("sets") or ())
    for key in ("dt", "conductivity"):
        if opts.get(key) is not None:
            overrides[key] = opts[key]
    if opts.get("calibration"):
        overrides["calibrated.file"] = opts["calibration"]
    if opts.get("seed") is not None and opts["seed"] < 0:
        raise BadInput(f"--seed {opts['seed']}: must be a non-negative integer")
    return scene.with_changes(knobs=knobs, overrides=overrides, plugins=plugins, seed=opts.get("seed"),
                              control=opts.get("control"))


def pop_scene_options(kwargs: dict[str, Any]) -> dict[str, Any]:
    return {k: kwargs.pop(k) for k in SCENE_KEYS if k in kwargs}


# --------------------------------------------------------------------------- output
def clean_json(value: Any) -> Any:
    """JSON-safe copy: non-finite floats become null (no NaN is ever written)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): clean_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean_json(v) for v in value]
    if hasattr(value, "tolist") and getattr(value, "ndim", 0) > 0:  # numpy arrays
        return clean_json(value.tolist())
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return clean_json(value.item())
    return value


def print_json(obj: Any) -> None:
    click.echo(json.dumps(clean_json(obj), indent=2, allow_nan=False))


def warn(message: str) -> None:
    click.echo(message, err=True)


def handle_errors(fn: Callable) -> Callable:
    """Map errors to exit codes: BadInput -> 2, SimulationError -> 1.  With ``--json`` the
    error is also the one JSON object on stdout."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        as_json = bool(kwargs.get("as_json"))
        try:
            return fn(*args, **kwargs)
        except BadInput as exc:
            _fail(as_json, {"kind": "bad_input", "message": str(exc), "stage": None, "step": None},
                  EXIT_BAD_INPUT)
        except SimulationError as exc:
            _fail(as_json, exc.as_dict(), EXIT_FAILED)

    return wrapper


def _fail(as_json: bool, error: dict, code: int) -> None:
    if as_json:
        print_json({"error": error})
    label = "error" if code == EXIT_BAD_INPUT else "failed"
    where = ""
    if error.get("stage"):
        where = f" [stage {error['stage']}, step {error['step']}]"
    warn(f"flame: {label}: {error['message']}{where}")
    sys.exit(code)


class Progress:
    """A progress bar on stderr, only when stderr is a terminal and not quiet."""

    def __init__(self, total: int, label: str, quiet: bool = False):
        self.enabled = (not quiet) and sys.stderr.isatty() and total > 0
        self._bar = None
        if self.enabled:
            self._bar = click.progressbar(length=total, label=label, file=sys.stderr)
            self._bar.__enter__()

    def update(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.__exit__(None, None, None)
            self._bar = None


@contextmanager
def atomic_path(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``final``; rename it over ``final`` only if the block
    succeeds, so an interrupted write never leaves a partial file under the final name."""
    final = Path(final)
    directory = final.parent if str(final.parent) else Path(".")
    if not directory.is_dir():
        raise BadInput(f"cannot write {final}: folder {directory} does not exist")
    if not os.access(directory, os.W_OK):
        raise BadInput(f"cannot write {final}: folder {directory} is not writable")
    fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".part" + final.suffix, dir=directory)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, final)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()
