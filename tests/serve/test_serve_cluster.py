"""flame serve --cluster (issue 17): the service's jobs run on a Dask cluster, here a
LocalCluster of 2 single-threaded worker processes reached by its address, as a real
scheduler would be.  The job store, the leases and the checks stay with the server's
workers; a job's flame process runs under a Dask worker and is stopped through the run's
control file: a cancel within a frame, a worker that died (the heartbeat stalls).  The
files equal a local run's; an unreachable scheduler is exit code 2 at start."""
from __future__ import annotations

import io
import json
import os
from pathlib import Path

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx")
distributed = pytest.importorskip("distributed")
from click.testing import CliRunner  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402
from PIL import Image  # noqa: E402

from flamecli.serve.app import create_app  # noqa: E402
from flamecli.serve.process import ServerProcess, wait_for  # noqa: E402

JOB = {"kind": "render", "seed": 3, "threads": 1, "knobs": {"height": 0.7},
       "options": {"duration": 0.1, "fps": 30, "size": "32x48", "renderer": "raymarch", "preroll": 0.05}}
LONG = {"kind": "render", "threads": 1,
        "options": {"duration": 10, "fps": 30, "size": "64x64", "renderer": "raymarch", "preroll": 0.05}}
needs_proc = pytest.mark.skipif(not os.path.isdir("/proc"), reason="needs /proc to see the job's process")


def _state(get, job_id, states=("done", "failed", "cancelled"), timeout=240.0):
    def finished():
        job = get(job_id)
        return job if job["state"] in states else None

    return wait_for(finished, timeout, 0.2, f"job {job_id} in {states}")


def _frames(c, job_id) -> dict[str, bytes]:
    manifest = c.get(f"/jobs/{job_id}/manifest").json()
    return {f["file"]: c.get(f"/jobs/{job_id}/files/{f['file']}").content for f in manifest["frames"]}


