"""Reproduces the README's figures on the controller (section "Measuring, calibrating,
controlling"): how a mean of the box's sizes differs from the median, how slowly the spread
flickers, and the step response of `--control` from far off and from the calibrated mapper.

    python docs/studies/control_study.py          # about 2 minutes on 2 cores
    python docs/studies/control_study.py --tiny   # seconds: short runs, one process (the test suite's)
"""
import argparse

import numpy as np

from flamecli.config import targets as tg
from flamecli.metrics import lifetime, snapshot
from flamecli.runs.parallel import parallel_map
from flamecli.config.presets import load_preset
from flamecli.solver import Simulation

A = {"volume": 0.5, "height": 0.8, "spread": 0.5, "turbulence": 0.5}
B = {"volume": 0.8, "height": 0.5, "spread": 0.2, "turbulence": 1.0}
C = {"volume": 0.2, "height": 0.2, "spread": 0.8, "turbulence": 0.2}


def scene(knobs, **changes):
    """The default preset at resolution 1, where the mapper is calibrated and the figures were made."""
    return load_preset("default").with_changes(knobs=knobs, overrides={"resolution": 1.0}, **changes)


def open_loop(knobs, lifetimes=60):
    """Per-step snapshots of the open-loop flame from 4 lifetimes on."""
    sim = Simulation(scene(knobs), threads=1)
    per = int(round(lifetime(sim.params) / sim.params["dt"]))
    rows = []
    while sim.step_index < lifetimes * per:
        sim.step()
        if sim.step_index > 4 * per:
            rows.append(snapshot(sim))
    return per, rows


def step_response(args):
    knobs, mapper, seconds = args
    sim = Simulation(scene(knobs, control=True, plugins={"mapper": mapper}), threads=1)
    while sim.time < seconds:
        sim.step()
    out = {}
    for m, loop in sim.observer("control").loops.items():
        lo, hi = tg.RANGES[m]
        h = np.array([(s * sim.params["dt"], (v - loop.target) / (hi - lo)) for s, v, _ in loop.history])
        out[m] = [float(np.mean(h[(h[:, 0] >= a) & (h[:, 0] < a + 0.5), 1])) if len(h) else float("nan")
                  for a in np.arange(0, seconds, 0.5)]
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="short runs in one process (a smoke test)")
    tiny = parser.parse_args().tiny
    lifetimes, seconds, workers = (10, 0.5, 1) if tiny else (60, 6.0, 2)
    ranges = {m: hi - lo for m, (lo, hi) in tg.RANGES.items()}
    for knobs in (A, B):
        per, rows = open_loop(knobs, lifetimes)
        spread = np.array([r["spread"] for r in rows])
        print(f"{knobs}: spread mean - median = {100 * (spread.mean() - np.median(spread)) / ranges['spread']:+.1f}% "
              f"of its range")
        blocks = [np.median(spread[i:i + 5 * per]) for i in range(0, len(spread) - 5 * per + 1, 5 * per)]
        print(f"  5-lifetime medians of the spread scatter by {100 * np.std(blocks) / ranges['spread']:.1f}% of its range")
    jobs = [(k, m, seconds) for k in (A, C) for m in ("thesis", "calibrated")]
    for (knobs, mapper, _), res in zip(jobs, parallel_map(step_response, jobs, workers)):
        print(f"step response {knobs} from the {mapper} mapper: mean error per 0.5 s, % of range")
        for m, blocks in res.items():
            print(f"  {m:<18} " + " ".join(f"{100 * b:+.1f}" for b in blocks))
