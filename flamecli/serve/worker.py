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

The job's folders are :mod:`.jobfiles`; its process, :mod:`.jobproc`.  A worker started
as ``python -m flamecli.serve.worker`` runs every job as a new ``python -m flamecli``
process; the one ``flame serve`` starts (:mod:`flamecli.cli.serve_worker`) is given the
``flame`` command, and starts a job as a fork of itself where that is safe.
"""
from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from .db import JobStore
from .jobfiles import STDERR_TAIL, job_dir, remove_job_files, run_dir, write_atomic
from .jobproc import Command, ForkedJob, fork_is_safe, runnable_job, start_process, stop_group

#: Seconds a worker waits for a cluster task it told to stop (the task stops its process
#: within a poll and a 2 s grace period; a task that does not answer is left behind).
STOP_WAIT = 15.0
#: Seconds a worker waits for the Dask scheduler (``FLAMECLI_CLUSTER_TIMEOUT`` overrides).
CLUSTER_TIMEOUT = 30.0
#: The name the service's Dask worker set-up is registered under.
SERVE_PLUGIN = "flamecli-serve-worker-setup"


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
                 poll_seconds: float = 0.1, nice: int = 0, cluster: str | None = None, fork: bool = True,
                 command: Command | None = None, warm: Callable[[], None] | None = None):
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
        #: ``flame ARGS`` in this process (the CLI gives it): a job then starts as a fork of
        #: this warm process where that is safe; without it, always as a new process
        self.command = command if fork else None
        self.warm = warm  # what the command loads, loaded once before the first claim

    def connect(self) -> None:
        """With a cluster: connect, and set its workers up (threads, numba cache, one tiny
        render to warm it) before the first job; registered under one name, so that the
        server's other workers find it done."""
        from ..runs.dask_worker import WorkerSetup
        from ..runs.jobs import warm_render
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
        self._warm()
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

    def _warm(self) -> None:
        """Import the validators, the plugin registry and the command before the first claim:
        a forked job then starts with all of it loaded (its numba kernels load in the job)."""
        from ..runs.jobs import warm_validators

        if self.warm is not None:
            try:
                self.warm()
            except Exception:  # the job that needs it says what is wrong
                pass
        warm_validators()

    # ---------------------------------------------------------------- one job
    def run_job(self, job: dict, heartbeat: _Heartbeat | None = None) -> None:
        from ..runs.jobs import job_args

        job_id = job["id"]
        out, run = job_dir(self.data, job_id), run_dir(self.data, job_id)
        remove_job_files(self.data, job_id)  # an earlier, interrupted attempt starts again from nothing
        run.mkdir(parents=True)
        try:
            spec = runnable_job(job["spec"], self.threads)  # its limits were checked on submission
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
        if self.command is not None and fork_is_safe():
            proc = ForkedJob(self.command, args, run / "stdout.json", run / "stderr.txt", self.nice)
        else:
            with open(run / "stdout.json", "wb") as stdout, open(run / "stderr.txt", "wb") as stderr:
                proc = start_process([sys.executable, "-m", "flamecli", *args], stdout, stderr, self.nice)
        # the job's process (and group), and how it started
        write_atomic(run / "pid", f"{proc.pid} {'fork' if isinstance(proc, ForkedJob) else 'exec'}\n".encode())
        while True:
            try:
                proc.wait(timeout=self.poll)
                break
            except subprocess.TimeoutExpired:
                pass
            outcome = self._why_stop(job_id, heartbeat, started)
            if outcome is not None:
                stop_group(proc)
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
        write_atomic(run / "cluster.json", json.dumps(where).encode("utf-8"))  # where the job ran
        write_atomic(run / "stdout.json", report["stdout"].encode("utf-8"))
        write_atomic(run / "stderr.txt", report["stderr"].encode("utf-8"))
        return None, report["rc"], bool(report["manifest"])

    def _record(self, job_id: str, kind: str, rc: int, out: Path, run: Path, manifest: bool) -> None:
        raw = (run / "stdout.json").read_bytes()
        try:
            result = json.loads(raw) if raw.strip() else None
        except ValueError:
            result = None
        tail = (run / "stderr.txt").read_bytes()[-STDERR_TAIL:].decode("utf-8", "replace").strip()
        if rc == 0 and isinstance(result, dict) and (kind != "render" or manifest):
            write_atomic(run / "result.json", raw)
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


def main(argv: list[str] | None = None, *, command: Command | None = None, warm: Callable[[], None] | None = None,
         prog: str = "python -m flamecli.serve.worker") -> None:
    """The worker process: its options, then :meth:`Worker.run` until SIGTERM.  ``command``
    and ``warm``: what the CLI's worker (:mod:`flamecli.cli.serve_worker`) gives it."""
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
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
                    poll_seconds=a.poll, nice=a.nice, cluster=a.cluster, fork=not a.exec, command=command, warm=warm)
    try:
        worker.run()
    finally:
        if worker.client is not None:
            worker.client.close()


if __name__ == "__main__":
    main()
