"""The server's worker processes (:mod:`.worker`), started once the server answers and
restarted when one dies, and with ``--cluster local[:N]`` the process that holds the
LocalCluster (:mod:`.remote`)."""
from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class ServeConfig:
    """What an operator sets (``flame serve --max-...``)."""

    workers: int = 2
    token: str | None = None
    max_queued: int = 1000
    max_body_bytes: int = 64 * 1024
    wall_seconds: float = 600.0
    lease_seconds: float = 10.0
    threads_per_job: int | None = None
    poll_seconds: float = 0.1
    #: Jobs' processes run this much nicer than the server and its workers, so that the API
    #: answers (and the workers renew their leases) first on a machine the renders fill.
    job_nice: int = 5
    limits: Any = None  # flamecli.runs.jobs.Limits; None: its defaults
    #: A Dask scheduler's address, or ``local[:N]``: the workers' jobs run there (issue 17).
    cluster: str | None = None
    #: The module each worker process runs (``python -m MODULE``): the service's own runs every
    #: job as a new process; ``flame serve`` names the CLI's, which forks its jobs.
    worker_module: str = "flamecli.serve.worker"



class WorkerPool:
    """The worker processes of this server, restarted when one dies.  With ``cluster``
    ``local[:N]`` also the process that holds that LocalCluster (:mod:`.remote`), started
    first; the workers send their jobs to its scheduler."""

    def __init__(self, data: Path, config: ServeConfig, start_when=None):
        self.data, self.config = data, config
        self.procs: list[subprocess.Popen | None] = [None] * config.workers
        self.cluster_proc: subprocess.Popen | None = None
        self.address: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._tag = f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(3)}"
        #: a callable that is true once the server answers: the workers (whose imports take
        #: a few CPU seconds) start after that, so that they do not slow the server's start
        self.start_when = start_when
        if config.cluster:
            from ..runs.distributed import parse_cluster

            kind, where = parse_cluster(config.cluster)
            if kind == "local":
                self._local_n = where
                self._local_port = free_port()
                self.address = f"tcp://127.0.0.1:{self._local_port}"
            else:
                self.address = where

    def _spawn(self, i: int) -> subprocess.Popen:
        c = self.config
        argv = [sys.executable, "-m", c.worker_module, "--data", str(self.data),
                "--owner", f"{self._tag}:w{i}", "--lease", repr(c.lease_seconds), "--wall", repr(c.wall_seconds),
                "--parent", str(os.getpid()), "--poll", repr(c.poll_seconds)]
        if c.threads_per_job is not None:
            argv += ["--threads", str(c.threads_per_job)]
        if c.job_nice:
            argv += ["--nice", str(c.job_nice)]
        if self.address is not None:
            argv += ["--cluster", self.address]
        return subprocess.Popen(argv, stdin=subprocess.DEVNULL)

    def _spawn_cluster(self) -> subprocess.Popen:
        argv = [sys.executable, "-m", "flamecli.serve.remote", "--port", str(self._local_port),
                "--parent", str(os.getpid())]
        if self._local_n:
            argv += ["--local", str(self._local_n)]
        return subprocess.Popen(argv, stdin=subprocess.DEVNULL)

    @property
    def local_cluster(self) -> bool:
        return self.config.cluster is not None and self.address is not None and hasattr(self, "_local_port")

    def start(self) -> None:
        if not self.procs:
            return
        self._thread = threading.Thread(target=self._watch, name="flame-serve-workers", daemon=True)
        self._thread.start()

    def _start_all(self) -> None:
        if self.local_cluster:
            self.cluster_proc = self._spawn_cluster()
        for i in range(len(self.procs)):
            self.procs[i] = self._spawn(i)

    def _watch(self) -> None:
        if self.start_when is not None:
            deadline = time.monotonic() + 10.0
            while not self.start_when() and time.monotonic() < deadline and not self._stop.wait(0.02):
                pass
        if self._stop.is_set():
            return
        self._start_all()
        while not self._stop.wait(1.0):
            if self.cluster_proc is not None and self.cluster_proc.poll() is not None and not self._stop.is_set():
                print(f"flame serve: the LocalCluster exited with {self.cluster_proc.returncode}; starting another",
                      file=sys.stderr)
                self.cluster_proc = self._spawn_cluster()
            for i, proc in enumerate(self.procs):
                if proc is not None and proc.poll() is not None and not self._stop.is_set():
                    print(f"flame serve: worker {i} exited with {proc.returncode}; starting another", file=sys.stderr)
                    self.procs[i] = self._spawn(i)

    def alive(self) -> int:
        return sum(1 for p in self.procs if p is not None and p.poll() is None)

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM every worker (each gives its running job back to the queue), then wait;
        then the LocalCluster, if this server started one."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        for proc in self.procs:
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for proc in self.procs + [self.cluster_proc]:
            if proc is None:
                continue
            if proc is self.cluster_proc and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                deadline = time.monotonic() + timeout
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
