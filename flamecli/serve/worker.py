"""A worker process: claim a job, run it as a ``flame`` subprocess, record how it ended.

``python -m flamecli.serve.worker --data DIR --owner NAME`` (the server starts these).  The
job runs as ``python -m flamecli render ... --out DIR --json --quiet`` in its own process
group, so it never blocks the API and is stopped as a whole: every ``--poll`` seconds the
worker checks that the job is still its own (a ``DELETE`` sets it ``cancelled``) and
renews its lease; a cancelled job's process group gets SIGTERM (then SIGKILL) at once,
within a frame's work.  The subprocess also dies with its worker (``PR_SET_PDEATHSIG``),
so a killed worker leaves nothing writing into a folder that a re-run will use, and it
runs at a higher niceness than the worker (``--nice``), so a busy machine still lets the
worker renew its lease.

A worker whose server has gone (it was killed; this process outlived it) finishes the
job it holds, keeping the lease, and exits without claiming another.

Files of a job: ``DIR/jobs/<id>/`` is the render's own output folder (the CLI writes
manifest.json last, so a folder with a manifest holds a finished render);
``DIR/runs/<id>/`` holds the run's inline preset, its stdout (one JSON object) and stderr,
and ``result.json``, the stdout of a finished run, renamed into place.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from .db import JobStore
from .remote import stop_group as _stop

#: How much of stderr an error message keeps.
STDERR_TAIL = 2000
#: Seconds a worker waits for a cluster task it told to stop (the task stops its process
#: within a poll and a 2 s grace period; a task that does not answer is left behind).
STOP_WAIT = 15.0
#: Seconds a worker waits for the Dask scheduler (``FLAMECLI_CLUSTER_TIMEOUT`` overrides).
CLUSTER_TIMEOUT = 30.0
#: The name the service's Dask worker set-up is registered under.
SERVE_PLUGIN = "flamecli-serve-worker-setup"


def unlimited_limits():
    """A job's limits were checked on submission: when it runs, it is checked for sense only."""
    from ..runs.jobs import Limits

    return Limits(max_side=10 ** 6, max_frames=10 ** 12, max_duration=math.inf, max_particles=10 ** 15,
                  max_seeds=10 ** 6)


def job_dir(data: Path, job_id: str) -> Path:
    return data / "jobs" / job_id


def run_dir(data: Path, job_id: str) -> Path:
    return data / "runs" / job_id


def remove_job_files(data: Path, job_id: str) -> None:
    for folder in (job_dir(data, job_id), run_dir(data, job_id)):
        shutil.rmtree(folder, ignore_errors=True)


def _job_process_setup(nice: int) -> None:  # runs in the child, before exec
    if nice and hasattr(os, "nice"):
        os.nice(nice)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except OSError:
            pass


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.part")
    tmp.write_bytes(data)
    os.replace(tmp, path)


class _Heartbeat(threading.Thread):
    """Renews a job's lease every fifth of its length, whatever the worker is busy with
    (importing, validating, waiting on its job); ``lost`` is set when the job is no longer
    this worker's (cancelled, or taken by another after the lease ran out)."""

    def __init__(self, db_path: Path, job_id: str, owner: str, lease: float):
        super().__init__(name=f"lease-{job_id[:8]}", daemon=True)
        self.args = (db_path, job_id, owner, lease)
        self.done = threading.Event()
        self.lost = threading.Event()

    def run(self) -> None:
        db_path, job_id, owner, lease = self.args
        store = JobStore(db_path)
        try:
            while not self.done.wait(lease / 5):
                if not store.renew(job_id, owner, lease):
                    self.lost.set()
                    return
        finally:
            store.close()

    def stop(self) -> None:
        self.done.set()
        self.join()


