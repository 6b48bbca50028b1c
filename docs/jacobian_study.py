"""Measures how each knob's own metric and the two others respond to each corrected
parameter (the Jacobian the refinement's Newton step needs, `calibration.newton_step`):
d(log ly, spread, swirl) / d(log cooling, log buoyancy, eps), by central differences
around the calibrated mapper's parameters at a few knob sets, with the same seeds on
both sides (common random numbers) so that the flicker mostly cancels.

    python docs/jacobian_study.py [CALIBRATION.json]   # about 10 minutes on 2 cores
"""
import json
import math
import sys

import numpy as np

from flamecli.measure import _measure_point
from flamecli.parallel import parallel_map
from flamecli.presets import load_preset

POINTS = [{"volume": 0.2, "height": 0.2, "spread": 0.25, "turbulence": 0.2},
          {"volume": 0.5, "height": 0.5, "spread": 0.5, "turbulence": 0.5},
          {"volume": 0.8, "height": 0.8, "spread": 0.8, "turbulence": 0.8}]
#: central-difference half steps: log factor for cooling and buoyancy, added eps for vorticity
DELTA = {"cooling_rate": 0.05, "buoyancy": 0.2, "vorticity": 0.003}
SEEDS = 4


def metrics(r):
    return np.array([math.log(r["size"]["ly"]), r["size"]["spread"], r["turbulence_metric"]])


if __name__ == "__main__":
    scene = load_preset("default")
    if len(sys.argv) > 1:
        scene = scene.with_changes(overrides={"calibrated.file": sys.argv[1]})
    jobs, labels = [], []
    for knobs in POINTS:
        base = scene.with_changes(knobs=knobs)
        params = base.resolve().params
        for p, d in DELTA.items():
            for sign in (-1, 1):
                value = params[p] + sign * d if p == "vorticity" else params[p] * math.exp(sign * d)
                jobs.append((base.with_changes(overrides={p: value}), "auto", SEEDS, 1))
                labels.append((tuple(knobs.values()), p, sign))
    results = parallel_map(_measure_point, jobs, 2)
    out = []
    for i in range(0, len(jobs), 6):
        knobs = labels[i][0]
        rows = {}
        for j, p in enumerate(DELTA):
            lo, hi = metrics(results[i + 2 * j]), metrics(results[i + 2 * j + 1])
            rows[p] = ((hi - lo) / (2 * DELTA[p])).tolist()
        out.append({"knobs": knobs, "jacobian": rows})
        print(f"knobs {knobs}: d(log ly, spread, swirl) per unit of")
        for p, r in rows.items():
            print(f"  {p:<13} " + "  ".join(f"{v:+.4f}" for v in r))
    print(json.dumps(out))
