"""Speed benchmarks (``flame bench speed``): particle-steps per second with the time split
by stage, the median of several repeats after warm-up.

Cases:
- ``default``: the ``thesis`` preset's scene (fixed physical values, so the figure stays
  comparable as mappers change).
- ``large``: the same flame scaled to about N live particles by enlarging the emitter with
  n ~ R^2 (eq. 2.48) and the domain to fit.
- ``dambreak``: PBF only; a cube of N particles at rest spacing in a box, support radius
  twice the spacing (about 33 neighbours), 4 constraint iterations, neighbour search every
  step (the particles stored in the search's cell order first, as the solver stores them);
  no heat, XSPH or vorticity.  The same work as the Taichi peer in shared/peers, which
  :func:`run_peer` runs beside it (when ``taichi`` is installed) for the ratio.

Memory: :func:`run_measured` runs a case in a fresh process and reports its peak resident
memory, and the bytes per particle above what the same case needs at a tiny size (the
interpreter, the libraries and the compiled kernels).  :func:`run_scale` does so for a list
of particle counts (``flame bench scale``).  Timings are never asserted by tests; compare
figures only within one run (docs/speed.md).
"""
from __future__ import annotations

import math
import statistics
import time
from typing import Any

import numba as nb
import numpy as np

from ..sph import pbf
from ..sph.kernels import poly6

DEFAULT_LIVE = 1250  # live particles of the default flame (measured; README)


def run_speed(case: str, *, particles: int | None = None, iterations: int | None = None,
              steps: int | None = None, repeats: int = 3, threads: int | None = None,
              preroll: int | None = None) -> dict[str, Any]:
    if repeats < 1:
        from ..config.params import BadInput

        raise BadInput(f"--repeats {repeats}: must be at least 1")
    if case == "dambreak":
        return _dambreak(particles or DAMBREAK_DEFAULT, iterations or 4, steps or 10, repeats, threads)
    return _flame(case, particles, iterations, steps, repeats, threads, preroll)


DAMBREAK_DEFAULT = 80_000
LARGE_DEFAULT = 100_000


def check_memory(case: str, particles: int | None, max_memory: int | None = None) -> dict:
    """Refuse (``BadInput``, naming ``--particles``) a case whose estimated memory does not fit,
    before anything is allocated (:mod:`flamecli.runs.limits`)."""
    from ..runs import limits

    if case == "dambreak":
        n = particles or DAMBREAK_DEFAULT
        return limits.check(n, 33.0, f"--particles {n}", max_memory)  # about 33 neighbours (see above)
    scene, _, preroll = _flame_scene(case, particles, None)
    params = scene.resolve().params
    driver = f"--particles {particles}" if particles else None
    return limits.check_flame(params, preroll * params["dt"], max_memory, driver)


def _flame_scene(case, particles, iterations):
    """The scene of the ``default`` or ``large`` case, its timed steps' default and its pre-roll."""
    from ..config.params import BadInput
    from ..config.presets import load_preset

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
    from ..plugins import registry
    from ..config.scene import full_space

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


def _flame(case, particles, iterations, steps, repeats, threads, preroll=None) -> dict[str, Any]:
    from ..solver import Simulation

    scene, default_steps, default_preroll = _flame_scene(case, particles, iterations)
    preroll = default_preroll if preroll is None else preroll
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
    from ..plugins import registry
    from ..warmup import set_threads

    threads = set_threads(threads)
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
    pairs = pbf.PairBuffers()
    scorr_w = poly6((0.2 * h) ** 2, h)

    def step(stages):
        t0 = time.perf_counter()
        _predict_box(x, v, pts, dt, 9.8, lo, hi)
        t1 = time.perf_counter()
        order = search.cell_order(pts, h, n)  # stored in the search's cell order, as the solver does
        x[:], v[:], pts[:] = x[order], v[order], pts[order]
        nbrs = search.find(pts, h, n)
        t2 = time.perf_counter()
        for _ in range(iterations):
            w, gs = pairs.take(len(nbrs.indices))  # the lambda pass's weights, reused by the delta pass
            pbf.constraint_lambda_pairs(pts, n, nbrs.offsets, nbrs.indices, mass, psi, h, rho0, eps, rho, lam,
                                        c, False, w, gs)
            pbf.constraint_delta_pairs(pts, n, nbrs.offsets, nbrs.indices, mass, psi, rho0, lam, 1.0,
                                       0.0, scorr_w, w, gs, dp)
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


# --------------------------------------------------------------------------- memory, isolated runs
def _rss_bytes() -> int:
    """This process's resident memory now (Linux /proc; 0 where unreadable)."""
    try:
        with open("/proc/self/statm") as fh:
            import os

            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _peak_rss_bytes() -> int:
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024  # kB on Linux


TINY = {"default": None, "large": 2000, "dambreak": 1000}  # the warm-up size of each case


