"""Independent runs in parallel over processes (sweeps, calibration)."""
from __future__ import annotations

from typing import Any, Callable, Iterable


def parallel_map(fn: Callable, jobs: Iterable[Any], workers: int, progress: Callable | None = None) -> list:
    """``[fn(job) for job in jobs]``, over ``workers`` spawned processes when more than one
    (spawn: numba's threads and pyamg's BLAS must not be forked); ``progress()`` after each.
    ``workers`` may also be an executor of :mod:`flamecli.distributed` (a Dask cluster)."""
    if not isinstance(workers, int):
        return workers.map(fn, jobs, progress)
    jobs = list(jobs)
    if workers <= 1:
        results = []
        for job in jobs:
            results.append(fn(job))
            if progress:
                progress()
        return results
    import concurrent.futures as cf
    import multiprocessing as mp

    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        results = []
        for r in pool.map(fn, jobs):
            results.append(r)
            if progress:
                progress()
        return results


def job_threads(workers) -> int | None:
    """numba threads each job should ask for: one when local processes share the cores, the
    executor's choice for a :mod:`flamecli.distributed` executor, all of them otherwise."""
    if not isinstance(workers, int):
        return workers.job_threads
    return 1 if workers > 1 else None
