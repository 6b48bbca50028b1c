"""The HTTP API and the page: ``create_app(data_dir, ...)`` -> a FastAPI application.

Requests are answered from the job store and the jobs' folders (:mod:`.service`); nothing
heavy runs in this process (jobs run in worker processes, :mod:`.worker`, which the app
starts and watches while it is up: :mod:`.pool`); the answers' types are :mod:`.schema`.
Every error is ``{"error": {"kind", "message", ...}}`` with the field named for a bad job
(422), a body over the limit (413), a full queue (429), a missing token (401) and anything
not found (404, also for every file name a job's manifest does not list).
"""
from __future__ import annotations

import json
import os
import secrets
import tempfile
import threading
import zipfile
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any, Literal, Optional

from fastapi import FastAPI, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from starlette.background import BackgroundTask
from starlette.exceptions import HTTPException

from .. import __version__
from . import db
from .jobfiles import remove_job_files, run_dir
from .pool import ServeConfig
from .schema import Health, JobList, JobView, Submitted, error_responses, job_body_schema
from .service import Service

PAGE_DIR = Path(__file__).with_name("page")
PAGE_FILES = {"page.js": "text/javascript; charset=utf-8", "page.css": "text/css; charset=utf-8"}
_CONTENT_TYPES = {".png": "image/png", ".gif": "image/gif", ".apng": "image/apng", ".json": "application/json"}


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
    svc = Service(data, config, start_workers_when)

    @asynccontextmanager
    async def lifespan(app):
        svc.pool.start()
        # warm the validators once the server answers (the imports would hold the GIL
        # while it starts), so that the first POST is quick
        warm = threading.Timer(1.0, _warm_validators)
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
    @app.post("/jobs", status_code=201, response_model=Submitted,
              responses=error_responses(413, 422, 429),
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

    @app.get("/jobs", response_model=JobList, responses=error_responses(422))
    def list_jobs(limit: int = Query(100, ge=1, le=1000),
                  state: Optional[Literal["queued", "running", "done", "failed", "cancelled"]] = None):
        """The newest jobs first."""
        return {"jobs": [svc.view(r) for r in svc.store.list(limit, state)]}

    @app.get("/jobs/{job_id}", response_model=JobView, responses=error_responses(404))
    def get_job(job_id: str):
        """State, progress (frames done of total, elapsed, estimate) and the error of a failed job."""
        return svc.view(svc.row(job_id))

    @app.delete("/jobs/{job_id}", response_model=JobView, responses=error_responses(404, 422))
    def cancel_job(job_id: str, remove_files: bool = False):
        """Cancel a queued or running job (a running one stops within a frame's work);
        ``remove_files=true`` also removes its files (of a finished job too)."""
        row = svc.row(job_id)
        before = svc.store.cancel(job_id, remove_files)
        if remove_files and before not in ("running",):
            remove_job_files(svc.data, job_id)  # no process writes there
            svc.store.mark_files_removed(job_id)
        return svc.view(svc.store.get(job_id) or row)

    @app.get("/jobs/{job_id}/manifest", responses=error_responses(404))
    def get_manifest(job_id: str) -> dict[str, Any]:
        """The render's manifest.json, once the job is done."""
        return svc.manifest(svc.row(job_id))

    @app.get("/jobs/{job_id}/result", responses=error_responses(404))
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

    @app.get("/jobs/{job_id}/files/{name}", response_class=Response,
             responses={200: binary, **error_responses(404)})
    def get_file(job_id: str, name: str):
        """A file the job's manifest lists (``frames[].file``, the preview, the flipbook); any
        other name is a 404."""
        path = svc.file_path(svc.row(job_id), name)
        return FileResponse(path, media_type=_CONTENT_TYPES.get(path.suffix, "application/octet-stream"))

    @app.get("/jobs/{job_id}/preview", response_class=Response,
             responses={200: binary, **error_responses(404)})
    def get_preview(job_id: str):
        """The animated preview (a job with ``options.preview``)."""
        row = svc.row(job_id)
        name = svc.manifest(row).get("preview")
        if not name:
            raise HTTPException(404, f"job {job_id} has no preview (submit it with options.preview gif or apng)")
        path = svc.file_path(row, name)
        return FileResponse(path, media_type=_CONTENT_TYPES.get(path.suffix, "application/octet-stream"))

    @app.get("/jobs/{job_id}/zip", response_class=Response,
             responses={200: {"content": {"application/zip": {}}, "description": "the files"},
                        **error_responses(404)})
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


def _warm_validators() -> None:
    from ..runs.jobs import warm_validators

    warm_validators()