def _measured_job(job: dict) -> dict:
    """In a fresh process: the case once at a tiny size (compiles or loads every kernel), then
    the case itself; its memory is the peak above what the tiny run left resident."""
    case, kwargs = job["case"], job["kwargs"]
    tiny = dict(kwargs, particles=TINY[case], steps=1, repeats=1)
    if case != "dambreak":
        tiny["preroll"] = min(10, kwargs.get("preroll") or 10)
    run_speed(case, **tiny)
    base = _rss_bytes()
    result = run_speed(case, **kwargs)
    peak = _peak_rss_bytes()
    live = result["particles"]
    result["memory"] = {"peak_bytes": peak, "baseline_bytes": base,
                        "bytes_per_particle": (peak - base) / live if live else None}
    return result


def run_measured(case: str, **kwargs) -> dict[str, Any]:
    """:func:`run_speed` in a fresh (spawned) process, with its memory: ``memory.peak_bytes``
    (peak resident), ``memory.baseline_bytes`` (resident after the same case at a tiny size)
    and ``memory.bytes_per_particle`` (their difference over the particles)."""
    return _spawned(_measured_job, {"case": case, "kwargs": kwargs})


def _spawned(fn, job):
    import concurrent.futures as cf
    import multiprocessing as mp

    from ..runs.parallel import ignore_interrupts, stop

    with cf.ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=ignore_interrupts) as pool:
        try:
            return pool.submit(fn, job).result()
        except BaseException:
            stop(pool)
            raise


SCALE_SIZES = (10_000, 30_000, 100_000, 300_000, 1_000_000)


def run_scale(sizes=SCALE_SIZES, *, case: str = "large", steps: int = 3, threads: int | None = None,
              preroll: int | None = None, progress=None) -> dict[str, Any]:
    """Particle-steps per second and peak memory at each size, each in a fresh process, so
    that the cost per particle can be read off as N grows (``flame bench scale``)."""
    rows = []
    for n in sizes:
        kwargs = dict(particles=int(n), steps=steps, repeats=1, threads=threads)
        if case != "dambreak":
            kwargs["preroll"] = preroll
        r = run_measured(case, **kwargs)
        rows.append({"target": int(n), "particles": r["particles"],
                     "particle_steps_per_second": r["particle_steps_per_second"],
                     "ns_per_particle_step": 1e9 / r["particle_steps_per_second"],
                     "ms_per_step": 1e3 / r["steps_per_second"],
                     "stage_seconds_per_step": r["stage_seconds_per_step"],
                     "peak_bytes": r["memory"]["peak_bytes"],
                     "bytes_per_particle": r["memory"]["bytes_per_particle"],
                     "threads": r["threads"]})
        if progress:
            progress(rows[-1])
    return {"case": case, "steps": steps, "sizes": rows}


# --------------------------------------------------------------------------- the Taichi peer
def peer_script() -> "Path | None":
    """``peers/taichi_pbf3d.py`` of the shared folder beside the repository (or
    ``$FLAMECLI_PEERS``), if present."""
    import os
    from pathlib import Path

    here = Path(__file__).resolve().parents[2]  # the repository
    for folder in (os.environ.get("FLAMECLI_PEERS"), here.parent / "shared" / "peers", here / "peers"):
        if folder and (Path(folder) / "taichi_pbf3d.py").is_file():
            return Path(folder) / "taichi_pbf3d.py"
    return None


def run_peer(particles: int, steps: int = 12, threads: int | None = None, python: str | None = None,
             timeout: float = 600.0) -> dict[str, Any]:
    """Taichi's PBF dam break (the shared peer script) on the same lattice as ``dambreak``:
    its JSON line (``psps`` its particle-steps per second), or ``{"skipped": reason}`` when
    the script or ``taichi`` is missing.  ``python``: an interpreter that has taichi (default
    this one)."""
    import json
    import subprocess
    import sys

    script = peer_script()
    if script is None:
        return {"skipped": "no peer script (shared/peers/taichi_pbf3d.py; or set FLAMECLI_PEERS)"}
    exe = python or sys.executable
    side = max(2, round(particles ** (1 / 3)))
    threads = threads or nb.config.NUMBA_NUM_THREADS
    try:
        found = subprocess.run([exe, "-c", "import importlib.util, sys; "
                                "sys.exit(importlib.util.find_spec('taichi') is None)"],
                               capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return {"skipped": f"{exe}: {exc}"}
    if found.returncode != 0:
        return {"skipped": f"taichi is not installed for {exe} (pip install taichi==1.7.4, "
                           f"or --peer-python PATH)"}
    try:
        proc = subprocess.run([exe, str(script), str(side), str(steps), str(threads)], capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"skipped": f"the peer ran past {timeout:g} s"}
    line = next((l for l in proc.stdout.splitlines()[::-1] if l.startswith("{")), None)
    if proc.returncode != 0 or line is None:
        tail = (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
        return {"skipped": f"the peer failed: {tail}"}
    return json.loads(line)
