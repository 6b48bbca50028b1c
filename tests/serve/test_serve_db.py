"""The job store of flame serve: claims, leases, cancels (no processes, no HTTP)."""
import time

from flamecli.serve import db


def _store(tmp_path):
    return db.JobStore(tmp_path / "jobs.sqlite")


def test_a_job_is_claimed_once_until_its_lease_runs_out(tmp_path):
    a, b = _store(tmp_path), _store(tmp_path)  # two workers (of two servers, say)
    a.add("j1", "render", {"kind": "render"}, 3)
    job = a.claim("worker-a", lease_seconds=0.3)
    assert job["id"] == "j1" and job["attempts"] == 1
    assert b.claim("worker-b", lease_seconds=0.3) is None  # held
    assert a.renew("j1", "worker-a", 0.3)
    assert not b.renew("j1", "worker-b", 0.3) and not b.finish("j1", "worker-b", "done")
    time.sleep(0.4)  # worker-a died: its lease runs out
    again = b.claim("worker-b", lease_seconds=10)
    assert again["id"] == "j1" and again["attempts"] == 2
    assert not a.renew("j1", "worker-a", 10) and not a.still_mine("j1", "worker-a")
    assert not a.finish("j1", "worker-a", "done")  # the old run cannot record itself
    assert b.finish("j1", "worker-b", "done")
    assert a.get("j1")["state"] == "done" and a.get("j1")["lease_owner"] is None


def test_jobs_are_claimed_oldest_first_and_a_full_queue_refuses(tmp_path):
    s = _store(tmp_path)
    for i in range(3):
        assert s.add(f"j{i}", "simulate", {"kind": "simulate"}, None, max_queued=3)
    assert not s.add("j3", "simulate", {"kind": "simulate"}, None, max_queued=3)
    assert [s.claim("w", 10)["id"] for _ in range(3)] == ["j0", "j1", "j2"]
    assert s.claim("w", 10) is None
    assert s.counts() == {"queued": 0, "running": 3, "done": 0, "failed": 0, "cancelled": 0}


def test_cancel_and_release(tmp_path):
    s = _store(tmp_path)
    s.add("q", "render", {}, 1)
    s.add("r", "render", {}, 1)
    assert s.cancel("q", remove_files=False) == "queued"
    assert s.get("q")["state"] == "cancelled"
    assert s.claim("w", 10)["id"] == "r"  # the cancelled one is never claimed
    assert s.cancel("r", remove_files=True) == "running"
    assert not s.still_mine("r", "w") and s.get("r")["remove_files"]
    assert s.cancel("nope", False) is None
    s.add("g", "render", {}, 1)
    s.claim("w", 10)
    s.release("g", "w")  # a graceful stop gives it back, not counted as an attempt
    assert s.get("g")["state"] == "queued" and s.get("g")["attempts"] == 0


def test_a_job_whose_worker_keeps_dying_fails_instead_of_running_forever(tmp_path):
    s = _store(tmp_path)
    s.add("bad", "render", {}, 1)
    for attempt in range(1, db.MAX_ATTEMPTS + 1):
        assert s.claim("w", 0.0)["attempts"] == attempt
        time.sleep(0.01)
    assert s.claim("w", 0.0) is None
    job = s.get("bad")
    assert job["state"] == "failed" and job["error"]["kind"] == "interrupted"


def test_the_store_is_in_wal_mode_and_ids_are_not_paths(tmp_path):
    s = _store(tmp_path)
    assert s.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    ids = {db.new_id() for _ in range(100)}
    assert len(ids) == 100 and all(db.is_id(i) for i in ids)
    assert not any(db.is_id(t) for t in ("..", "../" + "a" * 29, "A" * 32, "g" * 32, ""))
