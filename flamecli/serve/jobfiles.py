"""Where a job's files live under the service's data folder, and how they are written.

``DIR/jobs/<id>/`` is the render's own output folder (the CLI writes manifest.json last,
so a folder with a manifest holds a finished render); ``DIR/runs/<id>/`` holds the run's
inline preset, its stdout (one JSON object) and stderr, ``result.json`` (the stdout of a
finished run, renamed into place) and, for a job on a cluster, ``control.json``."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

#: How much of a job's stderr an error message keeps (characters).
STDERR_TAIL = 2000


def job_dir(data: Path, job_id: str) -> Path:
    return data / "jobs" / job_id


def run_dir(data: Path, job_id: str) -> Path:
    return data / "runs" / job_id


def remove_job_files(data: Path, job_id: str) -> None:
    for folder in (job_dir(data, job_id), run_dir(data, job_id)):
        shutil.rmtree(folder, ignore_errors=True)


def write_atomic(path: Path, data: bytes) -> None:
    """``data`` under ``path``, renamed into place: a reader sees the old file or the new one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.part")
    tmp.write_bytes(data)
    os.replace(tmp, path)
