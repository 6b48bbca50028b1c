"""What the API reads: the job store (one SQLite connection per thread), a job's view
(state, progress, error), a finished render's manifest and the files it lists; anything
else is a 404.  Requests are answered from the store and the jobs' folders only."""
from __future__ import annotations

import json
import os
import re
import threading
import time
from pathlib import Path

from starlette.exceptions import HTTPException

from . import db
from .jobfiles import job_dir
from .pool import ServeConfig, WorkerPool

_FRAME = re.compile(r"^frame_\d{5,}\.png$")
_SAFE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


class Service:
    """The server's state behind every route: its data folder, configuration, limits, job
    store and worker pool."""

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
