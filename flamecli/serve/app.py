"""The HTTP API and the page: ``create_app(data_dir, ...)`` -> a FastAPI application.

Requests are answered from the job store (:mod:`.db`) and the jobs' folders; nothing heavy
runs in this process (jobs run in worker processes, :mod:`.worker`, which the app starts
and watches while it is up).  Every error is ``{"error": {"kind", "message", ...}}`` with
the field named for a bad job (422), a body over the limit (413), a full queue (429), a
missing token (401) and anything not found (404, also for every file name a job's
manifest does not list).
"""
from __future__ import annotations

import json
import os
import re
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import zipfile
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Optional

from fastapi import FastAPI, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from pydantic import BaseModel
from starlette.background import BackgroundTask
from starlette.exceptions import HTTPException

from .. import __version__
from . import db
from .worker import job_dir, remove_job_files, run_dir

PAGE_DIR = Path(__file__).with_name("page")
PAGE_FILES = {"page.js": "text/javascript; charset=utf-8", "page.css": "text/css; charset=utf-8"}
_FRAME = re.compile(r"^frame_\d{5,}\.png$")
_SAFE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
_CONTENT_TYPES = {".png": "image/png", ".gif": "image/gif", ".apng": "image/apng", ".json": "application/json"}


@dataclass(frozen=True)
class ServeConfig:
    """What an operator sets (``flame serve --max-...``)."""

    workers: int = 2
    token: str | None = None
    max_queued: int = 1000
    max_body_bytes: int = 64 * 1024
    wall_seconds: float = 600.0
    lease_seconds: float = 10.0
    threads_per_job: int | None = None
    poll_seconds: float = 0.1
    #: Jobs' processes run this much nicer than the server and its workers, so that the API
    #: answers (and the workers renew their leases) first on a machine the renders fill.
    job_nice: int = 5
    limits: Any = None  # flamecli.runs.jobs.Limits; None: its defaults
    #: A Dask scheduler's address, or ``local[:N]``: the workers' jobs run there (issue 17).
    cluster: str | None = None


# --------------------------------------------------------------------------- response models
class ErrorInfo(BaseModel):
    kind: str
    message: str
    field: Optional[str] = None
    stage: Optional[str] = None
    step: Optional[int] = None


class ErrorBody(BaseModel):
    error: ErrorInfo


class Progress(BaseModel):
    frames_done: Optional[int]
    frames_total: Optional[int]
    elapsed_s: Optional[float]
    estimate_s: Optional[float]


class JobView(BaseModel):
    id: str
    kind: str
    state: Literal["queued", "running", "done", "failed", "cancelled"]
    progress: Progress
    error: Optional[ErrorInfo]
    created: float
    attempts: int
    files_removed: bool


class Submitted(BaseModel):
    id: str
    state: Literal["queued"]


class JobList(BaseModel):
    jobs: list[JobView]


class Health(BaseModel):
    status: Literal["ok"]
    version: str
    workers: dict[str, int]
    jobs: dict[str, int]
    cluster: Optional[str] = None


def _errors(*codes: int) -> dict:
    return {c: {"model": ErrorBody} for c in codes}


