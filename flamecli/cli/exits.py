"""How a ``flame`` command ends: exit codes 0 / 1 / 2 / 130, one JSON object on stdout with
``--json`` (an error is ``{"error": {"kind", "message", "stage", "step"}}``), messages and
warnings on stderr, an interrupt or SIGTERM at any moment without a traceback.  The ``flame``
group (:class:`FlameGroup`) answers click's own usage errors this way; each command's body
is wrapped in :func:`handle_errors`."""
from __future__ import annotations

import errno
import functools
import json
import os
import signal
import sys
import warnings
from typing import Any, Callable

import click

from ..errors import FlameWarning, SimulationError
from ..config.params import BadInput
from ..io import clean_json
from .options import OptionBadInput

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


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
            message = exc.message if isinstance(exc, OptionBadInput) else exc.format_message()
            if not isinstance(exc, OptionBadInput) and exc.ctx is not None:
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
