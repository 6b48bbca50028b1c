"""Reproduces the README's Jacobian (section "Measuring, calibrating, controlling"): how the
open-loop flame's log ly, spread and swirl respond to log cooling, log buoyancy and eps at
`calibration_refine.JACOBIAN_POINTS`, by central differences around a calibration's parameters
(`calibration_refine.measure_jacobian`, which `flame calibrate` runs before refining), against
the diagonal the curves' secants give (`calibration_refine.sensitivities`).

    python docs/studies/jacobian_study.py [CALIBRATION.json] [SEEDS] [WORKERS]   # about 7 minutes on 2 cores
"""
import sys

import numpy as np

from flamecli.lab import calibration as cal
from flamecli.lab import calibration_refine as refinement
from flamecli.config.presets import load_preset

if __name__ == "__main__":
    path = sys.argv[1] if len(sys.argv) > 1 else str(cal.default_path())
    seeds = int(sys.argv[2]) if len(sys.argv) > 2 else 4
    workers = int(sys.argv[3]) if len(sys.argv) > 3 else 2
    data = cal.load(path)
    measured = refinement.measure_jacobian(data, load_preset("default"), seeds, workers, lambda _: path)
    for knobs, matrix in zip(measured["points"], measured["matrices"]):
        secants = refinement.jacobian({k: v for k, v in data.items() if k != "jacobian"}, knobs)
        print(f"knobs {tuple(knobs.values())}: rows d(log ly, spread, swirl), columns per unit of "
              f"(log cooling, log buoyancy, eps); the secants' in brackets")
        for metric, row, srow in zip(refinement.STEP_METRICS, np.array(matrix), secants):
            print(f"  {metric:<18} " + "  ".join(f"{v:+9.4f} ({s:+8.4f})" for v, s in zip(row, srow)))
