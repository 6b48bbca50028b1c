"""Service jobs on a Dask cluster (``flame serve --cluster ADDRESS``, issue 17).

The server's worker processes stay where they are: each claims a job from SQLite, holds
its lease and watches for a cancel exactly as for a local job.  Only the ``flame``
process moves: the worker submits :func:`run_task` to the cluster, and the Dask worker
that takes it runs ``python -m flamecli render ... --out DIR/jobs/<id>`` there, into the
data folder (shared storage on a real cluster).

The worker and the task talk through one small file, ``DIR/runs/<id>/control.json``,
rewritten (atomically) by the worker: the attempt's token, a heartbeat count and, when
the job must end, why (``cancelled``, ``wall``, ``stopping``).  The task reads it every
``poll`` seconds while its process runs and stops the process group (SIGTERM, then
SIGKILL) when

* the file asks it to stop (a ``DELETE``, the wall-time limit, a graceful shutdown):
  within a frame's work, as a local job;
* the file is gone or names another attempt (the job was claimed again: its folder is
  being emptied for the new run);
* the heartbeat has not moved for ``stall`` seconds (the worker that submitted it died,
  with or without its server): half the lease, so that the task has stopped before the
  lease runs out and the job is claimed again.  A Dask task cannot be killed from outside,
  and nothing else would stop it: this is what ``PR_SET_PDEATHSIG`` is for a local job.

The task returns a small report (exit status, stdout, the end of stderr, whether the
manifest was written); frames never travel over the wire.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from .jobfiles import STDERR_TAIL, write_atomic
from .jobproc import runnable_job, start_process, stop_group

CONTROL = "control.json"


def write_control(run: Path, token: str, beat: int, stop: str | None = None) -> None:
    """The worker's side: rewrite ``run/control.json`` atomically."""
    write_atomic(run / CONTROL, json.dumps({"token": token, "beat": beat, "stop": stop}).encode("utf-8"))


def read_control(run: Path) -> dict[str, Any] | None:
    try:
        data = json.loads((run / CONTROL).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def run_task(payload: dict[str, Any]) -> dict[str, Any]:
    """Run one service job on this (Dask worker's) machine; never raises for a failed job.

    ``payload``: ``spec`` (the job as the store holds it), ``out`` and ``run`` (its output
    and run folders under the data folder), ``token`` (the attempt), ``poll``, ``stall``
    (seconds), ``nice``, ``threads`` (the operator's cap, or None)."""
    from ..runs.jobs import job_argv

    start = time.monotonic()
    out, run, token = Path(payload["out"]), Path(payload["run"]), payload["token"]
    poll, stall = float(payload["poll"]), float(payload["stall"])
    report: dict[str, Any] = {"rc": None, "stdout": "", "stderr": "", "manifest": False, "stopped": None,
                              "host": os.uname().nodename, "pid": os.getpid()}
    control = read_control(run)
    if control is None or control.get("token") != token or control.get("stop"):
        report["stopped"] = "superseded" if control is None or control.get("token") != token else control["stop"]
        return report
    spec = runnable_job(payload["spec"], payload.get("threads"))
    # a task Dask ran again (its first worker died) starts from nothing, as a re-claimed job does
    shutil.rmtree(out, ignore_errors=True)
    if spec.kind == "render":
        out.parent.mkdir(parents=True, exist_ok=True)
    argv = job_argv(spec, out, preset_file=run / "preset.toml")
    with tempfile.TemporaryFile() as stdout, tempfile.TemporaryFile() as stderr:
        proc = start_process(argv, stdout, stderr, int(payload.get("nice") or 0))
        beat, beat_seen = control.get("beat"), time.monotonic()
        while True:
            try:
                proc.wait(timeout=poll)
                break
            except subprocess.TimeoutExpired:
                pass
            control = read_control(run)
            now = time.monotonic()
            reason = None
            if control is None or control.get("token") != token:
                reason = "superseded"
            elif control.get("stop"):
                reason = str(control["stop"])
            elif control.get("beat") != beat:
                beat, beat_seen = control.get("beat"), now
            elif now - beat_seen > stall:
                reason = "orphaned"  # the worker that submitted this is gone
            if reason is not None:
                stop_group(proc)
                report["stopped"] = reason
                break
        stdout.seek(0)
        stderr.seek(0)
        report["stdout"] = stdout.read().decode("utf-8", "replace")
        stderr.seek(0, os.SEEK_END)
        stderr.seek(max(0, stderr.tell() - STDERR_TAIL))
        report["stderr"] = stderr.read().decode("utf-8", "replace")
    report["rc"] = proc.returncode
    report["manifest"] = (out / "manifest.json").is_file()
    report["seconds"] = time.monotonic() - start
    return report


def connect(address: str, timeout: float):
    """A Dask client of ``address`` (BadInput naming it when no scheduler answers)."""
    import distributed

    from ..config.params import BadInput

    try:
        return distributed.Client(address, timeout=timeout, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise BadInput(f"--cluster {address}: cannot reach a Dask scheduler there ({exc})") from None


def main(argv: list[str] | None = None) -> None:
    """``python -m flamecli.serve.remote --local N --port P --parent PID``: the LocalCluster of
    a ``flame serve --cluster local[:N]``, in a process of its own (the server stays light).
    It ends when its server stops it (SIGTERM) or, once the server is gone, when no client
    (no worker of that server) is connected any more."""
    import argparse
    import logging

    import distributed

    from ..runs.dask_worker import cores

    ap = argparse.ArgumentParser(prog="python -m flamecli.serve.remote")
    ap.add_argument("--local", type=int, default=None)
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--parent", type=int, required=True)
    a = ap.parse_args(argv)
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    signal.signal(signal.SIGINT, lambda *_: stopping.append(1))
    n = a.local or cores()
    share = max(1, cores() // n)
    cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       scheduler_port=a.port, dashboard_address=None, silence_logs=logging.ERROR,
                                       env={"NUMBA_NUM_THREADS": str(share), "OPENBLAS_NUM_THREADS": "1"})
    print(f"flame serve: LocalCluster of {n} workers at {cluster.scheduler_address}", file=sys.stderr, flush=True)
    try:
        while not stopping:
            time.sleep(0.5)
            if os.getppid() != a.parent and len(cluster.scheduler.clients) <= 1:
                break  # the server is gone and so are its workers
    finally:
        cluster.close(timeout=10)


if __name__ == "__main__":
    main()
