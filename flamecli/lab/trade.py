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
"""
from __future__ import annotations

import csv
import io
import math
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from . import trade_plot

COLUMNS = ("section", "choice", "setting", "snapshot", "initial", "k", "dt", "steps", "stable",
           "seconds_per_step", "iterations_per_step", "error", "error_unit", "error_vs_exact",
           "time_error", "dt_lambda_max", "note")

SECTIONS = ("thermal", "pbf", "neighbours", "render")
CG_RTOLS = (1e-2, 1e-4, 1e-6, 1e-8, 1e-10)
AMG_RTOL = 1e-8


@dataclass(frozen=True)
class Grid:
    """What ``bench trade`` measures; :func:`quick_grid` and :func:`full_grid` are the two
    the command offers."""

    ks: tuple[float, ...]
    dts: tuple[float, ...]
    t_end: float  # simulated seconds of every thermal run
    snapshots: tuple[tuple[str, Mapping[str, float]], ...]  # (name, knobs) of the thesis preset
    snapshot_steps: int
    initials: tuple[str, ...]  # "flame", "random"
    cg_rtols: tuple[float, ...] = CG_RTOLS
    repeats: int = 3  # thermal: the fastest of this many runs
    pbf_iterations: tuple[int, ...] = tuple(range(1, 11))
    pbf_relaxations: tuple[float, ...] = (0.001, 1.0)
    pbf_preroll: int = 100
    pbf_steps: int = 50
    neighbour_preroll: int = 100
    neighbour_steps: int = 30
    render_sizes: tuple[tuple[int, int], ...] = ((256, 256), (512, 512))
    render_repeats: int = 5


def full_grid() -> Grid:
    return Grid(ks=(0.01, 0.1, 0.5, 3.0, 10.0, 30.0), dts=(0.0005, 0.001, 0.002, 0.005, 0.01),
                t_end=0.01, snapshots=(("default", {}), ("wide", {"volume": 1.0, "spread": 1.0, "turbulence": 1.0})),
                snapshot_steps=150, initials=("flame", "random"))


def quick_grid() -> Grid:
    return Grid(ks=(0.5, 30.0), dts=(0.001, 0.01), t_end=0.01, snapshots=(("default", {}),),
                snapshot_steps=150, initials=("flame", "random"), repeats=3,
                pbf_iterations=(1, 3, 10), pbf_relaxations=(0.001, 1.0), pbf_preroll=60, pbf_steps=20,
                neighbour_preroll=60, neighbour_steps=10, render_sizes=((128, 128),), render_repeats=3)


# --------------------------------------------------------------------------- snapshots
@dataclass
class Snapshot:
    """A frozen flame: fluid positions (first ``n`` rows of ``points``, then the floor),
    densities, temperatures and the neighbour list of the fluid particles over all points."""

    name: str
    points: np.ndarray
    n: int
    rho: np.ndarray
    T: np.ndarray
    nbrs: Any
    mass: float
    heat_capacity: float
    h: float
    t_min: float
    t0: float
    step: int

    def problem(self, k: float, dt: float, T_old: np.ndarray):
        from ..sph.heat import assemble

        return assemble(self.points, self.rho, float(k), self.mass, self.heat_capacity, self.h, dt,
                        self.nbrs, self.n, T_old=np.array(T_old, dtype=np.float64))


def take_snapshot(name: str = "default", knobs: Mapping[str, float] | None = None, *, steps: int = 150,
                  preset: str = "thesis", seed: int = 0, threads: int | None = None) -> Snapshot:
    """Run ``preset`` (with ``knobs``) for ``steps`` steps and freeze it."""
    from ..config.presets import load_preset
    from ..solver import Simulation

    sim = Simulation(load_preset(preset).with_changes(knobs=dict(knobs or {}), seed=seed), threads=threads)
    sim.run(steps)
    s = sim.state
    points = np.ascontiguousarray(np.concatenate([s.x, sim.boundary]))
    nbrs = sim.neighbours.find(points, sim.h, s.n)
    p = sim.params
    return Snapshot(name, points, int(s.n), np.array(s.rho), np.array(s.T), nbrs, p["particle_mass"],
                    p["heat_capacity"], sim.h, p["burnout_temperature"], p["emit_temperature"], sim.step_index)


def initial_temperatures(snap: Snapshot, kind: str, seed: int = 0) -> np.ndarray:
    if kind == "flame":
        return np.array(snap.T)
    if kind == "random":
        rng = np.random.Generator(np.random.PCG64(seed))
        return rng.uniform(snap.t_min, snap.t0, snap.n)
    from ..config.params import BadInput

    raise BadInput(f"unknown initial temperature field {kind!r}; use 'flame' or 'random'")


# --------------------------------------------------------------------------- thermal
def _row(**kw) -> dict[str, Any]:
    row = {c: None for c in COLUMNS}
    row.update(kw)
    return row


def _factorise(problem):
    """Sparse LU of ``I + L`` (SPD: symmetric mode, minimum degree on A + A^T, no pivoting)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    A = (sp.identity(problem.L.shape[0], format="csc") + problem.L).tocsc()
    return spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


