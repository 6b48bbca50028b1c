"""Where independent runs go (issue 17): local processes, as ``--workers N`` always did, or a
Dask distributed cluster (``--cluster ADDRESS`` or ``FLAMECLI_CLUSTER``).

One interface, :func:`executor_from_option`, for every command that fans work out (``flame
measure --sweep``, ``flame calibrate``, ``flame stress``, ``flame bench trade``,
``flame batch``)::

    with executor_from_option(cluster, workers) as ex:
        results = ex.map(fn, jobs, progress)          # in the jobs' order
        for index, result in ex.as_completed(fn, jobs): ...

``ADDRESS`` is a scheduler (``tcp://host:8786``; ``host:port`` means tcp), or ``local`` /
``local:N``: a :class:`distributed.LocalCluster` of N single-threaded worker processes
(default: one per core) for this run only.

What holds on a cluster:

* the same results: a job is a pure function of its arguments (seeds included), so a sweep
  on a cluster returns exactly the local results, bit for bit, in the same order (timings,
  such as ``steps_per_second``, are the machines' own);
* small messages: jobs are scenes and numbers, results their JSON-able reports; frames go
  to the output folder, which must be shared storage on a real cluster;
* workers set up once (:mod:`flamecli.runs.dask_worker`): ``NUMBA_NUM_THREADS`` is the worker's
  share of its machine, and numba's cache is warmed once per worker, one worker per node at
  a time, before the work fans out;
* faults: a task whose worker dies is run again elsewhere (Dask reschedules it, up to
  ``distributed.scheduler.allowed-failures`` deaths, then the run fails with exit code 1); a
  task that raises is retried :data:`RETRIES` times; a scheduler that cannot be reached is
  bad input (exit code 2) naming the address.
"""
from __future__ import annotations

import os
import sys
import time
import uuid
from typing import Any, Callable, Iterable, Iterator, Sequence

from ..config.params import BadInput

ENV_CLUSTER = "FLAMECLI_CLUSTER"
#: seconds to wait for a scheduler (``FLAMECLI_CLUSTER_TIMEOUT`` overrides)
CONNECT_TIMEOUT = 10.0
#: seconds to wait for a scheduler's first worker
WORKER_TIMEOUT = 60.0
#: times a task that raised is run again (a dead worker's task is rescheduled regardless)
RETRIES = 2

CLUSTER_HELP = ("Run the independent runs on a Dask cluster: a scheduler address (tcp://host:8786) or "
                "local[:N] (a LocalCluster of N single-threaded processes for this run). Default: "
                f"${ENV_CLUSTER}, else local processes (--workers). Needs the dask extra.")


def cluster_option(fn: Callable) -> Callable:
    """The ``--cluster ADDRESS`` click option, shared by every command that fans out."""
    import click

    return click.option("--cluster", default=None, metavar="ADDRESS", help=CLUSTER_HELP)(fn)


def for_command(cluster: str | None, workers: int | None, *, scenes: Iterable[Any] = (),
                warm: Iterable[tuple[str, str]] | None = None, warm_calls: Iterable[Callable] = (),
                quiet: bool = False):
    """:func:`executor_from_option` for a command: the kernels of ``scenes``' plugins (or
    ``warm``) are warmed on every worker, and a cluster says on stderr where the work goes."""
    pairs = list(warm or ())
    pairs += [(s.plugins["neighbours"], s.plugins["thermal"]) for s in scenes]
    start = time.perf_counter()
    executor = executor_from_option(cluster, workers, warm=list(dict.fromkeys(pairs)) or None,
                                    warm_calls=warm_calls)
    if executor.remote and not quiet:
        print(f"flame: running on {executor.describe()} (connected, workers set up and warmed in "
              f"{time.perf_counter() - start:.1f} s)", file=sys.stderr, flush=True)
    return executor


#: a folder on storage every worker sees, for files a command writes for its workers to read
#: (calibrate's intermediate calibrations); default: the system's temporary folder
ENV_SHARED_DIR = "FLAMECLI_SHARED_DIR"


def scratch_dir(executor) -> str | None:
    """Where to put files the workers must read: ``$FLAMECLI_SHARED_DIR``, else the system's
    temporary folder (None), which a scheduler on another machine cannot see: a warning."""
    shared = os.environ.get(ENV_SHARED_DIR) or None
    if shared is not None and not os.path.isdir(shared):
        raise BadInput(f"{ENV_SHARED_DIR}={shared}: not a folder")
    if shared is None and executor.remote and getattr(executor, "cluster", None) is None:
        print(f"flame: warning: files for the workers go to this machine's temporary folder; set "
              f"{ENV_SHARED_DIR} to a folder on shared storage unless every worker runs here",
              file=sys.stderr, flush=True)
    return shared


