"""Speed benchmarks (``flame bench speed``): particle-steps per second with the time split
by stage, the median of several repeats after warm-up.

Cases:
- ``default``: the ``thesis`` preset's scene (fixed physical values, so the figure stays
  comparable as mappers change).
- ``large``: the same flame scaled to about N live particles by enlarging the emitter with
  n ~ R^2 (eq. 2.48) and the domain to fit.
- ``dambreak``: PBF only; a cube of N particles at rest spacing in a box, support radius
  twice the spacing (about 33 neighbours), 4 constraint iterations, neighbour search every
  step; no heat, XSPH or vorticity.  The same work as the Taichi peer in shared/peers.
"""
from __future__ import annotations

import math
import statistics
import time
from typing import Any

import numba as nb
import numpy as np

from . import pbf
from .kernels import poly6

DEFAULT_LIVE = 1250  # live particles of the default flame (measured; README)


def run_speed(case: str, *, particles: int | None = None, iterations: int | None = None,
              steps: int | None = None, repeats: int = 3, threads: int | None = None) -> dict[str, Any]:
    if repeats < 1:
        from .params import BadInput

        raise BadInput(f"--repeats {repeats}: must be at least 1")
    if case == "dambreak":
        return _dambreak(particles or DAMBREAK_DEFAULT, iterations or 4, steps or 10, repeats, threads)
    return _flame(case, particles, iterations, steps, repeats, threads)


DAMBREAK_DEFAULT = 80_000
LARGE_DEFAULT = 100_000


def check_memory(case: str, particles: int | None, max_memory: int | None = None) -> dict:
    """Refuse (``BadInput``, naming ``--particles``) a case whose estimated memory does not fit,
    before anything is allocated (:mod:`flamecli.limits`)."""
    from . import limits

    if case == "dambreak":
        n = particles or DAMBREAK_DEFAULT
        return limits.check(n, 33.0, f"--particles {n}", max_memory)  # about 33 neighbours (see above)
    scene, _, preroll = _flame_scene(case, particles, None)
    params = scene.resolve().params
    driver = f"--particles {particles}" if particles else None
    return limits.check_flame(params, preroll * params["dt"], max_memory, driver)


def _flame_scene(case, particles, iterations):
    """The scene of the ``default`` or ``large`` case, its timed steps' default and its pre-roll."""
    from .params import BadInput
    from .presets import load_preset

    scene = load_preset("thesis")
    overrides: dict[str, Any] = {}
    if iterations is not None:
        overrides["pbf_iterations"] = iterations
    if case != "large":
        return scene.with_changes(overrides=overrides), 200, 150
    target = particles or LARGE_DEFAULT
    resolved = scene.resolve()
    f = target / DEFAULT_LIVE
    radius = resolved["emitter_radius"] * math.sqrt(f)  # eq. 2.48: n ~ R^2
    domain = max(10.0, 5.0 * radius)
    from .plugins import registry
    from .scene import full_space

    decl = full_space(registry())
    for key, value in (("emitter_radius", radius), ("domain_size", domain),
                       ("emission_rate", resolved["emission_rate"] * f)):
        if not decl[key].in_range(value):
            r0, rate0 = resolved["emitter_radius"], resolved["emission_rate"]
            f_most = min((decl["emitter_radius"].high / r0) ** 2, (decl["domain_size"].high / (5.0 * r0)) ** 2,
                         decl["emission_rate"].high / rate0)
            most = int(DEFAULT_LIVE * f_most)
            raise BadInput(f"--particles {target}: the large case scales the emitter with sqrt(particles) "
                           f"(eq. 2.48), and {key} = {value:g} would leave its declared range "
                           f"{decl[key].range_text()}; at most about {most:,} particles")
    overrides.update(emitter_radius=radius, emission_rate=resolved["emission_rate"] * f, domain_size=domain)
    return scene.with_changes(overrides=overrides), 10, 90


def _flame(case, particles, iterations, steps, repeats, threads) -> dict[str, Any]:
    from .solver import Simulation

    scene, default_steps, preroll = _flame_scene(case, particles, iterations)
    steps = steps or default_steps
    sim = Simulation(scene, threads=threads)
    sim.run(preroll)
    per_repeat = []
    for _ in range(repeats):
        before = {k: v for k, v in sim.stats.stage_seconds.items()}
        wall0, ps0 = sim.stats.wall_seconds, sim.stats.particle_steps
        sim.run(steps)
        wall = sim.stats.wall_seconds - wall0
        per_repeat.append({
            "wall": wall,
            "particles": (sim.stats.particle_steps - ps0) / steps,
            "stages": {k: (sim.stats.stage_seconds[k] - before[k]) / steps for k in sim.stages_run},
        })
    return _summarise(per_repeat, steps, sim.threads, {"preroll_steps": preroll, "compile_seconds": sim.compile_seconds})


