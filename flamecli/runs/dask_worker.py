"""What a Dask worker does before it runs flamecli's work (issue 17): the worker side of
:mod:`flamecli.runs.distributed`, imported only where Dask is installed.

:class:`WorkerSetup` is a Dask ``WorkerPlugin``: the scheduler runs its ``setup`` on every
worker there is when it is registered and on every worker that joins later (a restarted
one included).  It

* sets ``NUMBA_NUM_THREADS`` to the worker's share of its machine's cores (the cores over
  the worker threads on that host; ``FLAMECLI_WORKER_THREADS`` on the worker wins) and
  ``OPENBLAS_NUM_THREADS=1`` (pyamg's BLAS threads fight over the cores otherwise:
  FACTS.md);
* points numba's cache at a node-local folder on a remote cluster (``NUMBA_CACHE_DIR``, or
  ``FLAMECLI_WORKER_CACHE``, or ``<tmp>/flamecli-numba-<uid>``): a cache next to the
  sources would be shared storage there;
* warms that cache once per worker, under an exclusive lock per node, before any work
  arrives: numba's cache is unsafe to build from several processes at once (numba#4807,
  numba#10128), so the first worker on a node compiles and writes, the others wait and
  then only load.
"""
from __future__ import annotations

import logging
import os
import tempfile
import time
from typing import Any, Callable, Iterable, Mapping

from distributed.diagnostics.plugin import WorkerPlugin

logger = logging.getLogger("distributed.worker")
PLUGIN_NAME = "flamecli-worker-setup"
#: (neighbours, thermal) plugin pairs warmed when the caller names none: every thermal
#: solver with the default neighbour search.
DEFAULT_WARM = (("grid", "none"), ("grid", "explicit"), ("grid", "cg"), ("grid", "amg"))


def node_cache_dir() -> str:
    """The node-local numba cache of a remote worker."""
    explicit = os.environ.get("FLAMECLI_WORKER_CACHE") or os.environ.get("NUMBA_CACHE_DIR")
    if explicit:
        return explicit
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    return os.path.join(tempfile.gettempdir(), f"flamecli-numba-{uid}")


def _lock_path() -> str:
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    return os.path.join(tempfile.gettempdir(), f"flamecli-numba-warm-{uid}.lock")


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def warm(pairs: Iterable[tuple[str, str]] = DEFAULT_WARM, calls: Iterable[Callable[[], Any]] = ()) -> float:
    """Compile (or load from the cache) every kernel a run with each (neighbours, thermal)
    pair uses, then run ``calls`` (more warm-ups, e.g. a tiny render), holding the node's
    warm-up lock; returns the seconds it took."""
    import fcntl

    from ..config.presets import load_preset
    from ..solver import Simulation

    start = time.perf_counter()
    with open(_lock_path(), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one process per node writes the cache at a time
        try:
            base = load_preset("default")
            for neighbours, thermal in pairs:
                sim = Simulation(base.with_changes(plugins={"neighbours": neighbours, "thermal": thermal}))
                sim.fluid_neighbour_counts()  # flame measure's stray filter
            for call in calls:
                call()
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return time.perf_counter() - start


class WorkerSetup(WorkerPlugin):
    """Threads, cache and warm-up of one worker (see the module's docstring).

    ``workers_per_host``: worker threads per host address as the client saw them; a host
    it did not see (a worker that joined later) counts as one.  ``node_cache``: use a
    node-local numba cache (remote clusters) instead of numba's default next to the
    sources (a LocalCluster, on the client's own machine)."""

    name = PLUGIN_NAME
    idempotent = False  # a new registration replaces the old one and sets the worker up again

    def __init__(self, workers_per_host: Mapping[str, int], node_cache: bool,
                 warm_pairs: Iterable[tuple[str, str]] = DEFAULT_WARM, warm_calls: Iterable[Callable] = ()):
        self.workers_per_host = dict(workers_per_host)
        self.node_cache = node_cache
        self.warm_pairs = tuple(tuple(p) for p in warm_pairs)
        self.warm_calls = tuple(warm_calls)  # module-level functions: pickled by name
        self.report: dict[str, Any] = {}

    def setup(self, worker) -> None:
        host = worker.address.rsplit(":", 1)[0].split("://")[-1]
        sharing = max(1, int(self.workers_per_host.get(host, worker.state.nthreads)))
        threads = os.environ.get("FLAMECLI_WORKER_THREADS") or str(max(1, cores() // sharing))
        os.environ["NUMBA_NUM_THREADS"] = threads
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        if self.node_cache:
            cache = node_cache_dir()
            os.makedirs(cache, exist_ok=True)
            os.environ["NUMBA_CACHE_DIR"] = cache
        import numba  # reads the variables now (or re-reads them: reload_config)

        try:
            numba.config.reload_config()
        except RuntimeError as exc:  # its threads already run with another count: keep them
            logger.warning("flamecli: NUMBA_NUM_THREADS=%s not applied: %s", threads, exc)
        self.report = {"host": host, "numba_threads": int(numba.config.NUMBA_NUM_THREADS),
                       "cache": os.environ.get("NUMBA_CACHE_DIR"), "pid": os.getpid(),
                       "warm_seconds": None, "warm_error": None}
        try:
            self.report["warm_seconds"] = warm(self.warm_pairs, self.warm_calls)
        except Exception as exc:  # the jobs will meet (and report) the same problem themselves
            self.report["warm_error"] = f"{type(exc).__name__}: {exc}"
            logger.warning("flamecli: warm-up failed: %s", self.report["warm_error"])
