"""The rerun options of ``simulate``, ``measure`` and ``render`` (the recorder itself is
:mod:`flamecli.recording`)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping

import click

from .options import declared_option
from ..config.params import BadInput
from ..recording import DEFAULT_URL, URL_SCHEMES


# --------------------------------------------------------------------------- options
RERUN_OPTIONS = [
    click.option("--rerun", "rerun", type=click.Path(dir_okay=False), default=None, metavar="FILE.rrd",
                 help="Record the run to a rerun file (particles, floor, emitter, scene, per-step "
                      "statistics and timings). Written under a temporary name and renamed when the "
                      "run ends normally."),
    click.option("--rerun-connect", "rerun_connect", is_flag=False, flag_value=DEFAULT_URL, default=None,
                 metavar="[URL]",
                 help=f"Stream the run to a running rerun viewer (default URL {DEFAULT_URL}); "
                      "start one with `rerun`."),
    declared_option("--rerun-size-every", dest="rerun_size_every", kind=int, default=1, low=0, high=1_000_000,
                    show_default=True, metavar="N",
                    help="Log the flame's size every N steps (each costs a neighbour search; 0: never)."),
]


RERUN_KEYS = ("rerun", "rerun_connect", "rerun_size_every")


def rerun_options(fn: Callable) -> Callable:
    """Click decorator adding ``--rerun FILE.rrd``, ``--rerun-connect [URL]`` and
    ``--rerun-size-every N`` (keyword arguments ``rerun``, ``rerun_connect``,
    ``rerun_size_every``)."""
    for option in reversed(RERUN_OPTIONS):
        fn = option(fn)
    return fn


def pop_rerun_options(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Remove the rerun options from a command's keyword arguments and return them."""
    return {k: kwargs.pop(k) for k in RERUN_KEYS if k in kwargs}


def check_rerun_options(opts: Mapping[str, Any]) -> None:
    """Refuse bad rerun options before the run starts: a file name not ending in .rrd, a
    path that cannot be written (probed), a viewer URL of the wrong scheme."""
    path = opts.get("rerun")
    if path:
        if Path(path).suffix != ".rrd":
            raise BadInput(f"--rerun {str(path)!r}: the file name must end in .rrd")
        from ..io import probe_writable

        probe_writable(path, "--rerun")
    url = opts.get("rerun_connect")
    if url and not str(url).startswith(URL_SCHEMES):
        raise BadInput(f"--rerun-connect {url!r}: the URL must start with {', '.join(URL_SCHEMES)} "
                       f"(e.g. {DEFAULT_URL})")
