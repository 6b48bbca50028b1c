"""Hashes of a run's trajectory, to check that a change keeps results bit-identical.

    python scripts/trajectory_hash.py [STEPS] [PRESET ...]

runs each preset (default: ``default`` and ``thesis``) for STEPS steps (default 300) at seed 0
on one thread and prints a SHA-256 of the live particles' positions, velocities, temperatures
and densities after every step.  Run it before and after a change: equal hashes mean the
change moved no bit of the trajectory.  (Not a test: the hashes change whenever the physics
does on purpose.)
"""
from __future__ import annotations

import hashlib
import sys


def trajectory_hash(preset: str, steps: int) -> tuple[str, int]:
    from flamecli.config.presets import load_preset
    from flamecli.solver import Simulation
    from flamecli.sph import jit

    sim = Simulation(load_preset(preset).with_changes(seed=0), threads=1, dispatch=jit.SERIAL)
    digest = hashlib.sha256()

    def record(s):
        st = s.state
        for arr in (st.x, st.v, st.T, st.rho):
            digest.update(arr[: st.n].tobytes())

    sim.run(steps, callback=record)
    return digest.hexdigest(), sim.state.n


def main(argv: list[str]) -> None:
    steps = int(argv[0]) if argv else 300
    presets = argv[1:] or ["default", "thesis"]
    for preset in presets:
        h, n = trajectory_hash(preset, steps)
        print(f"{preset:24s} {steps} steps  {n:6d} live  {h}")


if __name__ == "__main__":
    main(sys.argv[1:])