def _job_processes(job_dir: Path) -> dict[int, int]:
    """{pid: parent pid} of the processes writing into ``job_dir`` (the job's flame render)."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
            ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if str(job_dir).encode() in cmdline and b"render" in cmdline:
            out[int(entry)] = ppid
    return out


def test_a_job_on_the_cluster_equals_the_same_job_run_here(cluster, tmp_path):
    address, client = cluster
    with TestClient(create_app(tmp_path / "here", workers=1, threads_per_job=1)) as c:
        job_id = c.post("/jobs", json=JOB).json()["id"]
        assert _state(lambda i: c.get(f"/jobs/{i}").json(), job_id)["state"] == "done"
        here = _frames(c, job_id)
    data = tmp_path / "there"
    with TestClient(create_app(data, workers=1, threads_per_job=1, cluster=address)) as c:
        assert c.get("/health").json()["cluster"] == address
        job_id = c.post("/jobs", json=JOB).json()["id"]
        job = _state(lambda i: c.get(f"/jobs/{i}").json(), job_id)
        assert job["state"] == "done", job
        there = _frames(c, job_id)
        assert c.get(f"/jobs/{job_id}/result").json()["frames"]  # the render's manifest, as printed
    where = json.loads((data / "runs" / job_id / "cluster.json").read_text())
    assert where["worker_pid"] in client.run(os.getpid).values()  # it ran under a Dask worker
    assert where["worker_pid"] != os.getpid()
    assert len(here) == 3 and list(there) == list(here)
    assert there == here  # byte for byte
    for png in there.values():
        Image.open(io.BytesIO(png)).load()


@needs_proc
def test_cancel_stops_the_job_on_the_cluster_within_a_frame(cluster, tmp_path):
    address, client = cluster
    data = tmp_path / "data"
    with TestClient(create_app(data, workers=1, threads_per_job=1, cluster=address)) as c:
        job_id = c.post("/jobs", json=LONG).json()["id"]
        job_dir = data.resolve() / "jobs" / job_id
        procs = wait_for(lambda: _job_processes(job_dir), 240, 0.1, "the job's flame process")
        assert set(procs.values()) <= set(client.run(os.getpid).values())  # a Dask worker's child
        frames_at_cancel = len(list(job_dir.glob("frame_*.png")))
        assert c.delete(f"/jobs/{job_id}").json()["state"] == "cancelled"
        wait_for(lambda: not _job_processes(job_dir), 30, 0.05, "the cancelled job's process gone")
        assert len(list(job_dir.glob("frame_*.png"))) <= frames_at_cancel + 1  # at most the frame in hand
        assert not (job_dir / "manifest.json").exists()
        wait_for(lambda: not any(client.processing().values()), 30, 0.1, "the cluster idle again")
        assert c.get(f"/jobs/{job_id}").json()["state"] == "cancelled"
        assert c.get(f"/jobs/{job_id}/manifest").status_code == 404


@needs_proc
def test_a_killed_server_leaves_nothing_running_on_the_cluster_and_the_job_reruns(cluster, tmp_path):
    """SIGKILL the server and its workers mid-job: the task on the cluster sees the heartbeat
    stop and ends its process before the lease runs out; after a restart the job runs again
    from the start and is served complete."""
    address, client = cluster
    data = tmp_path / "data"
    extra = ("--cluster", address, "--lease", "4", "--threads-per-job", "1", "--job-nice", "0")
    # long enough to outlive the stall's detection on a quiet machine with the eighth
    # session's kernels (2 s of flame finished in the 2 s before the SIGTERM)
    job = {**LONG, "options": {**LONG["options"], "size": "24x24"}}
    a = ServerProcess(data, workers=1, extra=extra, log=tmp_path / "a.log").start()
    try:
        job_id = a.call("POST", "/jobs", job)[1]["id"]
        job_dir = data.resolve() / "jobs" / job_id
        wait_for(lambda: _job_processes(job_dir), 240, 0.05, "the job's flame process")
        a.kill_group()
    finally:
        a.stop()
    # the stall is half the 4 s lease, then SIGTERM: stopped, not finished
    wait_for(lambda: not _job_processes(job_dir), 30, 0.1, "the orphaned job's process gone")
    assert not (job_dir / "manifest.json").exists()
    wait_for(lambda: not any(client.processing().values()), 30, 0.1, "the cluster idle again")
    b = ServerProcess(data, workers=1, extra=extra, log=tmp_path / "b.log").start()
    try:
        done = _state(lambda i: b.call("GET", f"/jobs/{i}")[1], job_id)
        assert done["state"] == "done" and done["attempts"] == 2, done
        status, manifest = b.call("GET", f"/jobs/{job_id}/manifest")
        assert status == 200 and len(manifest["frames"]) == LONG["options"]["duration"] * LONG["options"]["fps"]
        for frame in manifest["frames"]:
            status, png = b.call("GET", f"/jobs/{job_id}/files/{frame['file']}")
            assert status == 200
            Image.open(io.BytesIO(png)).load()
    finally:
        b.stop()


@pytest.mark.parametrize("how", ["option", "environment"])
def test_an_unreachable_scheduler_is_exit_2_at_start(tmp_path, how):
    from flamecli.cli.flame import main

    address = "tcp://127.0.0.1:9"  # discard: nothing listens
    args = ["serve", "--data", str(tmp_path / "data"), "--port", "0"]
    env = {"FLAMECLI_CLUSTER_TIMEOUT": "2"}
    if how == "option":
        args += ["--cluster", address]
    else:
        env["FLAMECLI_CLUSTER"] = address
    res = CliRunner().invoke(main, args, env=env)
    assert res.exit_code == 2, res.output
    assert address in res.stderr and "cannot reach a Dask scheduler" in res.stderr
    assert not (tmp_path / "data" / "jobs.sqlite").exists()  # nothing started


@pytest.mark.parametrize("text", ["local:0", "http://host:8786", "nohost"])
def test_a_malformed_cluster_is_exit_2(tmp_path, text):
    from flamecli.cli.flame import main

    res = CliRunner().invoke(main, ["serve", "--data", str(tmp_path), "--cluster", text])
    assert res.exit_code == 2 and "--cluster" in res.stderr


def test_a_local_cluster_of_the_servers_own(tmp_path):
    """--cluster local:1: the server starts a LocalCluster in a process of its own, the job
    runs there, and the cluster stops with the server."""
    data = tmp_path / "data"
    server = ServerProcess(data, workers=1, extra=("--cluster", "local:1", "--threads-per-job", "1"),
                           log=tmp_path / "log").start()
    try:
        health = server.call("GET", "/health")[1]
        assert health["cluster"].startswith("tcp://127.0.0.1:")
        job_id = server.call("POST", "/jobs", JOB)[1]["id"]
        assert _state(lambda i: server.call("GET", f"/jobs/{i}")[1], job_id)["state"] == "done"
        where = json.loads((data / "runs" / job_id / "cluster.json").read_text())
        assert where["address"] == health["cluster"] and where["worker_pid"] != server.pid
    finally:
        server.stop()
    gone = lambda: not Path(f"/proc/{where['worker_pid']}").exists()  # noqa: E731
    wait_for(gone, 30, 0.2, "the LocalCluster's worker stopped with the server")
