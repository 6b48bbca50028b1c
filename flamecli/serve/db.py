"""The job store: one SQLite database (standard library, WAL mode) under ``--data``, shared
by the server and its worker processes.

A job is a row: its spec (the validated :class:`~flamecli.runs.jobs.Job` as JSON), its state
(``queued`` -> ``running`` -> ``done`` | ``failed``; ``cancelled`` from either of the
first two) and, while running, a *lease*: the worker that claimed it and when the claim
runs out.  A worker renews its lease while the job runs; a job whose lease ran out (its
worker died, with or without its server) is claimed again and re-run from the start.
Claiming is one ``BEGIN IMMEDIATE`` transaction, so two workers never hold one job, even
workers of two servers (one killed, its workers still running, and its restarted successor).
"""
from __future__ import annotations

import json
import secrets
import sqlite3
import time
from pathlib import Path
from typing import Any

STATES = ("queued", "running", "done", "failed", "cancelled")
FINISHED = ("done", "failed", "cancelled")
#: A job interrupted this many times (its worker died while running it) fails instead of
#: running again: a job that kills its worker must not take the queue down with it.
MAX_ATTEMPTS = 3

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq           INTEGER PRIMARY KEY AUTOINCREMENT,
    id            TEXT UNIQUE NOT NULL,
    kind          TEXT NOT NULL,
    spec          TEXT NOT NULL,
    frames        INTEGER,
    state         TEXT NOT NULL,
    error         TEXT,
    created       REAL NOT NULL,
    started       REAL,
    finished      REAL,
    attempts      INTEGER NOT NULL DEFAULT 0,
    lease_owner   TEXT,
    lease_expires REAL,
    remove_files  INTEGER NOT NULL DEFAULT 0,
    files_removed INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (state, seq);
