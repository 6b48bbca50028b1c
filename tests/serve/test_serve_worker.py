"""A service worker on its own (no HTTP): a job started as a fork of the warm worker (the
CLI's worker, given the ``flame`` command) writes exactly what the same job started as a new
``python -m flamecli`` process writes; the service's own worker, given no command, never forks."""
import os
import signal
import subprocess
import sys

import pytest

from flamecli.runs.jobs import validate_job
from flamecli.serve import db
from flamecli.serve.process import wait_for

JOB = {"kind": "render", "seed": 2, "threads": 1, "knobs": {"spread": 0.7},
       "options": {"duration": 0.1, "fps": 30, "size": "24x32", "renderer": "raymarch", "preroll": 0.05}}


def _run_one(data, *flags, module="flamecli.cli.serve_worker"):
    """One job through a worker process; -> (how its process started, {frame: bytes})."""
    data.mkdir(parents=True)
    store = db.JobStore(data / "jobs.sqlite")
    job = validate_job(JOB)
    store.add("a" * 32, job.kind, job.spec(), job.frames)
    worker = subprocess.Popen([sys.executable, "-m", module, "--data", str(data), "--owner", "w",
                               "--lease", "30", *flags])
    try:
        wait_for(lambda: store.get("a" * 32)["state"] in ("done", "failed"), 240, 0.2, "the job finished")
    finally:
        worker.send_signal(signal.SIGTERM)
        worker.wait(30)
    row = store.get("a" * 32)
    assert row["state"] == "done", row
    how = (data / "runs" / row["id"] / "pid").read_text().split()[1]
    folder = data / "jobs" / row["id"]
    return how, {p.name: p.read_bytes() for p in sorted(folder.glob("frame_*.png"))}


@pytest.mark.skipif(not sys.platform.startswith("linux") or not hasattr(os, "fork"), reason="forks on Linux only")
def test_a_forked_job_writes_what_a_new_process_writes(tmp_path):
    how_fork, forked = _run_one(tmp_path / "fork")
    how_exec, executed = _run_one(tmp_path / "exec", "--exec")
    how_plain, plain = _run_one(tmp_path / "plain", module="flamecli.serve.worker")
    assert (how_fork, how_exec, how_plain) == ("fork", "exec", "exec")
    assert len(forked) == 3 and forked == executed == plain  # byte for byte