def _direct(problem, T0: np.ndarray, steps: int, repeats: int):
    """The reference: backward Euler solved exactly, ``steps`` solves with one factorisation
    (the particles are frozen).  Its cost per step is what a running simulation would pay,
    a factorisation and a solve (the matrix changes every step there), the fastest of
    ``repeats``."""
    lu = _factorise(problem)
    T = np.array(T0, dtype=np.float64)
    for _ in range(steps):
        T = lu.solve(T)
    best = math.inf
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        _factorise(problem).solve(np.asarray(T0, dtype=np.float64))
        best = min(best, time.perf_counter() - t0)
    return T, best


def _integrate(solver, problem, T0: np.ndarray, steps: int, repeats: int):
    """``steps`` solves from ``T0``; returns ``(T, seconds_per_step, iterations_per_step,
    dt_lambda_max)``, the time being the fastest of ``repeats`` runs (after one untimed solve
    that loads compiled code)."""
    problem.T_old = np.array(T0)
    solver.solve(problem)  # warm-up
    best = math.inf
    T = T0
    iterations = 0
    dlm = None
    with np.errstate(all="ignore"):  # unstable explicit runs overflow on purpose
        for _ in range(max(1, repeats)):
            T = np.array(T0)
            iterations = 0
            total = 0.0
            for _ in range(steps):
                problem.T_old = T
                t0 = time.perf_counter()
                result = solver.solve(problem)
                total += time.perf_counter() - t0
                T = np.asarray(result.T)
                iterations += result.iterations
                if result.dt_lambda_max is not None:
                    dlm = max(dlm or 0.0, float(result.dt_lambda_max))
                if not np.isfinite(T).all():
                    break
            best = min(best, total / steps)
            if dlm is not None and dlm > 2.0:
                break  # unstable: one run is enough to say so
    return T, best, iterations / steps, dlm


def _dt_lambda_max(problem) -> float:
    """``dt * lambda_max`` of the problem's operator as the explicit plugin estimates it: the
    Gershgorin bound, sharpened by 30 deterministic power iterations (from below)."""
    from ..plugins import registry

    explicit = registry().create("thermal", "explicit", {"power_iterations": 30})
    bound, estimate = explicit.spectral_bounds(problem, sharpen_above=-math.inf)
    return min(bound, estimate)


def _max_abs(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b))) if len(a) else 0.0