def job_body_schema(limits) -> dict:
    """The request body of ``POST /jobs`` as JSON Schema, from the same declarations that
    validate it (the knobs' ranges, the operator's limits); :func:`flamecli.runs.jobs.validate_job`
    is the full check (and names the field when it fails)."""
    from ..runs.jobs import KINDS, OPTION_KEYS
    from ..config.scene import KNOB_PARAMS

    number = {"type": "number"}
    option_types = {
        "duration": {"type": "number", "exclusiveMinimum": 0, "maximum": limits.max_duration},
        "fps": {"type": "number", "exclusiveMinimum": 0},
        "size": {"anyOf": [{"type": "string", "examples": ["256x384", "auto"]},
                           {"type": "array", "items": {"type": "integer"}, "minItems": 2, "maxItems": 2}]},
        "renderer": {"type": "string", "examples": ["raymarch", "gl", "auto"]},
        "ramp": {"type": "string", "examples": ["blackbody", "thesis"]},
        "camera": {"anyOf": [{"type": "string", "examples": ["elevation=15,azimuth=30"]},
                             {"type": "object", "additionalProperties": {"anyOf": [number, {"type": "string"}]}}]},
        "preview": {"type": "string", "enum": ["gif", "apng"]},
        "flipbook": {"type": "string", "examples": ["6x5"]},
        "preroll": {"type": "number", "minimum": 0, "maximum": limits.max_duration},
        "steps": {"type": "integer", "minimum": 0},
        "every": {"type": "integer", "minimum": 1},
        "window": {"type": "string", "examples": ["auto", "thesis", "0.2:0.4"]},
        "seeds": {"type": "integer", "minimum": 1, "maximum": limits.max_seeds},
        "format": {"anyOf": [{"type": "string", "examples": ["png", "exr", "png,exr"]},
                             {"type": "array", "items": {"type": "string", "enum": ["png", "exr"]}}]},
        "export": {"anyOf": [{"type": "string", "examples": ["vdb", "ply", "vdb,ply"]},
                             {"type": "array", "items": {"type": "string", "enum": ["vdb", "ply"]}}]},
        "motion_vectors": {"type": "boolean", "description": "with a flipbook: its motion-vector sheet"},
    }
    all_options = [k for kind in KINDS for k in OPTION_KEYS[kind]]
    return {
        "type": "object",
        "required": ["kind"],
        "additionalProperties": False,
        "properties": {
            "kind": {"type": "string", "enum": list(KINDS)},
            "preset": {"anyOf": [{"type": "string", "examples": ["default"]}, {"type": "object"}],
                       "description": "a built-in preset name (GET /presets) or an inline preset object"},
            "knobs": {"type": "object", "additionalProperties": False,
                      "properties": {p.name: {"type": "number", "minimum": p.low, "maximum": p.high,
                                              "description": p.description} for p in KNOB_PARAMS}},
            "set": {"type": "object", "description": "any declared parameter (GET /params)",
                    "additionalProperties": {"anyOf": [number, {"type": "string"}, {"type": "boolean"}]}},
            "seed": {"type": "integer", "minimum": 0, "maximum": 2 ** 32 - 1},
            "control": {"type": "boolean"},
            "threads": {"type": "integer", "minimum": 1, "maximum": 1024},
            "options": {"type": "object", "additionalProperties": False,
                        "properties": {k: option_types[k] for k in dict.fromkeys(all_options)}},
        },
        "example": {"kind": "render", "preset": "default", "knobs": {"height": 0.6}, "seed": 1,
                    "options": {"duration": 1, "fps": 30, "size": "256x384", "renderer": "raymarch"}},
    }


