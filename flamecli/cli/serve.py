"""The ``flame serve`` command: options, the checks made before anything starts (exit 2),
and uvicorn.  Only click is imported here; FastAPI and uvicorn (the ``[serve]`` extra) are
imported when the command runs.  The service it starts (:mod:`flamecli.serve`) runs its
jobs in worker processes given the ``flame`` command (:mod:`.serve_worker`)."""
from __future__ import annotations

import ipaddress
import sys
from pathlib import Path

import click

from .options import declared_option
from .exits import handle_errors
from ..io import probe_folder
from ..config.params import BadInput
from ..runs.job_values import Limits  # its defaults are the options' (light: no numpy)

DEFAULT_PORT = 8750
#: The service's worker processes: given the ``flame`` command, they fork their jobs.
WORKER_MODULE = "flamecli.cli.serve_worker"
MIN_TOKEN_CHARS = 16


def is_loopback(host: str) -> bool:
    """127.0.0.0/8, ::1 and ``localhost``; anything else (0.0.0.0, a name, a LAN address) is not."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip().strip("[]")).is_loopback
    except ValueError:
        return False


def read_token(path: str | None) -> str | None:
    if path is None:
        return None
    try:
        token = Path(path).read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise BadInput(f"--token-file {path!r}: cannot read it ({exc.strerror or exc})") from None
    if len(token) < MIN_TOKEN_CHARS or any(c.isspace() for c in token):
        raise BadInput(f"--token-file {path!r}: the token must be one word of at least {MIN_TOKEN_CHARS} "
                       f"characters (e.g. `python -c 'import secrets; print(secrets.token_urlsafe(32))'`)")
    return token


def check_cluster(cluster: str | None) -> str | None:
    """``--cluster`` (else ``$FLAMECLI_CLUSTER``) checked before anything starts: a malformed
    address, Dask missing or a scheduler that does not answer is bad input (exit 2).  The
    check is a TCP connection (within ``FLAMECLI_CLUSTER_TIMEOUT`` seconds, default 10), so
    that the server does not import Dask itself; its workers connect as Dask clients."""
    import importlib.util
    import os
    import socket

    from ..runs.distributed import CONNECT_TIMEOUT, ENV_CLUSTER, parse_cluster

    if cluster is None:
        cluster = os.environ.get(ENV_CLUSTER) or None
    if not cluster:
        return None
    kind, where = parse_cluster(cluster)
    if importlib.util.find_spec("distributed") is None:
        raise BadInput(f"--cluster {cluster}: Dask is not installed; pip install 'flamecli[dask]'")
    if kind == "local":
        return cluster.strip()
    scheme, _, rest = where.partition("://")
    host, _, port_text = rest.rstrip("/").rpartition(":")
    try:
        timeout = float(os.environ.get("FLAMECLI_CLUSTER_TIMEOUT") or CONNECT_TIMEOUT)
    except ValueError:
        raise BadInput(f"FLAMECLI_CLUSTER_TIMEOUT={os.environ['FLAMECLI_CLUSTER_TIMEOUT']!r}: "
                       f"expected seconds") from None
    if scheme in ("tcp", "tls", "ws", "wss"):
        try:
            with socket.create_connection((host.strip("[]"), int(port_text)), timeout=timeout):
                pass
        except (OSError, ValueError) as exc:
            raise BadInput(f"--cluster {where}: cannot reach a Dask scheduler there "
                           f"({getattr(exc, 'strerror', None) or exc})") from None
    return where


def _positive(name: str, value, low=1):
    if value is not None and value < low:
        raise BadInput(f"{name} {value}: must be at least {low}")
    return value


@click.command("serve")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to bind. Anything outside loopback (127.0.0.0/8, ::1, localhost) needs --token-file.")
@click.option("--port", type=click.IntRange(0, 65535), default=DEFAULT_PORT, show_default=True, help="TCP port.")
@click.option("--data", "data_dir", default="flame-data", show_default=True, metavar="DIR",
              type=click.Path(file_okay=False), help="Job database (jobs.sqlite) and outputs (DIR/jobs/<id>/).")
@declared_option("--workers", default=2, low=0, high=256, kind=int, show_default=True, help="Worker processes running jobs.")
@click.option("--token-file", default=None, metavar="FILE", type=click.Path(dir_okay=False),
              help="File holding a bearer token; every request then needs 'Authorization: Bearer TOKEN'.")
@declared_option("--threads-per-job", default=None, low=1, high=1024, kind=int, metavar="N",
                 help="Threads of each job's process (default: the job's own, else all cores).")
@declared_option("--max-side", default=Limits.max_side, low=8, high=8192, kind=int, show_default=True,
                 help="Largest frame width or height (pixels).")
@declared_option("--max-frames", default=Limits.max_frames, low=1, high=1_000_000, kind=int, show_default=True,
                 help="Most frames of one render.")
@declared_option("--max-duration", default=Limits.max_duration, low=0.0, high=600.0, open_low=True, unit="s",
                 show_default=True,
                 help="Most simulated seconds of one job (render duration, pre-roll, simulate steps, measure window).")
@declared_option("--max-particles", default=Limits.max_particles, low=1, high=100_000_000, kind=int, show_default=True,
                 help="Most live particles (estimated: emission rate x lifetime, from volume and the parameters).")
@declared_option("--max-seeds", default=Limits.max_seeds, low=1, high=1000, kind=int, show_default=True,
                 help="Most seeds of a measure job.")
@declared_option("--max-wall", default=600.0, low=0.0, high=86400.0, open_low=True, unit="s", show_default=True,
                 help="Wall-clock seconds one job may run before it is stopped and failed.")
@declared_option("--max-queued", default=1000, low=1, high=1_000_000, kind=int, show_default=True,
                 help="Jobs waiting at once; more are refused (429).")
@declared_option("--max-body", default=64 * 1024, low=64, high=100_000_000, kind=int, show_default=True,
                 help="Largest request body (bytes; 413).")
@declared_option("--lease", default=10.0, low=0.0, high=3600.0, open_low=True, unit="s", show_default=True,
                 metavar="SECONDS",
                 help="A worker's claim on a job; a job whose worker died runs again once its lease ran out.")
@click.option("--job-nice", type=click.IntRange(0, 19), default=5, show_default=True, metavar="N",
              help="Niceness added to each job's process, so the API and the leases come first.")
@click.option("--cluster", default=None, metavar="ADDRESS",
              help="Run the jobs on a Dask cluster: a scheduler address (tcp://host:8786) or local[:N] (a "
                   "LocalCluster of N single-threaded processes). --data must then be on storage the cluster's "
                   "workers see; --workers is the jobs running at once. Default: $FLAMECLI_CLUSTER, else here.")
@handle_errors
def serve(host, port, data_dir, workers, token_file, threads_per_job, max_side, max_frames, max_duration,
          max_particles, max_seeds, max_wall, max_queued, max_body, lease, job_nice, cluster) -> None:
    """Serve render jobs over HTTP: submit (POST /jobs), poll, fetch frames, cancel; a page at /.

    \b
    Jobs are kept in SQLite under --data and run in --workers processes; a restart loses
    none (queued jobs run, an interrupted one runs again from the start). The API:
    GET /openapi.json; the page: http://HOST:PORT/ . See docs/serve.md.
    """
    probe_folder(data_dir, "--data")  # a folder that cannot be written is refused before anything starts
    token = read_token(token_file)
    if token is None and not is_loopback(host):
        raise BadInput(f"--host {host}: binding an address outside loopback (127.0.0.0/8, ::1, localhost) "
                       f"needs --token-file FILE, so that every request must carry the token")
    _positive("--workers", workers, 0)
    _positive("--threads-per-job", threads_per_job)
    for name, value in (("--max-side", max_side), ("--max-frames", max_frames), ("--max-particles", max_particles),
                        ("--max-seeds", max_seeds), ("--max-queued", max_queued), ("--max-body", max_body)):
        _positive(name, value)
    for name, value in (("--max-duration", max_duration), ("--max-wall", max_wall), ("--lease", lease)):
        if not value > 0:
            raise BadInput(f"{name} {value}: must be more than 0 seconds")
    cluster = check_cluster(cluster)
    try:
        import fastapi  # noqa: F401
        import uvicorn
    except ImportError as exc:
        raise BadInput(f"flame serve needs FastAPI and uvicorn ({exc.name} is missing): "
                       f"pip install 'flamecli[serve]'") from None
    from ..serve.app import ServeConfig, create_app

    config = ServeConfig(workers=workers, token=token, max_queued=max_queued, max_body_bytes=max_body,
                         wall_seconds=max_wall, lease_seconds=lease, threads_per_job=threads_per_job, job_nice=job_nice,
                         cluster=cluster, worker_module=WORKER_MODULE,
                         limits=Limits(max_side=max_side, max_frames=max_frames, max_duration=max_duration,
                                       max_particles=max_particles, max_seeds=max_seeds))
    server = None
    # the workers start once the server answers: their imports would slow its start
    app = create_app(data_dir, config, start_workers_when=lambda: server is not None and server.started)
    shown = f"[{host}]" if ":" in host else host
    click.echo(f"flame serve: http://{shown}:{port}/ (data {Path(data_dir).resolve()}, {workers} workers"
               f"{f', jobs on the Dask cluster {cluster}' if cluster else ''}"
               f"{', token required' if token else ''})", err=True)
    # ws="none": no websocket protocol is served (and its modules are not imported)
    server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning", access_log=False,
                                           lifespan="on", timeout_graceful_shutdown=5, ws="none"))
    try:
        server.run()
    except KeyboardInterrupt:  # uvicorn re-raises the SIGTERM/Ctrl-C it shut down on
        pass
    except SystemExit:  # uvicorn's own exit when it cannot start (it said why on stderr)
        if server.started:
            raise
    if not server.started:
        click.echo(f"flame serve: failed: could not start on {shown}:{port}", err=True)
        sys.exit(1)
    click.echo("flame serve: stopped (running jobs go back to the queue)", err=True)


def register(main: click.Group) -> None:
    main.add_command(serve)


def run_alone() -> None:
    """``flame serve`` without the rest of the ``flame`` group (and its numpy and numba
    imports): a group of this one command, with the group's error handling; exits."""
    from .exits import FlameGroup

    group = FlameGroup(name="flame", commands={"serve": serve},
                       context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
    group.main(sys.argv[1:], prog_name="flame")
    sys.exit(0)
