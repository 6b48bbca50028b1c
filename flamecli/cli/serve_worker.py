"""``python -m flamecli.cli.serve_worker``: the worker processes ``flame serve`` starts
(:mod:`flamecli.serve.worker`), given the ``flame`` command, so that a job starts as a fork
of its warm worker (what ``python -m flamecli ARGS`` does, less its start).

It lives with the command line because it runs the command line: the service itself never
imports the CLI (tests/test_imports.py), the CLI hands it what it runs."""
from __future__ import annotations

from ..serve import worker


def run_flame(args: list[str]) -> None:
    """``flame ARGS`` in this process (it ends in SystemExit with the command's exit code)."""
    from .flame import main

    main.main(args, prog_name="flame")


def load_flame() -> None:
    """The command's modules, imported before the first job (its numba kernels load in the job)."""
    from . import flame  # noqa: F401


if __name__ == "__main__":
    worker.main(command=run_flame, warm=load_flame, prog="python -m flamecli.cli.serve_worker")