def _summarise(per_repeat, steps, threads, extra) -> dict[str, Any]:
    walls = [r["wall"] for r in per_repeat]
    median = statistics.median(walls)
    pick = per_repeat[walls.index(sorted(walls)[len(walls) // 2])]
    particles = statistics.mean(r["particles"] for r in per_repeat)
    return {
        "particles": particles,
        "steps": steps,
        "repeats": len(per_repeat),
        "steps_per_second": steps / median,
        "particle_steps_per_second": particles * steps / median,
        "seconds_per_step_all_repeats": [w / steps for w in walls],
        "stage_seconds_per_step": pick["stages"],
        "threads": threads,
        **extra,
    }


# --------------------------------------------------------------------------- dam break
@nb.njit(cache=True, parallel=True)
def _predict_box(x, v, pts, dt, g, lo, hi):
    for i in nb.prange(x.shape[0]):
        v[i, 1] -= dt * g
        for a in range(3):
            p = x[i, a] + dt * v[i, a]
            pts[i, a] = min(max(p, lo[a]), hi[a])


@nb.njit(cache=True, parallel=True)
def _apply_box(pts, n, dp, lo, hi):
    for i in nb.prange(n):
        for a in range(3):
            pts[i, a] = min(max(pts[i, a] + dp[i, a], lo[a]), hi[a])


def _dambreak(n_target: int, iterations: int, steps: int, repeats: int, threads: int | None,
              support_factor: float = 2.0):
    from .plugins import registry
    from .solver import _set_threads

    threads = _set_threads(threads)
    side = max(2, round(n_target ** (1 / 3)))
    spacing = 0.05
    h = support_factor * spacing
    rest_density = 1000.0
    mass = rest_density * spacing ** 3
    ticks = (np.arange(side) + 0.5) * spacing
    gx, gy, gz = np.meshgrid(ticks, ticks, ticks, indexing="ij")
    x = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    n = len(x)
    L = side * spacing
    lo = np.zeros(3)
    hi = np.array([2.0 * L + 2 * spacing, 1.5 * L + 2 * spacing, L + 2 * spacing])
    v = np.zeros_like(x)
    pts = np.empty_like(x)
    lam, c, dp = np.empty(n), np.empty(n), np.empty((n, 3))
    rho = np.empty(n)
    psi = np.zeros(0)
    # rest density as the lattice itself sees it, so the block starts at C = 0
    search = registry().create("neighbours", "grid")
    nb0 = search.find(x, h, n)
    pbf.density(x, n, nb0.offsets, nb0.indices, mass, psi, h, rho)
    rho0 = float(rho.max())
    dt = 0.004
    eps = 1e-6

    def step(stages):
        t0 = time.perf_counter()
        _predict_box(x, v, pts, dt, 9.8, lo, hi)
        t1 = time.perf_counter()
        nbrs = search.find(pts, h, n)
        t2 = time.perf_counter()
        for _ in range(iterations):
            pbf.constraint_lambda(pts, n, nbrs.offsets, nbrs.indices, mass, psi, h, rho0, eps, rho, lam, c)
            pbf.constraint_delta(pts, n, nbrs.offsets, nbrs.indices, mass, psi, h, rho0, lam, 1.0,
                                 0.0, poly6((0.2 * h) ** 2, h), dp)
            _apply_box(pts, n, dp, lo, hi)
        t3 = time.perf_counter()
        pbf.velocity_update(x, v, pts, dt)
        t4 = time.perf_counter()
        for k, s in (("predict", t1 - t0), ("neighbours", t2 - t1), ("density_constraint", t3 - t2),
                     ("velocity_update", t4 - t3)):
            stages[k] = stages.get(k, 0.0) + s
        return t4 - t0

    warm: dict[str, float] = {}
    for _ in range(3):
        step(warm)
    per_repeat = []
    for _ in range(repeats):
        stages: dict[str, float] = {}
        wall = sum(step(stages) for _ in range(steps))
        per_repeat.append({"wall": wall, "particles": n, "stages": {k: s / steps for k, s in stages.items()}})
    mean_nbrs = float(np.diff(search.find(x, h, n).offsets).mean())
    return _summarise(per_repeat, steps, threads, {"pbf_iterations": iterations,
                                                   "mean_neighbours": mean_nbrs})
