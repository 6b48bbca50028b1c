"""PLY particles: ``particles_NNNNN.ply`` per frame, binary little-endian, one ``vertex``
element per live particle with float32 properties ``x y z`` (m, y up), ``vx vy vz`` (m/s),
``temperature`` (K) and ``density`` (the particle's SPH density, kg/m^3).  Blender, Houdini
and most point-cloud tools read it; no faces are written.
"""
from __future__ import annotations

import numpy as np

from . import ExportContext, Exporter, frame_name

PROPERTIES = ("x", "y", "z", "vx", "vy", "vz", "temperature", "density")


def particle_array(sim) -> np.ndarray:
    """A structured array of the live particles (a state without velocities gets zeros)."""
    state = sim.state
    x = np.asarray(state.x, dtype=np.float64).reshape(-1, 3)
    n = len(x)
    v = getattr(state, "v", None)
    v = np.zeros((n, 3)) if v is None else np.asarray(v, dtype=np.float64).reshape(-1, 3)
    rho = getattr(state, "rho", None)
    rho = np.zeros(n) if rho is None else np.asarray(rho, dtype=np.float64).reshape(-1)
    out = np.empty(n, dtype=[(p, "<f4") for p in PROPERTIES])
    for a, p in enumerate("xyz"):
        out[p] = x[:, a]
        out["v" + p] = v[:, a]
    out["temperature"] = np.asarray(state.T, dtype=np.float64).reshape(-1)
    out["density"] = rho
    return out


def write_ply(path, particles: np.ndarray, comments: list[str] | None = None):
    """Write a vertex-only PLY atomically (temporary name, then rename)."""
    from plyfile import PlyData, PlyElement

    from ..render.output import atomic_write

    element = PlyElement.describe(particles, "vertex")
    data = PlyData([element], text=False, byte_order="<", comments=list(comments or []))
    return atomic_write(path, data.write)


class PlyExporter(Exporter):
    """``--export ply``: the particles behind each frame, written as it is simulated."""

    name = "ply"

    def particles(self, index: int, frame_meta: dict, sim, context: ExportContext) -> list[dict]:
        name = frame_name("particles", index, "ply")
        particles = particle_array(sim)
        rest = (getattr(sim, "params", None) or {}).get("rest_density")
        write_ply(context.out / name, particles,
                  [f"flamecli step {frame_meta.get('step')} simulated time {frame_meta.get('sim_time')} s",
                   "units: m, m/s, K, kg/m^3; y up" + (f"; rest density {rest}" if rest else "")])
        return [{"file": name, "format": "ply", "channels": list(PROPERTIES), "particles": int(len(particles))}]