class Worker:
    def __init__(self, data: str | os.PathLike, owner: str, *, lease_seconds: float = 10.0,
                 wall_seconds: float = 600.0, threads: int | None = None, parent: int | None = None,
                 poll_seconds: float = 0.1, nice: int = 0, cluster: str | None = None, fork: bool = True):
        self.data = Path(data)
        self.owner = owner
        self.lease = float(lease_seconds)
        self.wall = float(wall_seconds)
        self.threads = threads
        self.parent = parent
        self.poll = float(poll_seconds)
        self.nice = int(nice)
        self.stopping = False
        self.store = JobStore(self.data / "jobs.sqlite")
        self.cluster = cluster
        self.client = None  # a Dask client, with --cluster
        self.fork = fork  # start a job as a fork of this warm process (where it is safe)

    def connect(self) -> None:
        """With a cluster: connect, and set its workers up (threads, numba cache, one tiny
        render to warm it) before the first job; registered under one name, so that the
        server's other workers find it done."""
        from ..cli.batch import warm_render
        from ..runs.dask_worker import WorkerSetup
        from .remote import connect

        timeout = float(os.environ.get("FLAMECLI_CLUSTER_TIMEOUT") or CLUSTER_TIMEOUT)
        self.client = connect(self.cluster, timeout)
        self.client.wait_for_workers(1, timeout=timeout)
        hosts: dict[str, int] = {}
        for info in self.client.scheduler_info(n_workers=-1)["workers"].values():
            hosts[info["host"]] = hosts.get(info["host"], 0) + info["nthreads"]
        local = self.cluster.startswith(("tcp://127.", "tcp://localhost"))  # this machine: numba's own cache
        setup = WorkerSetup(hosts, node_cache=not local, warm_pairs=(), warm_calls=[warm_render])
        setup.name, setup.idempotent = SERVE_PLUGIN, True  # once per cluster, not once per server worker
        self.client.register_plugin(setup)

    def server_gone(self) -> bool:
        return self.parent is not None and os.getppid() != self.parent

    def run(self) -> None:
        signal.signal(signal.SIGTERM, self._on_term)
        signal.signal(signal.SIGINT, self._on_term)
        if self.cluster is not None:
            try:
                self.connect()
            except Exception as exc:  # the server restarts this worker: jobs wait in the queue
                print(f"flame serve: worker {self.owner}: cannot use the cluster {self.cluster}: {exc}",
                      file=sys.stderr, flush=True)
                time.sleep(5.0)
                sys.exit(1)
        _warm()
        while not self.stopping and not self.server_gone():
            job = self.store.claim(self.owner, self.lease)
            if job is None:
                time.sleep(self.poll)
                continue
            heartbeat = _Heartbeat(self.store.path, job["id"], self.owner, self.lease)
            heartbeat.start()
            try:
                self.run_job(job, heartbeat)
            finally:
                heartbeat.stop()

    def _on_term(self, signum, frame) -> None:
        self.stopping = True

    # ---------------------------------------------------------------- one job
    def run_job(self, job: dict, heartbeat: _Heartbeat | None = None) -> None:
        from ..runs.jobs import job_args, validate_job

        job_id = job["id"]
        out, run = job_dir(self.data, job_id), run_dir(self.data, job_id)
        remove_job_files(self.data, job_id)  # an earlier, interrupted attempt starts again from nothing
        run.mkdir(parents=True)
        try:
            spec = validate_job(job["spec"], unlimited_limits())  # its limits were checked on submission
            if self.threads is not None and (spec.threads is None or spec.threads > self.threads):
                from dataclasses import replace

                spec = replace(spec, threads=self.threads)
            args = job_args(spec, out, preset_file=run / "preset.toml")  # after `flame`
        except Exception as exc:  # a spec that validated on submission: the code changed under it
            self.store.finish(job_id, self.owner, "failed", {"kind": "bad_input", "message": str(exc),
                                                              "stage": None, "step": None})
            return
        if self.client is not None:
            outcome, rc, manifest = self._run_on_cluster(job, out, run, heartbeat)
        else:
            outcome, rc, manifest = self._run_here(job_id, args, spec.kind, out, run, heartbeat)
        if outcome == "stopping":
            self.store.release(job_id, self.owner)  # runs again, from the start, after a restart
            return
        if outcome == "cancelled":
            current = self.store.get(job_id)
            if current is not None and current["remove_files"]:
                remove_job_files(self.data, job_id)
                self.store.mark_files_removed(job_id)
            return
        if outcome == "wall":
            self.store.finish(job_id, self.owner, "failed", {
                "kind": "limit", "message": f"the job ran longer than the wall-time limit of {self.wall:g} s and "
                                            f"was stopped", "stage": None, "step": None})
            return
        if outcome == "lost":  # the cluster lost the task (the scheduler went away): run it again later
            self.store.release(job_id, self.owner)
            return
        self._record(job_id, spec.kind, rc, out, run, manifest)

    def _why_stop(self, job_id: str, heartbeat: _Heartbeat | None, started: float) -> str | None:
        if self.stopping:
            return "stopping"
        if (heartbeat is not None and heartbeat.lost.is_set()) or not self.store.still_mine(job_id, self.owner):
            return "cancelled"
        if time.monotonic() - started > self.wall:
            return "wall"
        return None

    def _run_here(self, job_id: str, args: list[str], kind, out: Path, run: Path, heartbeat):
        """``flame ARGS`` as a process of this worker -> (outcome, exit status, manifest): a
        fork of this warm process where that is safe, else ``python -m flamecli ARGS``."""
        if kind == "render":
            out.parent.mkdir(parents=True, exist_ok=True)
        started = time.monotonic()
        if self.fork and fork_is_safe():
            proc = _ForkedJob(args, run / "stdout.json", run / "stderr.txt", self.nice)
        else:
            argv = [sys.executable, "-m", "flamecli", *args]
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            with open(run / "stdout.json", "wb") as stdout, open(run / "stderr.txt", "wb") as stderr:
                proc = subprocess.Popen(argv, stdout=stdout, stderr=stderr, stdin=subprocess.DEVNULL, env=env,
                                        start_new_session=True, preexec_fn=lambda: _job_process_setup(self.nice))
        # the job's process (and group), and how it started
        _write_atomic(run / "pid", f"{proc.pid} {'fork' if isinstance(proc, _ForkedJob) else 'exec'}\n".encode())
        while True:
            try:
                proc.wait(timeout=self.poll)
                break
            except subprocess.TimeoutExpired:
                pass
            outcome = self._why_stop(job_id, heartbeat, started)
            if outcome is not None:
                _stop(proc)
                return outcome, None, False
        return None, proc.returncode, (out / "manifest.json").is_file()

    def _run_on_cluster(self, job: dict, out: Path, run: Path, heartbeat):
        """The job's ``flame`` process on a Dask worker (:mod:`.remote`): this worker keeps
        the lease and the checks, and tells the task through ``run/control.json``."""
        from distributed import CancelledError

        from .remote import run_task, write_control

        job_id = job["id"]
        token = f"{self.owner}:{job['attempts']}:{secrets.token_hex(4)}"
        beat, beat_every = 0, max(0.2, min(1.0, self.lease / 10))
        write_control(run, token, beat)
        payload = {"spec": job["spec"], "out": str(out), "run": str(run), "token": token, "poll": self.poll,
                   "stall": max(1.0, self.lease / 2), "nice": self.nice, "threads": self.threads}
        future = self.client.submit(run_task, payload, key=f"flame-serve-{job_id}-{token.rsplit(':', 1)[1]}",
                                    pure=False, retries=0)
        started = last_beat = time.monotonic()
        outcome = None
        try:
            while not future.done():
                time.sleep(self.poll)
                outcome = self._why_stop(job_id, heartbeat, started)
                if outcome is not None:
                    write_control(run, token, beat, stop=outcome)
                    try:  # the task stops its process within a poll and a grace period
                        future.result(timeout=STOP_WAIT)
                    except Exception:
                        pass
                    return outcome, None, False
                if time.monotonic() - last_beat >= beat_every:
                    beat += 1
                    write_control(run, token, beat)
                    last_beat = time.monotonic()
            try:
                report = future.result()
            except CancelledError:  # the scheduler lost it: the task may still run, so stop it first
                write_control(run, token, beat, stop="lost")
                time.sleep(self.poll + 2.5)  # its poll, then its SIGTERM grace
                return "lost", None, False
            except Exception as exc:  # the task raised (a worker without flamecli, a worker killed too often)
                report = {"rc": 1, "stdout": "", "stderr": f"{type(exc).__name__}: {exc}", "manifest": False,
                          "stopped": None}
        finally:
            future.release()
        if report.get("stopped"):
            return "lost", None, False  # it saw itself superseded: never recorded as this run
        where = {"address": self.cluster, "host": report.get("host"), "worker_pid": report.get("pid"),
                 "seconds": report.get("seconds")}
        _write_atomic(run / "cluster.json", json.dumps(where).encode("utf-8"))  # where the job ran
        _write_atomic(run / "stdout.json", report["stdout"].encode("utf-8"))
        _write_atomic(run / "stderr.txt", report["stderr"].encode("utf-8"))
        return None, report["rc"], bool(report["manifest"])

    def _record(self, job_id: str, kind: str, rc: int, out: Path, run: Path, manifest: bool) -> None:
        raw = (run / "stdout.json").read_bytes()
        try:
            result = json.loads(raw) if raw.strip() else None
        except ValueError:
            result = None
        tail = (run / "stderr.txt").read_bytes()[-STDERR_TAIL:].decode("utf-8", "replace").strip()
        if rc == 0 and isinstance(result, dict) and (kind != "render" or manifest):
            _write_atomic(run / "result.json", raw)
            self.store.finish(job_id, self.owner, "done")
            return
        if isinstance(result, dict) and isinstance(result.get("error"), dict):
            error = {k: result["error"].get(k) for k in ("kind", "message", "stage", "step")}
        elif rc < 0:
            error = {"kind": "crashed", "message": f"the flame process was ended by signal {-rc}: {tail}",
                     "stage": None, "step": None}
        else:
            error = {"kind": "failed", "message": f"the flame process exited with {rc}: {tail}",
                     "stage": None, "step": None}
        self.store.finish(job_id, self.owner, "failed", error)


