"""Independent runs in parallel over processes (sweeps, calibration)."""
from __future__ import annotations

from typing import Any, Callable, Iterable


def parallel_map(fn: Callable, jobs: Iterable[Any], workers: int, progress: Callable | None = None) -> list:
    """``[fn(job) for job in jobs]``, over ``workers`` spawned processes when more than one
    (spawn: numba's threads and pyamg's BLAS must not be forked); ``progress()`` after each.
    ``workers`` may also be an executor of :mod:`flamecli.runs.distributed` (a Dask cluster)."""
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

    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=ignore_interrupts) as pool:
        try:
            results = []
            for r in pool.map(fn, jobs):
                results.append(r)
                if progress:
                    progress()
            return results
        except BaseException:
            stop(pool)
            raise


def ignore_interrupts() -> None:
    """Worker initializer: Ctrl-C reaches the whole process group, but only the parent
    answers it (one message, no traceback from each worker); the parent then stops them."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # an ignored SIGTERM is inherited across exec (a parent that ignores it while it cleans
    # up): the worker must still end when :func:`stop` terminates it
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def stop(pool) -> None:
    """After Ctrl-C or a failed job: end the workers now instead of waiting for their jobs to
    finish (a calibration's jobs take minutes)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())  # shutdown forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        try:
            proc.terminate()
        except Exception:  # already gone
            pass
    for proc in processes:  # one still starting may not have its SIGTERM handler yet
        try:
            proc.join(2.0)
            if proc.is_alive():
                proc.kill()
                proc.join(2.0)  # reaped before we return
        except Exception:
            pass


def job_threads(workers) -> int | None:
    """numba threads each job should ask for: one when local processes share the cores, the
    executor's choice for a :mod:`flamecli.runs.distributed` executor, all of them otherwise."""
    if not isinstance(workers, int):
        return workers.job_threads
    return 1 if workers > 1 else None
