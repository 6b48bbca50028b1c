"""The trade benchmark (``flame bench trade``): what each choice costs, and what it buys.

Four sections, each a list of rows with the same columns (:data:`COLUMNS`), written as a CSV,
a Markdown report and a PNG plot of cost against error:

``thermal``
    Every thermal solver (``explicit``, ``cg`` at rtol 1e-2 ... 1e-10, ``amg``, and ``direct``,
    a sparse LU factorisation and solve per step, ``splu``) on *frozen* particle snapshots of real
    flames (the ``thesis`` preset after ~150 steps): the heat step only, so every solver sees
    the same particles and the same operator (eqs. 2.39-2.46, :func:`flamecli.sph.heat.assemble`).
    Over a grid of conductivity ``k`` and time step ``dt``, each solver takes
    ``round(t_end / dt)`` steps from the same initial temperatures (the flame's own, and a
    random field in ``[T_min, T0]``, rough enough to excite the stiffest modes).  Reported:
    seconds per step; ``error``, the largest temperature difference (K) after ``t_end`` from
    the direct solve at the same ``dt`` (the solver's own error); ``error_vs_exact`` from the
    exact solution of the semi-discrete system, ``exp(-t_end L/dt) T`` (``expm_multiply``),
    and ``time_error``, the direct solve's own distance from it (the time-discretisation error
    of backward Euler at that ``dt``: a solver tolerance far below it buys nothing).
    ``dt_lambda_max`` is the operator's, estimated as the explicit plugin does (every row of
    a problem carries it).  Explicit where ``dt*lambda_max > 2`` is run anyway
    (``allow_unstable``) and marked unstable; its numbers are not reported.
``pbf``
    Density-constraint iterations 1..10 (eqs. 2.33-2.36), at the thesis's relaxation 0.001
    and at 1 (mass-consistent): the density error (mean ``|C|`` after the last iteration,
    averaged over the measured steps) and seconds per step of the running flame (median).
``neighbours``
    Every neighbour search plugin on the same flame: seconds per step of the neighbour
    stage (median); the runs must be bit-identical (``error`` is the largest difference in positions
    and temperatures from the first plugin, which must be 0).
``render``
    Whatever :func:`flamecli.render.bench.bench_render` measures (milliseconds per frame and
    the error against a fine reference), if :mod:`flamecli.render` is installed.

The grid and the row are :mod:`.trade_grid`; the sections :mod:`.trade_thermal` and
:mod:`.trade_runs`; what is written, :mod:`.trade_report`.
"""
from __future__ import annotations

import time
from typing import Any, Callable, Iterable, Sequence

from .trade_grid import SECTIONS, Grid
from .trade_runs import neighbour_rows, pbf_rows, render_rows
from .trade_thermal import take_snapshot, thermal_rows


def run_trade(grid: Grid, *, sections: Iterable[str] = SECTIONS, threads: int | None = None, seed: int = 0,
              progress: Callable[[str], None] | None = None, executor=None) -> dict[str, Any]:
    """Measure the chosen sections of ``grid``; returns ``{"rows", "grid", "wall_seconds"}``.
    ``executor``: a :mod:`flamecli.runs.distributed` executor; on a Dask cluster the thermal
    section goes out as one job per (snapshot, initial field), PBF and neighbours as one job
    each (:func:`section_job`), so rows compared with each other are measured on one machine."""
    from ..config.params import BadInput

    sections = tuple(sections)
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        raise BadInput(f"unknown section(s) {bad}; sections are {', '.join(SECTIONS)}")
    say = progress or (lambda message: None)
    start = time.perf_counter()
    if executor is not None and executor.remote:
        rows = _fanned_out(grid, sections, seed, executor, say)
        return {"rows": rows, "grid": _grid_dict(grid), "sections": list(sections),
                "wall_seconds": time.perf_counter() - start, "cluster": executor.describe()}
    rows: list[dict[str, Any]] = []
    if "thermal" in sections:
        snaps = []
        for name, knobs in grid.snapshots:
            say(f"snapshot {name}: {grid.snapshot_steps} steps")
            snaps.append(take_snapshot(name, knobs, steps=grid.snapshot_steps, seed=seed, threads=threads))
        say(f"thermal: {len(snaps) * len(grid.initials) * len(grid.ks) * len(grid.dts)} (k, dt) problems")
        rows += thermal_rows(snaps, grid, seed=seed, progress=say)
    if "pbf" in sections:
        rows += pbf_rows(grid, threads=threads, seed=seed, progress=say)
    if "neighbours" in sections:
        rows += neighbour_rows(grid, threads=threads, seed=seed, progress=say)
    if "render" in sections:
        say("render: the renderers' own benchmark")
        rows += render_rows(grid)
    return {"rows": rows, "grid": _grid_dict(grid), "sections": list(sections),
            "wall_seconds": time.perf_counter() - start}


def section_job(args) -> list[dict[str, Any]]:
    """One job of a fanned-out run: ``(section, grid, seed, threads, part)``; ``part`` is
    ``(snapshot index, initial field)`` for ``thermal``.  The rows are exactly the local
    run's for that part (every part is deterministic in ``seed``)."""
    from dataclasses import replace

    section, grid, seed, threads, part = args
    if section == "thermal":
        index, initial = part
        name, knobs = grid.snapshots[index]
        snap = take_snapshot(name, knobs, steps=grid.snapshot_steps, seed=seed, threads=threads)
        return thermal_rows([snap], replace(grid, initials=(initial,)), seed=seed)
    if section == "pbf":
        return pbf_rows(grid, threads=threads, seed=seed)
    return neighbour_rows(grid, threads=threads, seed=seed)


def _fanned_out(grid: Grid, sections: Sequence[str], seed: int, executor, say) -> list[dict[str, Any]]:
    """The sections' rows in the local run's order, their jobs on ``executor``; the render
    section runs here (it needs this machine's OpenGL)."""
    jobs = []
    if "thermal" in sections:
        jobs += [("thermal", grid, seed, executor.job_threads, (i, init))
                 for i in range(len(grid.snapshots)) for init in grid.initials]
    jobs += [(s, grid, seed, executor.job_threads, None) for s in ("pbf", "neighbours") if s in sections]
    say(f"{len(jobs)} jobs on {executor.describe()}")
    parts: list[list[dict[str, Any]]] = [[] for _ in jobs]
    for i, rows in executor.as_completed(section_job, jobs):
        parts[i] = rows
        section, part = jobs[i][0], jobs[i][4]
        say(f"{section}" + (f": snapshot {grid.snapshots[part[0]][0]}, initial {part[1]}" if part else "") + " done")
    rows = [r for p in parts for r in p]
    if "render" in sections:
        say("render: the renderers' own benchmark (here)")
        rows += render_rows(grid)
    return rows


def _grid_dict(grid: Grid) -> dict[str, Any]:
    from dataclasses import asdict

    d = asdict(grid)
    d["snapshots"] = [{"name": n, "knobs": dict(k)} for n, k in grid.snapshots]
    return d
