"""Where independent runs go: local processes (parallel), Dask (distributed,
dask_worker), job specifications shared by `flame batch` and `flame serve` (jobs)
and the resource bounds checked before a run (limits)."""
