"""``flame batch FILE``: a file of render (or simulate, measure) jobs, each the same fields as
a service job (:mod:`flamecli.runs.jobs`), run locally or on a Dask cluster (``--cluster``), each
into its own folder, with a summary at the end.

The file is TOML (``[[job]]`` tables) or JSON (a list of jobs, or ``{"jobs": [...]}``); a
job may also have a ``name``, its folder's name under ``--out`` (default ``job-001`` ...)::

    [[job]]
    name = "tall"
    kind = "render"
    knobs = { height = 0.8 }
    options = { duration = 2, size = "256x384" }

Every job is validated before any runs (a bad one is exit code 2, naming the job and the
field).  Each runs as its own ``flame`` process (:func:`flamecli.runs.jobs.job_argv`) on a worker
or a local process: a render writes its frames and manifest.json into ``OUT/NAME``;
simulate and measure write their JSON result to ``OUT/NAME/result.json``.  A job that
fails is reported on stderr and in the summary, and the others go on; exit code 1 when any
failed.  On a real cluster ``--out`` must be on storage every worker sees, as must any
file a job names (paths are read where the job runs; relative ones are taken from the
batch file's folder).
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Mapping

import click

from .options import declared_option
from .exits import EXIT_FAILED, handle_errors, print_json, warn
from ..io import Progress, atomic_path
from ..runs.distributed import cluster_option, for_command
from ..config.params import BadInput

#: The batch file is the user's own: limits far above a service's defaults.
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
STDERR_TAIL = 20  # lines of a failed job's stderr kept in the summary


def batch_limits():
    from ..runs.jobs import Limits

    return Limits(max_side=8192, max_frames=100_000, max_duration=3600.0, max_particles=10_000_000,
                  max_seeds=1000)


# --------------------------------------------------------------------------- the file
def read_batch(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The jobs of a batch file as data (TOML or JSON, by the file's content)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise BadInput(f"{path}: cannot read the batch file: {exc.strerror or exc}") from None
    import tomllib

    as_json = path.suffix.lower() == ".json" or (path.suffix.lower() != ".toml" and text.lstrip()[:1] == "{")
    if path.suffix.lower() not in (".json", ".toml") and text.lstrip()[:1] == "[":
        as_json = not text.lstrip().startswith("[[")  # [[job]] is TOML, [{...}] JSON
    try:
        data = json.loads(text) if as_json else tomllib.loads(text)
    except json.JSONDecodeError as exc:
        raise BadInput(f"{path}: not valid JSON: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"{path}: not valid TOML: {exc}") from None
    if isinstance(data, Mapping):
        unknown = sorted(set(data) - {"job", "jobs"})
        if unknown:
            raise BadInput(f"{path}: unknown top-level key(s) {unknown}; expected [[job]] tables or a 'jobs' list")
        data = data.get("job", data.get("jobs"))
    if not isinstance(data, list) or not data:
        raise BadInput(f"{path}: expected a non-empty list of jobs ([[job]] tables, or a JSON list)")
    return data


def _absolute(spec: dict[str, Any], base: Path) -> dict[str, Any]:
    """Relative file names in a job (preset file, calibration, ramp) taken from ``base``."""
    from ..config.presets import builtin, normalise

    def fix(value):
        if isinstance(value, str) and not os.path.isabs(value) and (base / value).exists():
            return str((base / value).resolve())
        return value

    spec = dict(spec)
    if isinstance(spec.get("preset"), str) and normalise(spec["preset"]) not in builtin():
        spec["preset"] = fix(spec["preset"])
    if isinstance(spec.get("set"), Mapping) and "calibrated.file" in spec["set"]:
        spec["set"] = {**spec["set"], "calibrated.file": fix(spec["set"]["calibrated.file"])}
    if isinstance(spec.get("options"), Mapping) and isinstance(spec["options"].get("ramp"), str):
        spec["options"] = {**spec["options"], "ramp": fix(spec["options"]["ramp"])}
    return spec


def load_batch(path: str | os.PathLike) -> list[tuple[str, Any]]:
    """``[(name, Job), ...]``: every job validated (paths allowed: the file is the user's)."""
    from ..runs.jobs import validate_job

    base = Path(path).resolve().parent
    out, seen = [], set()
    for i, entry in enumerate(read_batch(path), start=1):
        where = f"{path}: job {i}"
        if not isinstance(entry, Mapping):
            raise BadInput(f"{where}: expected a table of job fields, got {type(entry).__name__}")
        spec = dict(entry)
        name = spec.pop("name", f"job-{i:03d}")
        if not isinstance(name, str) or not NAME.match(name):
            raise BadInput(f"{where}: name {name!r}: letters, digits, '.', '_' and '-' only (a folder name)")
        if name in seen:
            raise BadInput(f"{where}: name {name!r} is used twice")
        seen.add(name)
        try:
            job = validate_job(_absolute(spec, base), batch_limits(), allow_paths=True)
        except BadInput as exc:
            raise BadInput(f"{where} ({name}): {exc}") from None
        out.append((name, job))
    return out


# --------------------------------------------------------------------------- one job
def run_job(args) -> dict[str, Any]:
    """Run one job as a ``flame`` process into ``folder`` (on a worker or a local process)
    and return its small JSON-able report; never raises for a failed job."""
    from ..runs.jobs import job_argv

    name, job, folder, cwd, threads, overwrite = args
    start = time.perf_counter()
    report: dict[str, Any] = {"name": name, "kind": job.kind, "folder": folder, "ok": False,
                              "exit_code": None, "error": None, "result": None}
    try:
        argv = job_argv(job, folder, preset_file=f"{folder}.preset.toml")
        if overwrite and job.kind == "render":
            argv.append("--overwrite")
        env = dict(os.environ)
        if threads:
            env["NUMBA_NUM_THREADS"] = str(threads)
        proc = subprocess.run(argv, capture_output=True, text=True, env=env,
                              cwd=cwd if cwd and os.path.isdir(cwd) else None)
    except Exception as exc:  # could not even start it (a folder we cannot write, ...)
        report.update(error=f"{type(exc).__name__}: {exc}", seconds=time.perf_counter() - start)
        return report
    report["exit_code"] = proc.returncode
    report["seconds"] = time.perf_counter() - start
    try:
        result = json.loads(proc.stdout)
    except json.JSONDecodeError:
        result = None
    if proc.returncode == 0 and isinstance(result, dict):
        if job.kind != "render":  # a render's folder has its manifest.json already
            os.makedirs(folder, exist_ok=True)
            with atomic_path(Path(folder) / "result.json") as tmp:
                tmp.write_text(json.dumps(result, indent=1, allow_nan=False), encoding="utf-8")
        report.update(ok=True, result=_summary(job.kind, result, folder))
        return report
    message = result.get("error", {}).get("message") if isinstance(result, dict) else None
    tail = proc.stderr.strip().splitlines()[-STDERR_TAIL:]
    report["error"] = message or (tail[-1] if tail else f"exit code {proc.returncode}")
    report["stderr"] = tail
    return report


def _summary(kind: str, result: Mapping[str, Any], folder: str) -> dict[str, Any]:
    """What the batch keeps of a job's result (the whole is in its folder)."""
    if kind == "render":
        frames = result.get("frames")
        return {"frames": len(frames) if isinstance(frames, list) else frames,
                "manifest": os.path.join(folder, "manifest.json")}
    if kind == "measure":
        return {"size": result.get("size"), "turbulence_metric": result.get("turbulence_metric"),
                "file": os.path.join(folder, "result.json")}
    return {"steps": result.get("steps"), "particles": result.get("particles"),
            "file": os.path.join(folder, "result.json")}


# --------------------------------------------------------------------------- many
def run_batch(jobs: list[tuple[str, Any]], out_dir: str | os.PathLike, executor, *, overwrite: bool = False,
              on_done=None) -> dict[str, Any]:
    """Run ``jobs`` on ``executor`` (:mod:`flamecli.runs.distributed`), each into
    ``out_dir/NAME``; ``{"jobs": [...], "summary": {...}}`` in the file's order."""
    from ..runs.dask_worker import cores

    out = Path(out_dir).resolve()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"--out {str(out_dir)!r}: cannot create the folder: {exc.strerror or exc}") from None
    # local processes share this machine's cores; a Dask worker's own share is in its environment
    threads = max(1, cores() // executor.workers) if not executor.remote and executor.workers > 1 else None
    specs = [(name, job, str(out / name), os.getcwd(), threads, overwrite) for name, job in jobs]
    start = time.perf_counter()
    reports: list[dict[str, Any] | None] = [None] * len(specs)
    for i, report in executor.as_completed(run_job, specs):
        reports[i] = report
        if on_done:
            on_done(report)
    ok = sum(r["ok"] for r in reports)
    return {"jobs": reports, "summary": {"jobs": len(reports), "ok": ok, "failed": len(reports) - ok,
                                         "out": str(out), "wall_seconds": time.perf_counter() - start,
                                         "where": executor.describe()}}


def format_batch(result: Mapping[str, Any]) -> str:
    rows = result["jobs"]
    width = max([len("job")] + [len(r["name"]) for r in rows])
    lines = [f"{'job':<{width}}  {'kind':<8}  {'status':<12}  {'seconds':>8}  folder / error"]
    for r in rows:
        status = "ok" if r["ok"] else f"FAILED ({r['exit_code']})"
        secs = f"{r['seconds']:8.1f}" if r.get("seconds") is not None else f"{'-':>8}"
        lines.append(f"{r['name']:<{width}}  {r['kind']:<8}  {status:<12}  {secs}  "
                     f"{r['folder'] if r['ok'] else r['error']}")
    s = result["summary"]
    lines.append(f"{s['jobs']} jobs: {s['ok']} ok, {s['failed']} failed, in {s['wall_seconds']:.1f} s on "
                 f"{s['where']}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- the command
@click.command("batch")
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help="Folder for the jobs' folders (default: the file's name without its suffix, here).")
@declared_option("--workers", kind=int, default=1, low=1, high=1024, show_default=True,
                 help="Local processes running jobs at once (each job gets its share of the cores).")
@cluster_option
@click.option("--overwrite", is_flag=True, help="Let renders replace files in existing folders.")
@click.option("--json", "as_json", is_flag=True, help='Print one JSON object {"jobs": [...], "summary": {...}}.')
@click.option("--quiet", is_flag=True, help="No progress bar.")
@handle_errors
def batch(file: str, out_dir: str | None, workers: int, cluster: str | None, overwrite: bool, as_json: bool,
          quiet: bool) -> None:
    """Run a file of jobs (TOML [[job]] tables or a JSON list; each the fields of a service
    job: kind, preset, knobs, set, seed, control, threads, options, plus an optional name),
    each into its own folder under --out, with a summary at the end.

    \b
    Every job is validated first (exit code 2 names the job and field). A job that fails
    is reported and the others go on; exit code 1 when any failed. With --cluster the jobs
    go to a Dask cluster: --out must then be on storage every worker sees.
    """
    from ..runs.jobs import warm_render

    jobs = load_batch(file)
    out = out_dir if out_dir is not None else Path(file).stem
    renders = any(job.kind == "render" for _, job in jobs)
    # a cluster's workers warm the kernels these jobs use (their neighbour search and thermal
    # solver), not every solver there is
    pairs = [(job.plugins.get("neighbours", "grid"), job.plugins.get("thermal", "cg")) for _, job in jobs]
    ex = for_command(cluster, workers, warm=list(dict.fromkeys(pairs)), warm_calls=[warm_render] if renders else [],
                     quiet=quiet)
    progress = Progress(len(jobs), "batch", quiet)

    def done(report):
        progress.update()
        if not report["ok"]:
            warn(f"flame: batch: job {report['name']} failed (exit code {report['exit_code']}): {report['error']}")

    try:
        result = run_batch(jobs, out, ex, overwrite=overwrite, on_done=done)
    finally:
        progress.close()
        ex.close()
    if as_json:
        print_json(result)
    else:
        click.echo(format_batch(result))
    if result["summary"]["failed"]:
        warn(f"flame: failed: {result['summary']['failed']} of {len(jobs)} jobs")
        sys.exit(EXIT_FAILED)


def register(main_group: click.Group) -> None:
    """Attach ``batch`` to the ``flame`` group."""
    main_group.add_command(batch)