def thermal_rows(snapshots: Sequence[Snapshot], grid: Grid, *, seed: int = 0,
                 progress: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """The ``thermal`` section over ``grid.ks x grid.dts`` for each snapshot and initial field;
    ``progress`` gets a message before each (snapshot, initial field, k)."""
    from scipy.sparse.linalg import expm_multiply

    from ..plugins import registry

    reg = registry()
    choices: list[tuple[str, str, Any]] = [("explicit", "", reg.create("thermal", "explicit", {"allow_unstable": True}))]
    choices += [("cg", f"rtol={r:.0e}", reg.create("thermal", "cg", {"rtol": r, "maxiter": 100000})) for r in grid.cg_rtols]
    choices.append(("amg", f"rtol={AMG_RTOL:.0e}", reg.create("thermal", "amg", {"rtol": AMG_RTOL, "maxiter": 10000})))
    rows = []
    for snap in snapshots:
        for init in grid.initials:
            T_init = initial_temperatures(snap, init, seed)
            for k in grid.ks:
                if progress:
                    progress(f"thermal: snapshot {snap.name} ({snap.n} particles), initial {init}, k {k:g}")
                exact_at: dict[float, np.ndarray] = {}  # by simulated time: L is linear in dt
                for dt in grid.dts:
                    steps = max(1, int(round(grid.t_end / dt)))
                    problem = snap.problem(k, dt, T_init)
                    t_run = round(steps * dt, 12)
                    if t_run not in exact_at:  # exact solution of dT/dt = -(L/dt) T
                        exact_at[t_run] = expm_multiply(-(t_run / dt) * problem.L.tocsc(), T_init)
                    exact = exact_at[t_run]
                    dlm_problem = _dt_lambda_max(problem)
                    base = dict(section="thermal", snapshot=snap.name, initial=init, k=k, dt=dt, steps=steps,
                                dt_lambda_max=dlm_problem)
                    T_ref, secs = _direct(problem, T_init, steps, min(grid.repeats, 2))
                    time_error = _max_abs(T_ref, exact)
                    rows.append(_row(**base, choice="direct", setting="splu", stable=True, seconds_per_step=secs,
                                     iterations_per_step=1.0, error=0.0, error_unit="K", error_vs_exact=time_error,
                                     time_error=time_error, note="the reference: backward Euler solved exactly"))
                    for name, setting, solver in choices:
                        T, secs, its, dlm = _integrate(solver, problem, T_init, steps, grid.repeats)
                        stable = bool(np.isfinite(T).all()) and (dlm is None or dlm <= 2.0)
                        row = _row(**base, choice=name, setting=setting, stable=stable, seconds_per_step=secs,
                                   iterations_per_step=its, error_unit="K", time_error=time_error)
                        if stable:
                            row.update(error=_max_abs(T, T_ref), error_vs_exact=_max_abs(T, exact))
                        else:
                            row["note"] = (f"unstable: dt*lambda_max = {dlm:.3g} > 2" if dlm is not None
                                           else "unstable: non-finite temperatures")
                        rows.append(row)
    return rows


# --------------------------------------------------------------------------- pbf / neighbours
class _StepClock:
    """Step callback keeping each step's wall seconds and one stage's seconds; the sections
    report medians, which a busy machine's occasional stalls do not move."""

    def __init__(self, sim, stage: str):
        self.stage_name = stage
        self._wall = sim.stats.wall_seconds
        self._stage = sim.stats.stage_seconds[stage]
        self.wall: list[float] = []
        self.stage: list[float] = []

    def __call__(self, sim) -> None:
        st = sim.stats
        self.wall.append(st.wall_seconds - self._wall)
        self.stage.append(st.stage_seconds[self.stage_name] - self._stage)
        self._wall, self._stage = st.wall_seconds, st.stage_seconds[self.stage_name]


def pbf_rows(grid: Grid, *, preset: str = "thesis", threads: int | None = None, seed: int = 0,
             progress: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """The ``pbf`` section: one running flame per (relaxation, iteration count)."""
    from ..config.presets import load_preset
    from ..solver import Simulation

    rows = []
    base = load_preset(preset).with_changes(seed=seed)
    for relax in grid.pbf_relaxations:
        for its in grid.pbf_iterations:
            if progress:
                progress(f"pbf: relaxation {relax:g}, {its} iterations")
            sim = Simulation(base.with_changes(overrides={"pbf_iterations": its, "pbf_relaxation": relax}),
                             threads=threads)
            sim.run(grid.pbf_preroll)
            first, last = [], []
            clock = _StepClock(sim, "density_constraint")

            def collect(s) -> None:
                clock(s)
                if s.stats.density_error:
                    first.append(s.stats.density_error[0])
                    last.append(s.stats.density_error[-1])

            sim.run(grid.pbf_steps, callback=collect)
            steps = grid.pbf_steps
            pbf_secs = statistics.median(clock.stage)
            rows.append(_row(section="pbf", choice=f"relaxation {relax:g}", setting=f"iterations={its}",
                             snapshot=preset, steps=steps, stable=True, dt=sim.dt,
                             seconds_per_step=statistics.median(clock.wall), iterations_per_step=its,
                             error=statistics.fmean(last) if last else None, error_unit="mean |C|",
                             note=(f"density_constraint {1e3 * pbf_secs:.2f} ms/step; first iteration "
                                   f"{statistics.fmean(first):.4f}; {sim.state.n} particles" if first else None)))
    return rows


def neighbour_rows(grid: Grid, *, preset: str = "thesis", threads: int | None = None, seed: int = 0,
                   progress: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """The ``neighbours`` section: the same flame with every neighbour plugin, which must give
    bit-identical runs (rows are by ascending j, so every sum is taken in the same order)."""
    from ..plugins import registry
    from ..config.presets import load_preset
    from ..solver import Simulation

    rows = []
    reference = None
    base = load_preset(preset).with_changes(seed=seed)
    for name in registry().names("neighbours"):
        if progress:
            progress(f"neighbours: {name}")
        sim = Simulation(base.with_changes(plugins={"neighbours": name}), threads=threads)
        sim.run(grid.neighbour_preroll)
        clock = _StepClock(sim, "neighbours")
        sim.run(grid.neighbour_steps, callback=clock)
        steps = grid.neighbour_steps
        state = (np.array(sim.state.x), np.array(sim.state.T))
        if reference is None:
            reference = (name, state)
            diff, same = 0.0, True
        else:
            same = state[0].shape == reference[1][0].shape and all(
                np.array_equal(a, b) for a, b in zip(state, reference[1]))
            diff = (max(_max_abs(state[0].ravel(), reference[1][0].ravel()), _max_abs(state[1], reference[1][1]))
                    if state[0].shape == reference[1][0].shape else math.inf)
        rows.append(_row(section="neighbours", choice=name, setting="", snapshot=preset, steps=steps,
                         stable=same, dt=sim.dt,
                         seconds_per_step=statistics.median(clock.stage),
                         error=diff, error_unit="max |difference| from " + reference[0],
                         note=(f"whole step {1e3 * statistics.median(clock.wall):.2f} ms; "
                               f"{sim.state.n} particles; " + ("identical" if same else "DIFFERS"))))
    return rows


def render_rows(grid: Grid | None = None) -> list[dict[str, Any]]:
    """The ``render`` section from :func:`flamecli.render.bench.bench_render`; ``[]`` when
    :mod:`flamecli.render` is not installed."""
    grid = grid or quick_grid()
    try:
        from ..render.bench import bench_render
    except ImportError:
        return []
    try:
        result = bench_render(sizes=grid.render_sizes, repeats=grid.render_repeats)
    except Exception as exc:  # the renderer is optional here: say why, keep the other sections
        return [_row(section="render", choice="-", stable=False, note=f"render bench failed: {type(exc).__name__}: {exc}")]
    rows = []
    for c in result.get("cases", []):
        renderer, size = c.get("renderer", "?"), c.get("size")
        if "skipped" in c or c.get("ms_per_frame") is None:
            rows.append(_row(section="render", choice=renderer, setting=size, stable=False,
                             note=f"skipped: {c.get('skipped', 'no timing reported')}"))
            continue
        settings = ",".join(f"{k}={v}" for k, v in (c.get("settings") or {}).items())
        first = c.get("first_frame_ms")
        rows.append(_row(section="render", choice=renderer, setting=f"{size} {c.get('quality', '')}".strip(),
                         stable=True, seconds_per_step=float(c["ms_per_frame"]) / 1e3, error=c.get("error_percent"),
                         error_unit="% mean |RGBA| difference from the reference",
                         note=settings + (f"; first frame {first:.0f} ms" if first is not None else "")))
    return rows


# --------------------------------------------------------------------------- the whole run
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


#: A choice is "as accurate as backward Euler" when its error from the exact solution is at
#: most this multiple of backward Euler's own (the direct solve's) time-discretisation error.
AS_ACCURATE = 1.1


def cheapest_as_accurate(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """For each thermal (snapshot, initial, k, dt): the cheapest stable choice whose error from
    the exact solution is within :data:`AS_ACCURATE` times backward Euler's own (a tighter
    solve buys nothing: the time step's error dominates; explicit qualifies where its own
    time error is as small)."""
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in rows:
        if r["section"] == "thermal":
            groups.setdefault((r["snapshot"], r["initial"], r["k"], r["dt"]), []).append(r)
    out = []
    for (snap, init, k, dt), rs in groups.items():
        limit = AS_ACCURATE * max(rs[0]["time_error"] or 0.0, 1e-12)
        ok = [r for r in rs if r["stable"] and r["error_vs_exact"] is not None and r["error_vs_exact"] <= limit]
        best = min(ok, key=lambda r: r["seconds_per_step"]) if ok else None
        explicit = next((r for r in rs if r["choice"] == "explicit"), None)
        out.append({"snapshot": snap, "initial": init, "k": k, "dt": dt,
                    "time_error": rs[0]["time_error"], "dt_lambda_max": rs[0]["dt_lambda_max"],
                    "best": f"{best['choice']} {best['setting']}".strip() if best else None,
                    "best_seconds_per_step": best["seconds_per_step"] if best else None,
                    "explicit_stable": explicit["stable"] if explicit else None})
    return out


# --------------------------------------------------------------------------- writing
def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "" if not math.isfinite(v) else repr(v)
    return str(v)


def to_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in COLUMNS])
    return buf.getvalue()


def _g(v: Any, spec: str = ".3g") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "**no**"
    if isinstance(v, (int, float)):
        return format(v, spec)
    return str(v)


def _md_table(header: Sequence[str], lines: Iterable[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(line) + " |" for line in lines]
    return out


def to_markdown(result: Mapping[str, Any]) -> str:
    rows = result["rows"]
    grid = result["grid"]
    md = ["# flame bench trade", "",
          f"{len(rows)} rows, {result['wall_seconds']:.1f} s. Columns of `trade.csv`: "
          + ", ".join(f"`{c}`" for c in COLUMNS) + ".", ""]
    thermal = [r for r in rows if r["section"] == "thermal"]
    if thermal:
        md += ["## Thermal solvers on frozen flames", "",
               f"Heat step only, {grid['t_end']:g} s simulated per run; `error`: max |T - T_direct| (K) at the "
               "same dt; `vs exact`: max |T - exp(-t L/dt) T0| (K); `time err`: the direct solve's own "
               "distance from exact (backward Euler's time-discretisation error). Explicit runs with "
               "dt*lambda_max > 2 are unstable and not reported.", "",
               "### Cheapest choice as accurate as backward Euler", "",
               f"Error from the exact solution within {AS_ACCURATE:g} times backward Euler's own time error.", ""]
        md += _md_table(["snapshot", "initial", "k", "dt", "dt λmax", "time err (K)", "cheapest", "ms/step",
                         "explicit stable"],
                        ([b["snapshot"], b["initial"], _g(b["k"]), _g(b["dt"]), _g(b["dt_lambda_max"]),
                          _g(b["time_error"]), b["best"] or "—",
                          _g(None if b["best_seconds_per_step"] is None else 1e3 * b["best_seconds_per_step"]),
                          _g(b["explicit_stable"])] for b in cheapest_as_accurate(rows)))
        md += ["", "### Every run", ""]
        md += _md_table(["snapshot", "initial", "k", "dt", "steps", "choice", "setting", "stable", "ms/step",
                         "iters/step", "error (K)", "vs exact (K)", "time err (K)", "dt λmax"],
                        ([r["snapshot"], r["initial"], _g(r["k"]), _g(r["dt"]), _g(r["steps"], "d"), r["choice"],
                          r["setting"] or "", _g(r["stable"]), _g(1e3 * r["seconds_per_step"]),
                          _g(r["iterations_per_step"]), _g(r["error"]), _g(r["error_vs_exact"]), _g(r["time_error"]),
                          _g(r["dt_lambda_max"])] for r in thermal))
    pbf = [r for r in rows if r["section"] == "pbf"]
    if pbf:
        md += ["", "## PBF iterations", "",
               "Running `thesis` flames; density error = mean |C| after the last iteration, averaged over "
               "the measured steps.", ""]
        md += _md_table(["relaxation", "iterations", "density error", "ms/step", "note"],
                        ([r["choice"], str(r["iterations_per_step"]), _g(r["error"], ".4f"),
                          _g(1e3 * r["seconds_per_step"]), r["note"] or ""] for r in pbf))
    nbr = [r for r in rows if r["section"] == "neighbours"]
    if nbr:
        md += ["", "## Neighbour search", ""]
        md += _md_table(["plugin", "ms/step (neighbour stage)", "identical", "note"],
                        ([r["choice"], _g(1e3 * r["seconds_per_step"]), _g(r["stable"]), r["note"] or ""] for r in nbr))
    ren = [r for r in rows if r["section"] == "render"]
    if ren:
        md += ["", "## Renderers", ""]
        md += _md_table(["renderer", "size", "ms/frame", "error %", "note"],
                        ([r["choice"], r["setting"] or "", _g(None if r["seconds_per_step"] is None else 1e3 * r["seconds_per_step"]),
                          _g(r["error"]), r["note"] or ""] for r in ren))
    return "\n".join(md) + "\n"


def write_outputs(result: Mapping[str, Any], out_dir: str | Path) -> dict[str, str]:
    """Write ``trade.csv``, ``trade.md`` and, where matplotlib is installed (the ``plots``
    extra), ``trade.png`` into ``out_dir`` (created if missing), each atomically; returns
    their paths."""
    from ..io import atomic_path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {"csv": out / "trade.csv", "markdown": out / "trade.md"}
    with atomic_path(files["csv"]) as tmp:
        tmp.write_text(to_csv(result["rows"]), encoding="utf-8")
    with atomic_path(files["markdown"]) as tmp:
        tmp.write_text(to_markdown(result), encoding="utf-8")
    if trade_plot.available():
        files["png"] = out / "trade.png"
        with atomic_path(files["png"]) as tmp:
            trade_plot.save_png(result, tmp)
    return {k: str(v) for k, v in files.items()}


def format_summary(result: Mapping[str, Any], files: Mapping[str, str] | None = None) -> str:
    """What ``bench trade`` prints: the cheapest choice as accurate as backward Euler for each
    thermal problem, then PBF, neighbours and renderers."""
    rows = result["rows"]
    lines = []
    best = cheapest_as_accurate(rows)
    if best:
        lines.append(f"{'snapshot':<8} {'initial':<7} {'k':>5} {'dt':>7} {'time err K':>10}  "
                     f"{'cheapest as accurate':<20} {'ms/step':>8}  explicit")
        for b in best:
            lines.append(f"{b['snapshot']:<8} {b['initial']:<7} {b['k']:>5g} {b['dt']:>7g} {_g(b['time_error']):>10}  "
                         f"{(b['best'] or '-'):<20} {_g(None if b['best_seconds_per_step'] is None else 1e3 * b['best_seconds_per_step']):>8}  "
                         f"{'stable' if b['explicit_stable'] else 'UNSTABLE'}")
    for r in rows:
        if r["section"] == "pbf":
            lines.append(f"pbf {r['choice']:<16} {r['setting']:<14} density error {_g(r['error'], '.4f')}  "
                         f"{1e3 * r['seconds_per_step']:.2f} ms/step")
        elif r["section"] == "neighbours":
            lines.append(f"neighbours {r['choice']:<8} {1e3 * r['seconds_per_step']:.2f} ms/step  "
                         f"{'identical' if r['stable'] else 'DIFFERS'}")
        elif r["section"] == "render":
            ms = None if r["seconds_per_step"] is None else 1e3 * r["seconds_per_step"]
            lines.append(f"render {r['choice']:<9} {r['setting'] or '':<16} {_g(ms)} ms/frame  error {_g(r['error'])} %"
                         + (f"  {r['note']}" if not r["stable"] else ""))
    lines.append(f"{len(rows)} rows in {result['wall_seconds']:.1f} s")
    if files:
        lines.append("wrote " + ", ".join(files.values()))
    return "\n".join(lines)
