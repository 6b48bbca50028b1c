"""A ``flame serve`` in a subprocess on a loopback port, and a small HTTP client (standard
library only): what the restart, load and page tests and ``docs/serve_bench.py`` drive."""
from __future__ import annotations

import http.client
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from .pool import free_port

__all__ = ["ServerProcess", "free_port", "request", "wait_for"]


def request(port: int, method: str, path: str, body: Any = None, token: str | None = None,
            timeout: float = 30.0, raw: bytes | None = None) -> tuple[int, Any]:
    """One request to 127.0.0.1:port; returns (status, parsed JSON or bytes)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        headers = {}
        data = raw
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        if token is not None:
            headers["Authorization"] = f"Bearer {token}"
        conn.request(method, path, body=data, headers=headers)
        resp = conn.getresponse()
        payload = resp.read()
        if (resp.getheader("content-type") or "").startswith("application/json"):
            return resp.status, json.loads(payload)
        return resp.status, payload
    finally:
        conn.close()


class ServerProcess:
    """``python -m flamecli serve`` in its own session (so that its whole group can be
    killed at once); ``started_s`` is the time from the start to the first answer."""

    def __init__(self, data: str | os.PathLike, *, workers: int = 2, port: int | None = None,
                 extra: tuple[str, ...] = (), token: str | None = None, log: str | os.PathLike | None = None):
        self.data = Path(data)
        self.port = port or free_port()
        self.token = token
        self.argv = [sys.executable, "-m", "flamecli", "serve", "--port", str(self.port), "--data", str(self.data),
                     "--workers", str(workers), *extra]
        self.log = open(log, "ab") if log is not None else subprocess.DEVNULL
        self.proc: subprocess.Popen | None = None
        self.started_s: float | None = None

    def start(self, timeout: float = 60.0) -> "ServerProcess":
        t0 = time.perf_counter()
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=self.log, stderr=self.log,
                                     start_new_session=True)
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"flame serve exited with {self.proc.returncode}: {' '.join(self.argv)}")
            try:
                status, _ = request(self.port, "GET", "/health", token=self.token, timeout=2.0)
                if status == 200:
                    break
            except OSError:
                pass
            if time.perf_counter() - t0 > timeout:
                raise RuntimeError(f"flame serve did not answer within {timeout:g} s")
            time.sleep(0.02)
        self.started_s = time.perf_counter() - t0
        return self

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def call(self, method: str, path: str, body: Any = None, **kw) -> tuple[int, Any]:
        return request(self.port, method, path, body, token=kw.pop("token", self.token), **kw)

    def kill_server(self) -> None:
        """SIGKILL the server process only: its workers outlive it (as if started with setsid)."""
        os.kill(self.pid, signal.SIGKILL)
        self.proc.wait()

    def kill_group(self) -> None:
        """SIGKILL the server and its workers at once (their jobs' processes die with them)."""
        try:
            os.killpg(self.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait()

    def stop(self, timeout: float = 20.0) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.kill_group()
        if self.log is not subprocess.DEVNULL:
            self.log.close()

    def __enter__(self) -> "ServerProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def wait_for(predicate, timeout: float, interval: float = 0.2, what: str = "condition"):
    """Poll ``predicate()`` until it returns something truthy; that value, or TimeoutError."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not reached within {timeout:g} s")
        time.sleep(interval)