# --------------------------------------------------------------------------- local processes
class LocalProcesses:
    """Today's behaviour: ``workers`` spawned processes (one: in this process)."""

    remote = False
    address = None

    def __init__(self, workers: int):
        if workers < 1:
            raise BadInput(f"--workers {workers}: must be at least 1")
        self.workers = int(workers)

    @property
    def job_threads(self) -> int | None:
        """numba threads a job should ask for: one each when processes share the cores."""
        return 1 if self.workers > 1 else None

    def map(self, fn: Callable, jobs: Iterable[Any], progress: Callable | None = None) -> list:
        from .parallel import parallel_map

        return parallel_map(fn, jobs, self.workers, progress)

    def as_completed(self, fn: Callable, jobs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        """``(index, fn(jobs[index]))`` as each finishes."""
        if self.workers <= 1 or len(jobs) <= 1:
            for i, job in enumerate(jobs):
                yield i, fn(job)
            return
        import concurrent.futures as cf
        import multiprocessing as mp

        from .parallel import ignore_interrupts, stop

        with cf.ProcessPoolExecutor(min(self.workers, len(jobs)), mp_context=mp.get_context("spawn"),
                                    initializer=ignore_interrupts) as pool:
            try:
                futures = {pool.submit(fn, job): i for i, job in enumerate(jobs)}
                for fut in cf.as_completed(futures):
                    yield futures[fut], fut.result()
            except BaseException:  # Ctrl-C, a failed job, or the caller stopped early
                stop(pool)  # end the workers now, as parallel_map does
                raise

    def describe(self) -> str:
        return f"{self.workers} local process{'es' if self.workers != 1 else ''}"

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False


# --------------------------------------------------------------------------- dask
class DaskCluster:
    """Jobs on a Dask cluster through ``client``; ``cluster`` is the LocalCluster this run
    started (closed with it), or None for a scheduler someone else runs."""

    remote = True
    #: a job asks for no thread count: the worker's NUMBA_NUM_THREADS is its share
    job_threads = None

    def __init__(self, client, address: str, cluster=None):
        self.client = client
        self.address = address
        self.cluster = cluster

    @property
    def workers(self) -> int:
        """Worker threads now (each runs one job at a time)."""
        return sum(w["nthreads"] for w in self.client.scheduler_info(n_workers=-1)["workers"].values())

    def worker_reports(self) -> dict[str, dict[str, Any]]:
        """What each worker's setup did: numba threads, cache folder, warm-up seconds."""
        from .dask_worker import PLUGIN_NAME

        def report(dask_worker):
            plugin = dask_worker.plugins.get(PLUGIN_NAME)
            return getattr(plugin, "report", None)

        return self.client.run(report)

    def as_completed(self, fn: Callable, jobs: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        """``(index, fn(jobs[index]))`` as each finishes; the remaining tasks are cancelled
        when the caller stops early or a task fails for good."""
        from distributed import KilledWorker, as_completed

        from ..errors import SimulationError

        jobs = list(jobs)
        if not jobs:
            return
        token = uuid.uuid4().hex[:8]
        inner = getattr(fn, "func", fn)  # a functools.partial names its function
        name = f"{getattr(inner, '__module__', '')}.{getattr(inner, '__name__', 'job')}".strip(".")
        keys = [f"{name}-{token}-{i}" for i in range(len(jobs))]
        futures = self.client.map(fn, jobs, key=keys, pure=False, retries=RETRIES)
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in as_completed(futures):
                try:
                    result = fut.result()
                except KilledWorker as exc:
                    raise SimulationError("cluster", f"job {index[fut.key]} ({name}) was lost "
                                          f"with its worker too often on {self.address}: {exc}") from None
                except OSError as exc:  # the scheduler went away mid-run
                    raise SimulationError("cluster", f"lost the Dask scheduler {self.address}: {exc}") from None
                yield index[fut.key], result
        finally:
            self.client.cancel([f for f in futures if not f.done()])

    def map(self, fn: Callable, jobs: Iterable[Any], progress: Callable | None = None) -> list:
        jobs = list(jobs)
        results: list[Any] = [None] * len(jobs)
        for i, result in self.as_completed(fn, jobs):
            results[i] = result
            if progress:
                progress()
        return results

    def describe(self) -> str:
        workers = self.workers
        where = "a LocalCluster" if self.cluster is not None else f"the Dask scheduler {self.address}"
        return f"{workers} worker{'s' if workers != 1 else ''} on {where}"

    def close(self) -> None:
        try:
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False


def parse_cluster(text: str) -> tuple[str, int | None]:
    """``("local", N or None)`` or ``("scheduler", address)``; BadInput for anything else."""
    text = text.strip()
    if text == "local" or text.startswith("local:") or text.startswith("local["):
        rest = text[len("local"):].strip(":[]")
        if not rest:
            return "local", None
        try:
            n = int(rest)
        except ValueError:
            n = 0
        if n < 1:
            raise BadInput(f"--cluster {text!r}: expected local or local:N with N >= 1 workers")
        return "local", n
    if "://" not in text:
        text = "tcp://" + text
    scheme, _, rest = text.partition("://")
    if scheme not in ("tcp", "tls", "ucx", "ws", "wss") or not rest or ":" not in rest.rstrip("/"):
        raise BadInput(f"--cluster {text!r}: expected a Dask scheduler address (tcp://host:8786) or local[:N]")
    return "scheduler", text.rstrip("/")


def executor_from_option(cluster: str | None, workers: int | None, *,
                         warm: Iterable[tuple[str, str]] | None = None, warm_calls: Iterable[Callable] = ()):
    """The executor for ``--cluster`` (``None``: ``$FLAMECLI_CLUSTER``, else local processes)
    and ``--workers`` (local processes, default the cores; ``local`` without ``:N`` starts
    one worker per core).  ``warm``: (neighbours, thermal) plugin pairs whose kernels each Dask
    worker compiles or loads before work arrives (default: every thermal solver with the
    grid search); ``warm_calls``: module-level functions each worker also runs then.
    """
    if cluster is None:
        cluster = os.environ.get(ENV_CLUSTER) or None
    if workers is not None and workers < 1:
        raise BadInput(f"--workers {workers}: must be at least 1")
    if not cluster:
        return LocalProcesses(workers or os.cpu_count() or 1)
    kind, where = parse_cluster(cluster)
    try:
        import distributed
    except ImportError:
        raise BadInput(f"--cluster {cluster}: Dask is not installed; pip install 'flamecli[dask]'") from None
    from .dask_worker import DEFAULT_WARM, WorkerSetup, cores

    pairs = tuple(warm) if warm is not None else DEFAULT_WARM
    local_cluster = None
    if kind == "local":
        import logging

        n = where or cores()
        share = max(1, cores() // n)
        local_cluster = distributed.LocalCluster(
            n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",  # no clash on 8787
            silence_logs=logging.ERROR, env={"NUMBA_NUM_THREADS": str(share), "OPENBLAS_NUM_THREADS": "1"})
        address = local_cluster.scheduler_address
        client = distributed.Client(local_cluster)
    else:
        address = where
        try:
            timeout = float(os.environ.get("FLAMECLI_CLUSTER_TIMEOUT") or CONNECT_TIMEOUT)
        except ValueError:
            raise BadInput(f"FLAMECLI_CLUSTER_TIMEOUT={os.environ['FLAMECLI_CLUSTER_TIMEOUT']!r}: "
                           f"expected seconds") from None
        try:
            client = distributed.Client(address, timeout=timeout)
        except (OSError, TimeoutError) as exc:
            raise BadInput(f"--cluster {address}: cannot reach a Dask scheduler there ({exc})") from None
    executor = DaskCluster(client, address, local_cluster)
    try:
        try:
            client.wait_for_workers(1, timeout=WORKER_TIMEOUT)
        except TimeoutError:
            raise BadInput(f"--cluster {address}: the scheduler has no workers "
                           f"(none joined in {WORKER_TIMEOUT:g} s)") from None
        hosts: dict[str, int] = {}
        for info in client.scheduler_info(n_workers=-1)["workers"].values():
            hosts[info["host"]] = hosts.get(info["host"], 0) + info["nthreads"]
        # set every worker up (threads, cache, warm-up) before any work is sent
        client.register_plugin(WorkerSetup(hosts, node_cache=local_cluster is None, warm_pairs=pairs,
                                           warm_calls=warm_calls))
    except BaseException:
        executor.close()
        raise
    return executor
