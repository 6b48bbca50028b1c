"""The ``thermal`` section of ``flame bench trade`` (:mod:`.trade`): every thermal solver on
frozen particle snapshots of real flames, against a direct solve and the exact solution of
the semi-discrete system (eqs. 2.39-2.46)."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .trade_grid import AMG_RTOL, Grid, max_abs, new_row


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


# --------------------------------------------------------------------------- solving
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
                    time_error = max_abs(T_ref, exact)
                    rows.append(new_row(**base, choice="direct", setting="splu", stable=True, seconds_per_step=secs,
                                        iterations_per_step=1.0, error=0.0, error_unit="K", error_vs_exact=time_error,
                                        time_error=time_error, note="the reference: backward Euler solved exactly"))
                    for name, setting, solver in choices:
                        T, secs, its, dlm = _integrate(solver, problem, T_init, steps, grid.repeats)
                        stable = bool(np.isfinite(T).all()) and (dlm is None or dlm <= 2.0)
                        row = new_row(**base, choice=name, setting=setting, stable=stable, seconds_per_step=secs,
                                      iterations_per_step=its, error_unit="K", time_error=time_error)
                        if stable:
                            row.update(error=max_abs(T, T_ref), error_vs_exact=max_abs(T, exact))
                        else:
                            row["note"] = (f"unstable: dt*lambda_max = {dlm:.3g} > 2" if dlm is not None
                                           else "unstable: non-finite temperatures")
                        rows.append(row)
    return rows
