"""A job's ``flame`` process: the job it runs, how it starts and how it is stopped.

The spec a worker (or a cluster task) runs was checked against the operator's limits on
submission, so it is validated again only for sense (:func:`runnable_job`), with the
operator's thread cap.  The process is a process group of its own at a higher niceness,
and dies with whoever started it (``PR_SET_PDEATHSIG``): :func:`job_process_setup`.  It
is a new ``python -m flamecli`` process, or, where that is safe (:func:`fork_is_safe`), a
fork of its warm worker that runs the command the worker was given (:class:`ForkedJob`).
The service never imports the command line itself: the CLI hands its worker the command
(:mod:`flamecli.cli.serve_worker`).
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

#: What a fork runs: ``flame ARGS`` in this process (raises SystemExit with its exit code).
Command = Callable[[list[str]], None]


def unlimited_limits():
    """A job's limits were checked on submission: when it runs, it is checked for sense only."""
    from ..runs.jobs import Limits

    return Limits(max_side=10 ** 6, max_frames=10 ** 12, max_duration=math.inf, max_particles=10 ** 15,
                  max_seeds=10 ** 6)


def runnable_job(spec: Any, threads: int | None):
    """The stored spec as a :class:`~flamecli.runs.jobs.Job` to run, its threads capped at
    ``threads`` (the operator's ``--threads-per-job``; None: the job's own)."""
    from ..runs.jobs import validate_job

    job = validate_job(spec, unlimited_limits())
    if threads is not None and (job.threads is None or job.threads > threads):
        job = replace(job, threads=threads)
    return job


def job_process_setup(nice: int) -> None:  # runs in the child, before exec
    if nice and hasattr(os, "nice"):
        os.nice(nice)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except OSError:
            pass


def start_process(argv: list[str], stdout, stderr, nice: int) -> subprocess.Popen:
    """``argv`` (a ``python -m flamecli ...``) as a new process group at ``nice``, its output
    unbuffered into the files ``stdout`` and ``stderr``."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(argv, stdout=stdout, stderr=stderr, stdin=subprocess.DEVNULL, env=env,
                            start_new_session=True, preexec_fn=lambda: job_process_setup(nice))


def stop_group(proc, grace: float = 2.0) -> None:
    """Stop a job's whole process group: SIGTERM, then SIGKILL after ``grace`` seconds
    (a :class:`subprocess.Popen` or a :class:`ForkedJob`)."""
    for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 10.0)):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def fork_is_safe() -> bool:
    """A job may start as a fork of its worker: on Linux, and only while this process has
    started no numba thread pool (an OpenMP pool does not survive a fork)."""
    if not sys.platform.startswith("linux"):
        return False
    parallel = sys.modules.get("numba.np.ufunc.parallel")
    return parallel is None or not getattr(parallel, "_is_initialized", False)


class ForkedJob:
    """``flame ARGS`` as a fork of this (warm) worker: what ``python -m flamecli ARGS`` does,
    less its start (Python, numpy, numba, the plugins: one to two CPU seconds).  The child is
    a process group of its own at ``nice``, dies with its worker (``PR_SET_PDEATHSIG``),
    writes its stdout and stderr to the run's files, runs ``command(ARGS)`` and exits with
    the command's exit code.  ``wait``, ``pid`` and ``returncode`` as
    :class:`subprocess.Popen`'s, for :func:`stop_group`."""

    def __init__(self, command: Command, args: list[str], stdout: Path, stderr: Path, nice: int):
        self.args = list(args)
        self.returncode: int | None = None
        sys.stdout.flush()
        sys.stderr.flush()  # nothing of this process's buffers may end in the job's files
        out_fd = os.open(stdout, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        err_fd = os.open(stderr, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        pid = os.fork()
        if pid == 0:  # the child: never returns
            self._child(command, out_fd, err_fd, nice)
        os.close(out_fd)
        os.close(err_fd)
        self.pid = pid
        try:  # a descriptor that becomes readable when the child ends: wait without polling
            self._pidfd = os.pidfd_open(pid)
        except (AttributeError, OSError):
            self._pidfd = None

    def _child(self, command: Command, out_fd: int, err_fd: int, nice: int) -> None:
        code = 1
        try:
            os.setsid()
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, signal.SIG_DFL)
            job_process_setup(nice)
            null = os.open(os.devnull, os.O_RDONLY)
            os.dup2(null, 0)
            os.dup2(out_fd, 1)
            os.dup2(err_fd, 2)
            for fd in (null, out_fd, err_fd):
                os.close(fd)
            sys.argv = ["flame", *self.args]
            command(self.args)
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except BaseException:  # noqa: BLE001  (the child must end here, whatever happened)
            import traceback

            traceback.print_exc()
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code)

    def wait(self, timeout: float | None = None) -> int:
        import select

        deadline = None if timeout is None else time.monotonic() + timeout
        while self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid == self.pid:
                self.returncode = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
                if self._pidfd is not None:
                    os.close(self._pidfd)
                    self._pidfd = None
                break
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout)
            if self._pidfd is not None:
                select.select([self._pidfd], [], [], left)
            else:
                time.sleep(0.005 if left is None else min(0.005, left))
        return self.returncode