# --------------------------------------------------------------------------- workers
class WorkerPool:
    """The worker processes of this server, restarted when one dies.  With ``cluster``
    ``local[:N]`` also the process that holds that LocalCluster (:mod:`.remote`), started
    first; the workers send their jobs to its scheduler."""

    def __init__(self, data: Path, config: ServeConfig, start_when=None):
        self.data, self.config = data, config
        self.procs: list[subprocess.Popen | None] = [None] * config.workers
        self.cluster_proc: subprocess.Popen | None = None
        self.address: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._tag = f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(3)}"
        #: a callable that is true once the server answers: the workers (whose imports take
        #: a few CPU seconds) start after that, so that they do not slow the server's start
        self.start_when = start_when
        if config.cluster:
            from ..runs.distributed import parse_cluster

            kind, where = parse_cluster(config.cluster)
            if kind == "local":
                self._local_n = where
                self._local_port = _free_port()
                self.address = f"tcp://127.0.0.1:{self._local_port}"
            else:
                self.address = where

    def _spawn(self, i: int) -> subprocess.Popen:
        c = self.config
        argv = [sys.executable, "-m", "flamecli.serve.worker", "--data", str(self.data),
                "--owner", f"{self._tag}:w{i}", "--lease", repr(c.lease_seconds), "--wall", repr(c.wall_seconds),
                "--parent", str(os.getpid()), "--poll", repr(c.poll_seconds)]
        if c.threads_per_job is not None:
            argv += ["--threads", str(c.threads_per_job)]
        if c.job_nice:
            argv += ["--nice", str(c.job_nice)]
        if self.address is not None:
            argv += ["--cluster", self.address]
        return subprocess.Popen(argv, stdin=subprocess.DEVNULL)

    def _spawn_cluster(self) -> subprocess.Popen:
        argv = [sys.executable, "-m", "flamecli.serve.remote", "--port", str(self._local_port),
                "--parent", str(os.getpid())]
        if self._local_n:
            argv += ["--local", str(self._local_n)]
        return subprocess.Popen(argv, stdin=subprocess.DEVNULL)

    @property
    def local_cluster(self) -> bool:
        return self.config.cluster is not None and self.address is not None and hasattr(self, "_local_port")

    def start(self) -> None:
        if not self.procs:
            return
        self._thread = threading.Thread(target=self._watch, name="flame-serve-workers", daemon=True)
        self._thread.start()

    def _start_all(self) -> None:
        if self.local_cluster:
            self.cluster_proc = self._spawn_cluster()
        for i in range(len(self.procs)):
            self.procs[i] = self._spawn(i)

    def _watch(self) -> None:
        if self.start_when is not None:
            deadline = time.monotonic() + 10.0
            while not self.start_when() and time.monotonic() < deadline and not self._stop.wait(0.02):
                pass
        if self._stop.is_set():
            return
        self._start_all()
        while not self._stop.wait(1.0):
            if self.cluster_proc is not None and self.cluster_proc.poll() is not None and not self._stop.is_set():
                print(f"flame serve: the LocalCluster exited with {self.cluster_proc.returncode}; starting another",
                      file=sys.stderr)
                self.cluster_proc = self._spawn_cluster()
            for i, proc in enumerate(self.procs):
                if proc is not None and proc.poll() is not None and not self._stop.is_set():
                    print(f"flame serve: worker {i} exited with {proc.returncode}; starting another", file=sys.stderr)
                    self.procs[i] = self._spawn(i)

    def alive(self) -> int:
        return sum(1 for p in self.procs if p is not None and p.poll() is None)

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM every worker (each gives its running job back to the queue), then wait;
        then the LocalCluster, if this server started one."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        for proc in self.procs:
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for proc in self.procs + [self.cluster_proc]:
            if proc is None:
                continue
            if proc is self.cluster_proc and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                deadline = time.monotonic() + timeout
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------- the app
class _Service:
    def __init__(self, data: Path, config: ServeConfig, start_when=None):
        self.data = data
        self.config = config
        self._limits = config.limits
        self._local = threading.local()
        self.pool = WorkerPool(data, config, start_when)

    @property
    def limits(self):
        if self._limits is None:
            from ..runs.jobs import Limits

            self._limits = Limits()
        return self._limits

    @property
    def store(self) -> db.JobStore:
        store = getattr(self._local, "store", None)
        if store is None:
            store = self._local.store = db.JobStore(self.data / "jobs.sqlite")
        return store

    def row(self, job_id: str) -> dict:
        row = self.store.get(job_id) if db.is_id(job_id) else None
        if row is None:
            raise HTTPException(404, f"no job {job_id!r}")
        return row

    def view(self, row: dict) -> dict:
        state = row["state"]
        total = row["frames"]
        done = None
        if row["kind"] == "render":
            if state == "done":
                done = total
            elif state == "running":
                folder = job_dir(self.data, row["id"])
                try:
                    done = sum(1 for name in os.listdir(folder) if _FRAME.match(name))
                except OSError:
                    done = 0
                done = min(done, total) if total is not None else done
        elapsed = None
        if row["started"] is not None and state != "queued":
            end = row["finished"] if row["finished"] is not None else time.time()
            elapsed = max(0.0, end - row["started"])
        estimate = None
        if state == "running" and done and total and elapsed is not None:
            estimate = elapsed / done * (total - done)
        elif state == "done":
            estimate = 0.0
        return {"id": row["id"], "kind": row["kind"], "state": state,
                "progress": {"frames_done": done, "frames_total": total, "elapsed_s": elapsed, "estimate_s": estimate},
                "error": row["error"], "created": row["created"], "attempts": row["attempts"],
                "files_removed": row["files_removed"]}

    def manifest(self, row: dict) -> dict:
        """The manifest of a finished render; anything else is a 404."""
        if row["kind"] != "render":
            raise HTTPException(404, f"job {row['id']} is a {row['kind']} job: it has a result, no manifest")
        if row["state"] != "done" or row["files_removed"]:
            raise HTTPException(404, f"job {row['id']} is {row['state']}: its files appear when it is done")
        try:
            return json.loads((job_dir(self.data, row["id"]) / "manifest.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            raise HTTPException(404, f"job {row['id']}: no manifest") from None

    def listed_files(self, manifest: dict) -> list[str]:
        """Every file name the manifest lists: frames and their exports (EXR, VDB, PLY), the
        preview, the flipbook and its motion-vector sheet."""
        frames = [f for f in manifest.get("frames") or [] if isinstance(f, dict)]
        names = [f.get("file") for f in frames]
        names += [g.get("file") for f in frames for g in (f.get("files") or []) if isinstance(g, dict)]
        names.append(manifest.get("preview"))
        book = manifest.get("flipbook")
        if isinstance(book, dict):
            names += [book.get("image"), book.get("sidecar")]
        motion = (manifest.get("exports") or {}).get("motion") if isinstance(manifest.get("exports"), dict) else None
        if isinstance(motion, dict):
            names.append(motion.get("image"))
        return list(dict.fromkeys(n for n in names if isinstance(n, str) and _SAFE_NAME.match(n)))

    def file_path(self, row: dict, name: str) -> Path:
        manifest = self.manifest(row)
        if name not in self.listed_files(manifest):
            raise HTTPException(404, f"job {row['id']} has no file {name!r} (see its manifest)")
        folder = job_dir(self.data, row["id"]).resolve()
        path = (folder / name).resolve()
        if path.parent != folder or path.is_symlink() or not path.is_file():
            raise HTTPException(404, f"job {row['id']} has no file {name!r}")
        return path


class BearerAuth:
    """ASGI middleware: with a token, every request but the page's own static files needs
    ``Authorization: Bearer <token>`` (compared with :func:`secrets.compare_digest`)."""

    OPEN = {"/", "/index.html"} | {f"/static/{n}" for n in PAGE_FILES}

    def __init__(self, app, token: str | None):
        self.app = app
        self.expected = None if token is None else b"Bearer " + token.encode("utf-8")

    async def __call__(self, scope, receive, send):
        if self.expected is None or scope["type"] != "http" or scope["path"] in self.OPEN:
            return await self.app(scope, receive, send)
        given = b""
        for key, value in scope.get("headers") or ():
            if key == b"authorization":
                given = value
                break
        if secrets.compare_digest(given, self.expected):
            return await self.app(scope, receive, send)
        body = json.dumps({"error": {"kind": "unauthorized",
                                     "message": "this server needs 'Authorization: Bearer <token>'"}}).encode()
        await send({"type": "http.response.start", "status": 401,
                    "headers": [(b"content-type", b"application/json"), (b"www-authenticate", b"Bearer"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


def create_app(data_dir: str | os.PathLike, config: ServeConfig | None = None, *, start_workers_when=None,
               **overrides) -> FastAPI:
    """The service over ``data_dir`` (created if missing).  ``config`` or keyword overrides
    of :class:`ServeConfig` (``workers=0``: jobs only queue, for tests of the API).
    ``start_workers_when``: a callable, true once the server answers (``flame serve`` passes
    uvicorn's ``started``); the workers start then (at most 10 s later), else at once."""
    from dataclasses import replace

    config = replace(config or ServeConfig(), **overrides)
    data = Path(data_dir).resolve()
    for sub in ("jobs", "runs", "tmp"):
        (data / sub).mkdir(parents=True, exist_ok=True)
    db.JobStore(data / "jobs.sqlite").close()  # the schema, before any worker starts
    svc = _Service(data, config, start_workers_when)

    @asynccontextmanager
    async def lifespan(app):
        svc.pool.start()
        # warm the validators once the server answers (the imports would hold the GIL
        # while it starts)
        warm = threading.Timer(1.0, _warm)
        warm.daemon = True
        warm.start()
        try:
            yield
        finally:
            await run_in_threadpool(svc.pool.stop)

    app = FastAPI(title="flame serve", version=__version__, lifespan=lifespan, docs_url=None, redoc_url=None,
                  redirect_slashes=False,
                  description="Render jobs over HTTP: submit, poll, fetch frames, cancel (docs/serve.md).")
    app.state.service = svc
    app.add_middleware(BearerAuth, token=config.token)

    @app.exception_handler(HTTPException)
    async def _http_error(request: Request, exc: HTTPException):
        kinds = {401: "unauthorized", 404: "not_found", 405: "method_not_allowed", 409: "conflict",
                 413: "too_large", 422: "bad_input", 429: "queue_full"}
        detail = exc.detail if isinstance(exc.detail, dict) else {"message": str(exc.detail)}
        return JSONResponse({"error": {"kind": kinds.get(exc.status_code, "error"), **detail}},
                            status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _bad_request(request: Request, exc: RequestValidationError):
        first = (exc.errors() or [{}])[0]
        where = ".".join(str(p) for p in first.get("loc", ()) if p not in ("query", "path", "body"))
        return JSONResponse({"error": {"kind": "bad_input", "field": where or None,
                                       "message": f"{where}: {first.get('msg', 'invalid')}"}}, status_code=422)

    # ------------------------------------------------------------ jobs
    @app.post("/jobs", status_code=201, response_model=Submitted, responses=_errors(413, 422, 429),
              openapi_extra={"requestBody": {"required": True, "content": {"application/json": {"schema": {}}}}})
    async def submit(request: Request):
        """Queue a job: ``kind`` (render, simulate, measure), ``preset``, ``knobs``, ``set``,
        ``seed``, ``control`` and the kind's ``options`` with the CLI's names."""
        limit = config.max_body_bytes
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > limit):
            raise HTTPException(413, {"field": "body", "message": f"the body is over the limit of {limit} bytes"})
        body = bytearray()
        async for chunk in request.stream():
            body += chunk
            if len(body) > limit:
                raise HTTPException(413, {"field": "body", "message": f"the body is over the limit of {limit} bytes"})
        try:
            data = json.loads(bytes(body))
        except ValueError as exc:
            raise HTTPException(422, {"field": "body", "message": f"not JSON: {exc}"}) from None
        return await run_in_threadpool(_submit, data)

    def _submit(data: Any) -> dict:
        from ..runs.jobs import JobError, validate_job

        try:
            job = validate_job(data, svc.limits)
        except JobError as exc:
            raise HTTPException(422, {"field": exc.field, "message": exc.message}) from None
        except Exception as exc:  # a validator bug must still be a clear answer, never a 500
            raise HTTPException(422, {"field": None, "message": f"could not validate the job: {exc}"}) from None
        job_id = db.new_id()
        if not svc.store.add(job_id, job.kind, job.spec(), job.frames, config.max_queued):
            raise HTTPException(429, {"message": f"the queue is full ({config.max_queued} jobs queued); "
                                                 f"try again later"})
        return {"id": job_id, "state": "queued"}

    @app.get("/jobs", response_model=JobList, responses=_errors(422))
    def list_jobs(limit: int = Query(100, ge=1, le=1000),
                  state: Optional[Literal["queued", "running", "done", "failed", "cancelled"]] = None):
        """The newest jobs first."""
        return {"jobs": [svc.view(r) for r in svc.store.list(limit, state)]}

    @app.get("/jobs/{job_id}", response_model=JobView, responses=_errors(404))
    def get_job(job_id: str):
        """State, progress (frames done of total, elapsed, estimate) and the error of a failed job."""
        return svc.view(svc.row(job_id))

    @app.delete("/jobs/{job_id}", response_model=JobView, responses=_errors(404, 422))
    def cancel_job(job_id: str, remove_files: bool = False):
        """Cancel a queued or running job (a running one stops within a frame's work);
        ``remove_files=true`` also removes its files (of a finished job too)."""
        row = svc.row(job_id)
        before = svc.store.cancel(job_id, remove_files)
        if remove_files and before not in ("running",):
            remove_job_files(svc.data, job_id)  # no process writes there
            svc.store.mark_files_removed(job_id)
        return svc.view(svc.store.get(job_id) or row)

    @app.get("/jobs/{job_id}/manifest", responses=_errors(404))
    def get_manifest(job_id: str) -> dict[str, Any]:
        """The render's manifest.json, once the job is done."""
        return svc.manifest(svc.row(job_id))

    @app.get("/jobs/{job_id}/result", responses=_errors(404))
    def get_result(job_id: str) -> dict[str, Any]:
        """What the command printed (its one JSON object: a simulate or measure report, a
        render's manifest), once the job is done."""
        row = svc.row(job_id)
        if row["state"] != "done" or row["files_removed"]:
            raise HTTPException(404, f"job {job_id} is {row['state']}: its result appears when it is done")
        try:
            return json.loads((run_dir(svc.data, job_id) / "result.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            raise HTTPException(404, f"job {job_id}: no result") from None

    binary = {"content": {t: {} for t in sorted(set(_CONTENT_TYPES.values()))}, "description": "the file"}

    @app.get("/jobs/{job_id}/files/{name}", response_class=Response, responses={200: binary, **_errors(404)})
    def get_file(job_id: str, name: str):
        """A file the job's manifest lists (``frames[].file``, the preview, the flipbook); any
        other name is a 404."""
        path = svc.file_path(svc.row(job_id), name)
        return FileResponse(path, media_type=_CONTENT_TYPES.get(path.suffix, "application/octet-stream"))

    @app.get("/jobs/{job_id}/preview", response_class=Response, responses={200: binary, **_errors(404)})
    def get_preview(job_id: str):
        """The animated preview (a job with ``options.preview``)."""
        row = svc.row(job_id)
        name = svc.manifest(row).get("preview")
        if not name:
            raise HTTPException(404, f"job {job_id} has no preview (submit it with options.preview gif or apng)")
        path = svc.file_path(row, name)
        return FileResponse(path, media_type=_CONTENT_TYPES.get(path.suffix, "application/octet-stream"))

    @app.get("/jobs/{job_id}/zip", response_class=Response,
             responses={200: {"content": {"application/zip": {}}, "description": "the files"}, **_errors(404)})
    def get_zip(job_id: str):
        """Every file the manifest lists, and the manifest, as one zip (stored: PNGs are compressed)."""
        row = svc.row(job_id)
        manifest = svc.manifest(row)
        paths = [svc.file_path(row, n) for n in svc.listed_files(manifest)]
        fd, tmp = tempfile.mkstemp(prefix="zip.", suffix=".part", dir=svc.data / "tmp")
        os.close(fd)
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as z:
            for path in paths:
                z.write(path, f"{job_id}/{path.name}")
            z.writestr(f"{job_id}/manifest.json", json.dumps(manifest, indent=2))
        return FileResponse(tmp, media_type="application/zip", filename=f"flame-{job_id}.zip",
                            background=BackgroundTask(os.unlink, tmp))

    # ------------------------------------------------------------ what the CLI lists
    @app.get("/presets")
    def presets() -> dict[str, Any]:
        """What `flame presets --json` shows."""
        from ..config.presets import list_presets

        return {"presets": list_presets()}

    @app.get("/params")
    def params() -> dict[str, Any]:
        """What `flame params --json` shows."""
        from ..io import clean_json
        from ..plugins import registry
        from ..config.scene import KNOB_SPACE, full_space

        space = full_space(registry())
        return clean_json({"params": [p.as_dict() for p in KNOB_SPACE] + [p.as_dict() for p in space]})

    @app.get("/plugins")
    def plugins() -> dict[str, Any]:
        """What `flame plugins --json` shows."""
        from ..io import clean_json
        from ..plugins import KINDS, registry

        out: dict[str, list] = {kind: [] for kind in KINDS}
        for e in registry().all():
            out[e.kind].append({
                "name": e.name, "origin": e.origin, "version": e.version, "ok": e.ok, "error": e.error,
                "params": [dict(p.as_dict(), name=f"{e.name}.{p.name}") for p in getattr(e.cls, "params", ())],
                "description": (e.cls.__doc__ or "").strip().splitlines()[0] if e.ok and e.cls.__doc__ else "",
            })
        return clean_json({"plugins": out})

    @app.get("/health", response_model=Health)
    def health():
        """Answers while every worker is busy: the jobs by state and the live workers."""
        return {"status": "ok", "version": __version__,
                "workers": {"configured": config.workers, "alive": svc.pool.alive()}, "jobs": svc.store.counts(),
                "cluster": svc.pool.address}

    # ------------------------------------------------------------ the page
    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def page():
        return HTMLResponse((PAGE_DIR / "index.html").read_text(encoding="utf-8"))

    @app.get("/static/{name}", include_in_schema=False)
    def static(name: str):
        if name not in PAGE_FILES:
            raise HTTPException(404, f"no page file {name!r}")
        return Response((PAGE_DIR / name).read_bytes(), media_type=PAGE_FILES[name])

    def openapi() -> dict:
        # the job schema is filled in on the first request for it (its imports are not
        # needed to start answering)
        if app.openapi_schema is None:
            from fastapi.openapi.utils import get_openapi

            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            body = schema["paths"]["/jobs"]["post"]["requestBody"]["content"]["application/json"]
            body["schema"] = job_body_schema(svc.limits)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi
    return app


def _warm() -> None:
    """Import the validators and load the plugin registry once, so the first POST is quick."""
    try:
        from ..runs.jobs import validate_job

        validate_job({"kind": "render"})
    except Exception:
        pass
