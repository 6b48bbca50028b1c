"""Resource bounds checked before a run: the live particle count a scene implies, the memory
that needs, and the memory this machine (or ``--max-memory``) allows.

The estimate is deliberately simple and errs high.  Live particles: the emission rate times a
particle's lifetime (cooling from T0 to T_min), never more than the rate times the run's
simulated seconds.  Memory per particle: its own arrays (state, predicted positions, PBF and
vorticity work arrays: about 600 bytes) plus, per neighbour, the neighbour list, the heat
matrix's entries and the kernel weights the PBF and velocity stages keep per pair
(:class:`flamecli.sph.pbf.PairBuffers`, 16 bytes, and 8 more for the distances the heat
assembly reads, and a quarter for growth): about 54 bytes.  Neighbours: ``n_max`` at rest density, times the square
root of how much denser than rest the emitter packs particles (rate / (pi R^2 * mean emission
speed)); measured: 135 most (32 mean) at the default 30,000/s and 850 most (48 mean) at
10^6/s, where this gives 121 and 698; 3 steps at 10^8/s took 20 GB (the estimate: 67 GB).
A run that would need more than the limit is refused (exit 2) with the estimate and the
parameter that drives it.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

from ..config.params import BadInput

BASE_BYTES = 400 * 2 ** 20  # the interpreter, numba, numpy, scipy and compiled kernels
PARTICLE_BYTES = 600
NEIGHBOUR_BYTES = 54
BOUNDARY_BYTES = 100  # a floor particle: its position twice (the lattice, the predicted points), psi, the grid


def available_memory() -> int:
    """Bytes this process may still use: MemAvailable, lowered by a cgroup limit if any."""
    limit = math.inf
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    limit = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    for path, used_path in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                            ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                             "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            text = open(path).read().strip()
            if text != "max" and int(text) < 2 ** 60:
                used = int(open(used_path).read().strip())
                limit = min(limit, int(text) - used)
                break
        except (OSError, ValueError):
            continue
    if not math.isfinite(limit):
        try:
            import os

            limit = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            limit = 2 ** 40
    return int(limit)


def flame_particles(params: Mapping[str, Any], seconds: float) -> float:
    """Live particles a flame reaches within ``seconds`` of simulated time (an upper bound:
    walls and heat diffusion only remove particles sooner)."""
    rate = float(params["emission_rate"])
    cooling = float(params["cooling_rate"])
    life = (params["emit_temperature"] - params["burnout_temperature"]) / cooling if cooling > 0 else math.inf
    warm_up = 5 * params["dt"]  # the kernels' warm-up steps a throwaway copy of the flame
    return rate * min(life, max(seconds, 0.0) + warm_up)


def neighbours(params: Mapping[str, Any]) -> float:
    """Neighbours per particle: ``n_max`` at rest, more where the emitter packs particles
    denser than rest (the square root of the ratio, which follows the most neighbours measured)."""
    rate = float(params["emission_rate"])
    area = math.pi * float(params["emitter_radius"]) ** 2
    speed = max(0.75 * float(params["emit_speed"]), 1.0)  # mean of v0 (1 - r^2 / 2 R^2) over the disc
    packed = rate / (area * speed)  # particles per m^3 at the emitter
    at_rest = float(params["rest_density"]) / float(params["particle_mass"])
    return float(params["n_max"]) * max(1.0, math.sqrt(packed / at_rest))


def floor_particles(params: Mapping[str, Any]) -> float:
    """The floor's boundary particles (solver ``_build_floor``): a square lattice at the rest
    spacing over the emitter and a margin of 4 h."""
    if not params.get("floor", True):
        return 0.0
    from ..sph.kernels import rest_spacing, support_radius

    h = support_radius(params["particle_mass"], params["rest_density"], params["n_max"])
    spacing = rest_spacing(params["particle_mass"], params["rest_density"])
    side = 2.0 * math.ceil((params["emitter_radius"] + 4.0 * h) / spacing) + 1.0
    return side * side


def estimate(particles: float, neighbours_each: float, boundary: float = 0.0) -> int:
    per = PARTICLE_BYTES + NEIGHBOUR_BYTES * min(neighbours_each, max(particles, 1.0))
    return int(BASE_BYTES + particles * per + boundary * BOUNDARY_BYTES)


def check(particles: float, neighbours_each: float, driver: str, max_memory: int | None = None,
          boundary: float = 0.0) -> dict:
    """Refuse (:class:`BadInput`) a run whose estimate exceeds ``max_memory`` or what the
    machine has available, whichever is less; ``driver`` names the parameter that sets the
    count."""
    need = estimate(particles, neighbours_each, boundary)
    available = available_memory()
    limit = available if max_memory is None else min(int(max_memory), available)  # never above the machine's
    where = "--max-memory" if limit != available else "the memory available on this machine"
    if BASE_BYTES > limit:
        raise BadInput(f"{where} ({_size(limit)}) is below what flamecli itself needs (about "
                       f"{_size(BASE_BYTES)} before any particle)")
    if boundary * BOUNDARY_BYTES > limit / 2:
        raise BadInput(f"the floor: {boundary:,.0f} boundary particles (emitter_radius and margin over the "
                       f"rest spacing particle_mass / rest_density) need an estimated "
                       f"{_size(boundary * BOUNDARY_BYTES)}, more than half of {where} ({_size(limit)}); "
                       "lower emitter_radius (or domain_size, which scales it), raise particle_mass, "
                       "or set floor=false")
    if need > limit:
        raise BadInput(f"{driver}: about {particles:,.0f} live particles with about "
                       f"{min(neighbours_each, max(particles, 1.0)):,.0f} neighbours each need an estimated "
                       f"{_size(need)}, more than {where} ({_size(limit)}); lower {driver.split(' ')[0]}")
    return {"particles": particles, "bytes": need, "limit_bytes": limit}


def check_flame(params: Mapping[str, Any], seconds: float, max_memory: int | None = None,
                driver: str | None = None) -> dict:
    """:func:`check` for a flame run of ``seconds`` simulated seconds."""
    n = flame_particles(params, seconds)
    if driver is None:
        F = float(params.get("resolution", 1.0))
        given = params["emission_rate"] / F  # as set: explicit values are at resolution 1
        driver = f"emission_rate = {given:g} 1/s" + (f" (x {F:g} at resolution {F:g})" if F != 1 else "")
        if params["cooling_rate"] <= 0:
            driver += " with cooling_rate = 0 (particles never burn out)"
    return check(n, neighbours(params), driver, max_memory, floor_particles(params))


def _size(n: float) -> str:
    for unit, scale in (("TB", 2 ** 40), ("GB", 2 ** 30), ("MB", 2 ** 20)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n / 2 ** 10:.0f} kB"