"""


def new_id() -> str:
    """Job ids are made by the server: 16 random bytes, hex (never a path, never guessed)."""
    return secrets.token_hex(16)


def is_id(text: str) -> bool:
    return len(text) == 32 and all(c in "0123456789abcdef" for c in text)


class JobStore:
    """The database at ``path``; one connection per store (open one store per thread)."""

    def __init__(self, path: str | Path, timeout: float = 30.0):
        self.path = Path(path)
        self.conn = sqlite3.connect(str(self.path), timeout=timeout, isolation_level=None,
                                    check_same_thread=False)
        self.conn.row_factory = sqlite3.Row
        self.conn.execute("PRAGMA journal_mode=WAL")
        self.conn.execute("PRAGMA synchronous=NORMAL")  # WAL: durable at checkpoints, never corrupt
        self.conn.executescript(_SCHEMA)

    def close(self) -> None:
        self.conn.close()

    # ---------------------------------------------------------------- the API's side
    def add(self, job_id: str, kind: str, spec: dict, frames: int | None, max_queued: int | None = None) -> bool:
        """Queue a job; False (nothing added) when ``max_queued`` jobs are already queued."""
        c = self.conn
        c.execute("BEGIN IMMEDIATE")
        try:
            if max_queued is not None:
                (queued,) = c.execute("SELECT COUNT(*) FROM jobs WHERE state = 'queued'").fetchone()
                if queued >= max_queued:
                    c.execute("ROLLBACK")
                    return False
            c.execute("INSERT INTO jobs (id, kind, spec, frames, state, created) VALUES (?, ?, ?, ?, 'queued', ?)",
                      (job_id, kind, json.dumps(spec), frames, time.time()))
            c.execute("COMMIT")
        except BaseException:
            c.execute("ROLLBACK")
            raise
        return True

    def get(self, job_id: str) -> dict[str, Any] | None:
        row = self.conn.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else _row(row)

    def list(self, limit: int = 100, state: str | None = None) -> list[dict[str, Any]]:
        if state is None:
            rows = self.conn.execute("SELECT * FROM jobs ORDER BY seq DESC LIMIT ?", (limit,))
        else:
            rows = self.conn.execute("SELECT * FROM jobs WHERE state = ? ORDER BY seq DESC LIMIT ?", (state, limit))
        return [_row(r) for r in rows]

    def counts(self) -> dict[str, int]:
        out = {s: 0 for s in STATES}
        for state, n in self.conn.execute("SELECT state, COUNT(*) FROM jobs GROUP BY state"):
            out[state] = n
        return out

    def cancel(self, job_id: str, remove_files: bool) -> str | None:
        """Cancel a queued or running job (its worker sees the state and stops the run);
        returns the state before, or None for an unknown id."""
        c = self.conn
        c.execute("BEGIN IMMEDIATE")
        try:
            row = c.execute("SELECT state FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                c.execute("ROLLBACK")
                return None
            before = row["state"]
            if before in ("queued", "running"):
                c.execute("UPDATE jobs SET state = 'cancelled', finished = ?, remove_files = ? WHERE id = ?",
                          (time.time(), int(remove_files), job_id))
            elif remove_files:
                c.execute("UPDATE jobs SET remove_files = 1 WHERE id = ?", (job_id,))
            c.execute("COMMIT")
        except BaseException:
            c.execute("ROLLBACK")
            raise
        return before

    def mark_files_removed(self, job_id: str) -> None:
        self.conn.execute("UPDATE jobs SET files_removed = 1 WHERE id = ?", (job_id,))

    # ---------------------------------------------------------------- the workers' side
    def claim(self, owner: str, lease_seconds: float) -> dict[str, Any] | None:
        """Take the oldest queued job, or a running one whose lease ran out (its worker is
        gone: it runs again from the start), and lease it to ``owner``."""
        c = self.conn
        now = time.time()
        c.execute("BEGIN IMMEDIATE")
        try:
            while True:
                row = c.execute("SELECT * FROM jobs WHERE state = 'queued' "
                                "OR (state = 'running' AND lease_expires < ?) ORDER BY seq LIMIT 1", (now,)).fetchone()
                if row is None:
                    c.execute("COMMIT")
                    return None
                if row["attempts"] >= MAX_ATTEMPTS:
                    error = {"kind": "interrupted", "message": f"the job's worker died {row['attempts']} times while "
                             f"running it; not run again", "stage": None, "step": None}
                    c.execute("UPDATE jobs SET state = 'failed', error = ?, finished = ?, lease_owner = NULL "
                              "WHERE id = ?", (json.dumps(error), now, row["id"]))
                    continue
                c.execute("UPDATE jobs SET state = 'running', lease_owner = ?, lease_expires = ?, started = ?, "
                          "attempts = attempts + 1 WHERE id = ?", (owner, now + lease_seconds, now, row["id"]))
                c.execute("COMMIT")
                job = _row(row)
                job.update(state="running", lease_owner=owner, attempts=row["attempts"] + 1, started=now)
                return job
        except BaseException:
            c.execute("ROLLBACK")
            raise

    def renew(self, job_id: str, owner: str, lease_seconds: float) -> bool:
        """Extend the lease; False when the job is no longer this worker's to run (cancelled,
        or its lease ran out and another worker took it)."""
        cur = self.conn.execute("UPDATE jobs SET lease_expires = ? "
                                "WHERE id = ? AND lease_owner = ? AND state = 'running'",
                                (time.time() + lease_seconds, job_id, owner))
        return cur.rowcount == 1

    def still_mine(self, job_id: str, owner: str) -> bool:
        row = self.conn.execute("SELECT state, lease_owner FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return row is not None and row["state"] == "running" and row["lease_owner"] == owner

    def finish(self, job_id: str, owner: str, state: str, error: dict | None = None) -> bool:
        """Record the end of a run, only if the job is still this worker's."""
        assert state in FINISHED
        cur = self.conn.execute("UPDATE jobs SET state = ?, error = ?, finished = ?, lease_owner = NULL "
                                "WHERE id = ? AND lease_owner = ? AND state = 'running'",
                                (state, None if error is None else json.dumps(error), time.time(), job_id, owner))
        return cur.rowcount == 1

    def release(self, job_id: str, owner: str) -> None:
        """Give a job back to the queue (its worker is shutting down): it runs again later."""
        self.conn.execute("UPDATE jobs SET state = 'queued', lease_owner = NULL, lease_expires = NULL, "
                          "attempts = MAX(attempts - 1, 0) WHERE id = ? AND lease_owner = ? AND state = 'running'",
                          (job_id, owner))


def _row(row: sqlite3.Row) -> dict[str, Any]:
    out = dict(row)
    out["spec"] = json.loads(out["spec"])
    out["error"] = None if out["error"] is None else json.loads(out["error"])
    out["remove_files"] = bool(out["remove_files"])
    out["files_removed"] = bool(out["files_removed"])
    return out
