"""What a run reports: its counters (:class:`RunStats`, kept by the solver as it steps) and the
summary dictionary built from them and the final state (:func:`report`)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from .sph import pbf


@dataclass
class RunStats:
    steps: int = 0
    emitted: int = 0
    deleted_cooled: int = 0
    deleted_walls: int = 0
    t_min: float = math.inf
    t_max: float = -math.inf
    stage_seconds: dict[str, float] = field(default_factory=dict)  # the solver's STAGES, each from 0
    wall_seconds: float = 0.0
    particle_steps: int = 0
    heat_iterations: int = 0
    last_heat_iterations: int = 0
    last_heat_residual: float = 0.0
    dt_lambda_max: float | None = None
    density_error: list[float] = field(default_factory=list)  # mean |C| after each iteration, last step
    cfl_max: float = 0.0  # the largest max |v| dt / h of any step (the time-step bound's measure)
    heat_unconverged: int = 0  # heat solves that stopped at maxiter above their tolerance


def report(sim) -> dict[str, Any]:
    """The summary of ``sim`` (a :class:`~flamecli.solver.Simulation`) so far."""
    st = sim.stats
    finite = bool(pbf.all_finite(sim.state.x) and pbf.all_finite(sim.state.v)
                  and pbf.all_finite(sim.state.T))
    return {
        "particles": int(sim.state.n),
        "steps": st.steps,
        "simulated_seconds": sim.time,
        "wall_seconds": st.wall_seconds,
        "compile_seconds": sim.compile_seconds,
        "steps_per_second": st.steps / st.wall_seconds if st.wall_seconds > 0 else None,
        "particle_steps_per_second": st.particle_steps / st.wall_seconds if st.wall_seconds > 0 else None,
        "finite": finite,
        "temperature": {"min": st.t_min if st.steps and math.isfinite(st.t_min) else None,
                        "max": st.t_max if st.steps and math.isfinite(st.t_max) else None},
        "size": sim.size(),
        "emitted": st.emitted,
        "deleted": {"cooled": st.deleted_cooled, "walls": st.deleted_walls},
        "stages_run": sim.stages_run,
        "stage_seconds": {k: v for k, v in st.stage_seconds.items() if sim.enabled[k]},
        "heat": {"solver": sim.thermal.name, "iterations_total": st.heat_iterations,
                 "last_iterations": st.last_heat_iterations, "last_residual": st.last_heat_residual,
                 "dt_lambda_max": st.dt_lambda_max, "converged": st.heat_unconverged == 0,
                 "unconverged_solves": st.heat_unconverged},
        "density_error": st.density_error,
        "cfl_max": st.cfl_max,
        "threads": sim.threads,
        "seed": sim.scene.seed,
        "plugins": dict(sim.scene.plugins),
        "support_radius": sim.h,
        "boundary_particles": int(len(sim.boundary)),
        "warnings": list(sim.resolved.warnings),
        **{o.name: o.report() for o in sim.observers},
    }
