"""Restarts lose nothing: flame serve as a subprocess on a loopback port, killed with SIGKILL
while jobs are queued and running, then started again over the same --data.

Two ways to die: the server alone (its workers outlive it, as workers started with setsid
would: they finish the job they hold, under its lease, and exit; nobody runs it twice), and
the server with its workers (their jobs' processes die with them; the leases run out and the
jobs run again from the start).  Every job finishes; every served file is complete."""
import io
import time

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")
from PIL import Image  # noqa: E402

from flamecli.serve.process import ServerProcess, request, wait_for  # noqa: E402

JOB = {"kind": "render", "threads": 1,
       "options": {"steps": 3, "every": 1, "preroll": 0.02, "size": "16x24", "renderer": "raymarch"}}
LEASE = "4"


def _states(server, ids):
    return {i: server.call("GET", f"/jobs/{i}")[1] for i in ids}


def _wait_done(server, ids, timeout=240):
    def all_finished():
        jobs = _states(server, ids)
        return jobs if all(j["state"] in ("done", "failed", "cancelled") for j in jobs.values()) else None

    return wait_for(all_finished, timeout, 0.3, "every job finished")


def _check_served(server, data, job_id):
    status, manifest = server.call("GET", f"/jobs/{job_id}/manifest")
    assert status == 200, manifest
    folder = data / "jobs" / job_id
    assert len(manifest["frames"]) == 3
    for frame in manifest["frames"]:
        status, png = server.call("GET", f"/jobs/{job_id}/files/{frame['file']}")
        assert status == 200
        image = Image.open(io.BytesIO(png))
        image.load()  # a truncated file fails here
        assert image.size == (16, 24)
        # the manifest is written last: no frame is newer
        assert (folder / frame["file"]).stat().st_mtime_ns <= (folder / "manifest.json").stat().st_mtime_ns
    assert not [p.name for p in folder.iterdir() if p.name.endswith(".part")]


def test_sigkill_mid_run_loses_no_job(tmp_path):
    data = tmp_path / "data"
    extra = ("--lease", LEASE, "--threads-per-job", "1", "--job-nice", "0")
    a = ServerProcess(data, workers=2, extra=extra, log=tmp_path / "a.log").start()
    try:
        ids = [a.call("POST", "/jobs", JOB)[1]["id"] for _ in range(2)]
        running = wait_for(lambda: [i for i, j in _states(a, ids).items() if j["state"] == "running"], 120, 0.1,
                           "a job running")
        # 1. the server alone: its workers go on with the jobs they hold
        a.kill_server()
    finally:
        a.stop()
    b = ServerProcess(data, workers=2, extra=extra, log=tmp_path / "b.log").start()
    try:
        jobs = _wait_done(b, ids)
        assert all(j["state"] == "done" for j in jobs.values()), jobs
        for i in running:
            assert jobs[i]["attempts"] == 1  # finished by the old worker, never run twice
        for i in ids:
            _check_served(b, data, i)

        # 2. the server and its workers at once: running jobs run again after their lease
        more = [b.call("POST", "/jobs", JOB)[1]["id"]]
        interrupted = wait_for(lambda: [i for i, j in _states(b, more).items() if j["state"] == "running"], 120,
                               0.05, "a job running")
        b.kill_group()
    finally:
        b.stop()
    c = ServerProcess(data, workers=2, extra=extra, log=tmp_path / "c.log").start()
    try:
        for i in interrupted:  # never served half-written while it runs again
            assert c.call("GET", f"/jobs/{i}/manifest")[0] == 404 or c.call("GET", f"/jobs/{i}")[1]["state"] == "done"
        jobs = _wait_done(c, ids + more)
        assert all(j["state"] == "done" for j in jobs.values()), jobs
        for i in interrupted:
            assert jobs[i]["attempts"] == 2  # re-run from the start once its lease ran out
        for i in more:
            _check_served(c, data, i)
        # raw request paths over a real socket: dot segments and encodings are 404s
        for path in (f"/jobs/{ids[0]}/files/..", f"/jobs/{ids[0]}/files/%2e%2e",
                     f"/jobs/{ids[0]}/files/..%2Fjobs.sqlite", f"/jobs/{ids[0]}/files/./frame_00000.png",
                     f"/jobs/{ids[0]}/files/%2e%2e%2f%2e%2e%2fjobs.sqlite", "/static/../app.py"):
            status, body = request(c.port, "GET", path)
            assert status == 404, (path, status)
            assert b"SQLite" not in (body if isinstance(body, bytes) else b"")
        health = c.call("GET", "/health")[1]
        assert health["jobs"]["done"] == 3 and health["jobs"]["queued"] == health["jobs"]["running"] == 0
    finally:
        c.stop()
    time.sleep(0.5)