def _warm() -> None:
    """Import the validators, the plugin registry and the command line before the first
    claim: a job then starts as a fork of this process with all of it loaded."""
    try:
        from ..cli import flame as cli  # noqa: F401  (the job's command; its numba kernels load in the job)
        from ..runs.jobs import validate_job

        validate_job({"kind": "render"})
    except Exception:
        pass


def fork_is_safe() -> bool:
    """A job may start as a fork of its worker: on Linux, and only while this process has
    started no numba thread pool (an OpenMP pool does not survive a fork)."""
    if not sys.platform.startswith("linux"):
        return False
    parallel = sys.modules.get("numba.np.ufunc.parallel")
    return parallel is None or not getattr(parallel, "_is_initialized", False)


class _ForkedJob:
    """``flame ARGS`` as a fork of this (warm) worker: what ``python -m flamecli ARGS`` does,
    less its start (Python, numpy, numba, the plugins: one to two CPU seconds).  The child is
    a process group of its own at ``nice``, dies with its worker (``PR_SET_PDEATHSIG``),
    writes its stdout and stderr to the run's files and exits with the command's exit code.
    ``wait``, ``pid`` and ``returncode`` as :class:`subprocess.Popen`'s, for :func:`_stop`."""

    def __init__(self, args: list[str], stdout: Path, stderr: Path, nice: int):
        self.args = list(args)
        self.returncode: int | None = None
        sys.stdout.flush()
        sys.stderr.flush()  # nothing of this process's buffers may end in the job's files
        out_fd = os.open(stdout, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        err_fd = os.open(stderr, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        pid = os.fork()
        if pid == 0:  # the child: never returns
            self._child(out_fd, err_fd, nice)
        os.close(out_fd)
        os.close(err_fd)
        self.pid = pid
        try:  # a descriptor that becomes readable when the child ends: wait without polling
            self._pidfd = os.pidfd_open(pid)
        except (AttributeError, OSError):
            self._pidfd = None

    def _child(self, out_fd: int, err_fd: int, nice: int) -> None:
        code = 1
        try:
            os.setsid()
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, signal.SIG_DFL)
            _job_process_setup(nice)
            null = os.open(os.devnull, os.O_RDONLY)
            os.dup2(null, 0)
            os.dup2(out_fd, 1)
            os.dup2(err_fd, 2)
            for fd in (null, out_fd, err_fd):
                os.close(fd)
            sys.argv = ["flame", *self.args]
            from ..cli.flame import main

            main.main(self.args, prog_name="flame")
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


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m flamecli.serve.worker", description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--owner", required=True)
    ap.add_argument("--lease", type=float, default=10.0)
    ap.add_argument("--wall", type=float, default=600.0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--parent", type=int, default=None)
    ap.add_argument("--poll", type=float, default=0.1)
    ap.add_argument("--nice", type=int, default=0, help="niceness added to each job's process")
    ap.add_argument("--cluster", default=None, help="a Dask scheduler's address: jobs run there")
    ap.add_argument("--exec", action="store_true", help="start each job as a new python process, never a fork")
    a = ap.parse_args(argv)
    worker = Worker(a.data, a.owner, lease_seconds=a.lease, wall_seconds=a.wall, threads=a.threads, parent=a.parent,
                    poll_seconds=a.poll, nice=a.nice, cluster=a.cluster, fork=not a.exec)
    try:
        worker.run()
    finally:
        if worker.client is not None:
            worker.client.close()


if __name__ == "__main__":
    main()
