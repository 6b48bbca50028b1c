"""Reproduces the README's comparison of the grid's interpolation (section "Measuring,
calibrating, controlling"): for every point of the three 11-point checks in docs/studies/, the
change that quadratic (3-point Lagrange) or log-space interpolation of the shipped
calibration's grid would make, converted to each metric by the sensitivities of
`calibration_refine.sensitivities`, and the measured errors against the targets with and without it.

    python docs/studies/interpolation_check.py   # seconds; reads docs/studies/*.json
"""
import json
import math
from pathlib import Path

import numpy as np

from flamecli.lab import calibration as cal
from flamecli.lab import calibration_refine as refinement
from flamecli.config import targets as tg
from flamecli.config.scene import KNOBS

HERE = Path(__file__).parent
CHECKS = {"default": ("sweep_default_11.json", {"volume": 0.0, "height": 0.5, "spread": 0.0, "turbulence": 0.0}),
          "others 0.2": ("check_others_0.2.json", {k: 0.2 for k in KNOBS}),
          "others 0.8": ("check_others_0.8.json", {k: 0.8 for k in KNOBS})}


def quadratic(levels, table, knobs):
    a, b, c = cal.knob_levels(levels)["volume"]
    t = np.array(table, float)
    for k in KNOBS:
        x = float(np.clip(knobs[k], a, c))
        w = np.array([(x - b) * (x - c) / ((a - b) * (a - c)), (x - a) * (x - c) / ((b - a) * (b - c)),
                      (x - a) * (x - b) / ((c - a) * (c - b))])
        t = np.tensordot(w, t, axes=([0], [0]))
    return float(t)


def log_space(grid, param, knobs):
    table = grid["params"][param]
    if param == "vorticity":
        return cal.table_value(grid["levels"], table, knobs)
    return math.exp(cal.table_value(grid["levels"], np.log(np.array(table)).tolist(), knobs))


def evaluate(data, knobs, variant):
    if variant == "quadratic":
        linear = cal.table_value

        def grid_quadratic(levels, table, k):  # the grid's 3 levels; finer tables (the refinement's) stay linear
            three = all(len(v) == 3 for v in cal.knob_levels(levels).values())
            return quadratic(levels, table, k) if three else linear(levels, table, k)

        saved, cal.table_value = cal.table_value, grid_quadratic
    else:
        saved, cal._grid_value = cal._grid_value, log_space
    try:
        return cal.evaluate(data, knobs)
    finally:
        if variant == "quadratic":
            cal.table_value = saved
        else:
            cal._grid_value = saved


if __name__ == "__main__":
    data = cal.load()
    for variant in ("quadratic", "log-space"):
        for name, (file, base) in CHECKS.items():
            sweeps = json.loads((HERE / file).read_text())["sweeps"]
            before, after = {m: [] for m in ("ly", "spread")}, {m: [] for m in ("ly", "spread")}
            for knob, sweep in sweeps.items():
                for row in sweep["rows"]:
                    k = {**base, knob: row["value"]}
                    lin, alt = cal.evaluate(data, k), evaluate(data, k, variant)
                    s, want = refinement.sensitivities(data, k), tg.targets(k)
                    dlogb = math.log(alt["buoyancy"] / lin["buoyancy"])
                    dlogc = math.log(alt["cooling_rate"] / lin["cooling_rate"])
                    change = {"spread": s["buoyancy"] * dlogb,
                              "ly": row["ly"] * (math.exp(s["cooling_rate"] * dlogc + 0.7 * dlogb) - 1)}
                    for m, d in change.items():
                        lo, hi = tg.RANGES[m]
                        before[m].append((row[m] - want[m]) / (hi - lo))
                        after[m].append((row[m] + d - want[m]) / (hi - lo))
            for m in before:
                b, a = np.array(before[m]), np.array(after[m])
                print(f"{variant:<9} {name:<10} {m:<6} rms error {100 * np.sqrt(np.mean(b ** 2)):.2f}% -> "
                      f"{100 * np.sqrt(np.mean(a ** 2)):.2f}% (predicted), worst {100 * abs(b).max():.1f}% -> "
                      f"{100 * abs(a).max():.1f}%")
