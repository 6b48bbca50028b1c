"""The figures of docs/look.md decision 19: how far the fastest particle moves a step, and
how often the density constraint's trust region binds.

    python scripts/constraint_steps.py [pbf_max_correction] [pbf_iterations]

runs the default preset at seed 6 on one thread for 300 steps, then 120 more, and prints the
largest |v| dt / h, the steps in which it is above the bound 0.6, the fastest particle's
temperature, and (with the region on) the share of the corrections it shortens and the
largest correction an iteration, in support radii, before the region.
"""
from __future__ import annotations

import sys

import numpy as np


def main(cap: float, iterations: int) -> None:
    from flamecli.config.presets import load_preset
    from flamecli.solver import Simulation
    from flamecli.sph import pbf

    seen = []
    limit = pbf.limit_delta

    def spy(dp, n, bound, dispatch=None):  # the corrections as the solver hands them over
        d = np.linalg.norm(dp[:n], axis=1)
        seen.append(((d > bound).sum(), n, d.max() / (bound / cap)))
        return limit(dp, n, bound, dispatch=dispatch)

    pbf.limit_delta = spy
    scene = load_preset("default").with_changes(overrides={"pbf_max_correction": cap, "pbf_iterations": iterations},
                                                seed=6)
    sim = Simulation(scene, threads=1)
    sim.run(300)
    seen.clear()
    fastest, temperature = [], []
    for _ in range(120):
        sim.step()
        s = sim.state
        c = np.linalg.norm(s.v[: s.n], axis=1) * sim.dt / sim.h
        fastest.append(c.max())
        temperature.append(s.T[int(np.argmax(c))])
    fastest = np.array(fastest)
    print(f"pbf_max_correction {cap:g}, pbf_iterations {iterations}: largest |v| dt / h {fastest.max():.2f}, "
          f"above 0.6 in {(fastest > 0.6).sum()} of 120 steps, the fastest particle's T (median) "
          f"{np.median(temperature):.0f} K, {sim.state.n} live")
    if seen:
        s = np.array(seen)
        print(f"  the region shortens {100 * s[:, 0].sum() / s[:, 1].sum():.3f}% of the corrections, in "
              f"{100 * np.mean(s[:, 0] > 0):.0f}% of the iterations; the largest correction an iteration "
              f"(before it): median {np.median(s[:, 2]):.3f} h, largest {s[:, 2].max():.2f} h")


if __name__ == "__main__":
    args = sys.argv[1:]
    main(float(args[0]) if args else 0.1, int(args[1]) if len(args) > 1 else 3)
