"""``flame``: the command line, a thin layer over the Python API (:mod:`flamecli.api`).

stdout carries results (a table, or exactly one JSON object with ``--json``); progress,
compile notices and warnings go to stderr.  Exit codes: 0 success, 1 the run failed,
2 bad input, 130 interrupted (Ctrl-C or SIGTERM).
"""
from __future__ import annotations

import sys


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
        from .serve import run_alone as _serve_alone

        _serve_alone()

import click  # noqa: E402

from .. import __version__
from .exits import FlameGroup
from .simulate import simulate
from .render import render
from .measure import measure
from .calibrate import calibrate
from .info import params, plugins, presets
from .bench import bench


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


for _command in (simulate, render, measure, calibrate, params, plugins, presets, bench):
    main.add_command(_command)


def _register_inspect() -> None:
    from . import lab as cli_inspect, look as cli_look

    cli_inspect.register(main, bench)
    cli_look.register(main, bench)


_register_inspect()


def _register_serve() -> None:
    # `flame serve` (flamecli/cli/serve.py): only click here; FastAPI and uvicorn (the
    # [serve] extra) are imported when the command runs
    from . import serve

    serve.register(main)


_register_serve()


def _register_batch() -> None:
    # `flame batch FILE` (flamecli/cli/batch.py): jobs of flamecli.runs.jobs, locally or on Dask
    from .batch import register

    register(main)


_register_batch()


if __name__ == "__main__":  # python -m flamecli.cli.flame
    sys.exit(main())
