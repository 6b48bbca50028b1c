"""Load: 50 concurrent clients submitting and polling against flame serve with 2 workers,
bounded in count and time: no job lost, no 5xx, GET /health answering while every worker
is busy (its latency is reported by docs/serve_bench.py, not asserted here)."""
import threading
import time

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from flamecli.serve.process import ServerProcess, wait_for  # noqa: E402

CLIENTS = 50
POLL_FOR_S = 10.0
JOB = {"kind": "render", "threads": 1,
       "options": {"duration": 0.1, "fps": 30, "preroll": 0.05, "size": "16x24", "renderer": "raymarch"}}


def test_fifty_clients_lose_no_job_and_health_answers_while_workers_are_busy(tmp_path):
    server = ServerProcess(tmp_path / "data", workers=2, extra=("--threads-per-job", "1", "--job-nice", "0"),
                           log=tmp_path / "server.log").start()
    statuses: list[int] = []
    ids: list[str] = []
    health: list[tuple[int, int]] = []  # (status, running jobs)
    lock = threading.Lock()
    stop = threading.Event()

    def client():
        status, body = server.call("POST", "/jobs", JOB)
        with lock:
            statuses.append(status)
        if status != 201:
            return
        with lock:
            ids.append(body["id"])
        deadline = time.monotonic() + POLL_FOR_S
        while time.monotonic() < deadline:
            status, job = server.call("GET", f"/jobs/{body['id']}")
            with lock:
                statuses.append(status)
            if status != 200 or job["state"] in ("done", "failed", "cancelled"):
                return
            time.sleep(0.3)

    def watch_health():
        while not stop.is_set():
            status, body = server.call("GET", "/health")
            with lock:
                health.append((status, body["jobs"]["running"] if status == 200 else -1))
            time.sleep(0.2)

    try:
        watcher = threading.Thread(target=watch_health)
        watcher.start()
        threads = [threading.Thread(target=client) for _ in range(CLIENTS)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=POLL_FOR_S + 120)
        stop.set()
        watcher.join()

        assert not any(s >= 500 for s in statuses), sorted(set(statuses))
        assert len(ids) == CLIENTS == len(set(ids))
        assert all(s == 200 for s, _ in health)
        assert any(running == 2 for _, running in health), "never saw both workers busy"
        listed = {j["id"]: j for j in server.call("GET", "/jobs?limit=1000")[1]["jobs"]}
        assert set(ids) <= set(listed)  # no job lost
        counts = server.call("GET", "/health")[1]["jobs"]
        assert sum(counts.values()) == CLIENTS
        # the rest are cancelled (queued ones at once, running ones within a frame); a job
        # may finish between the listing and its DELETE, which then answers "done"
        for job_id in ids:
            if listed[job_id]["state"] in ("queued", "running"):
                assert server.call("DELETE", f"/jobs/{job_id}")[1]["state"] in ("cancelled", "done")
        wait_for(lambda: server.call("GET", "/health")[1]["jobs"]["running"] == 0, 60, 0.2, "no job running")
        final = server.call("GET", "/health")[1]["jobs"]
        assert final["queued"] == 0 and sum(final.values()) == CLIENTS
    finally:
        stop.set()
        server.stop()
