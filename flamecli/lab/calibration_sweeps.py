"""The runs a calibration (:mod:`.calibration`) is made from and checked by: controlled flames
(the feedback controller holds every metric at the knobs' targets, and the parameters they
settle at are recorded), one sweep per knob and a grid over every combination of the knobs
at a few levels; and the open-loop check sweeps of linearity and cross-talk."""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..config import targets as tg
from ..config.scene import KNOBS
from ..runs.parallel import parallel_map
from .calibration import OWNER

SETTLE_LIFETIMES = 40.0  # controlled runs last this many particle lifetimes ...
AVERAGE_FRACTION = 0.4  # ... and the parameters are averaged over the last 40% of them


def grid_runs(scene, levels, workers: int, lifetimes: float = SETTLE_LIFETIMES, progress=None):
    """Controlled runs at every combination of the knobs at ``levels``."""
    import itertools

    combos = list(itertools.product(levels, repeat=len(KNOBS)))
    jobs = [(scene, dict(zip(KNOBS, c)), lifetimes) for c in combos]
    return parallel_map(_controlled_at, jobs, workers, progress)


def _controlled_at(args):
    scene, knobs, lifetimes = args
    knob, value = "volume", knobs["volume"]
    run = controlled_run((scene.with_changes(knobs=knobs), knob, value, lifetimes, knobs))
    run["knobs"] = knobs
    return run


def controlled_run(args) -> dict[str, Any]:
    """One controlled flame: the knob ``knob`` at ``value``, the others at 0.5."""
    from .measure import lifetime
    from ..solver import Simulation

    scene, knob, value, lifetimes = args[:4]
    if len(args) > 4:
        knobs = dict(args[4])
    else:
        knobs = {k: 0.5 for k in scene.knobs}
        knobs[knob] = value
    sim = Simulation(scene.with_changes(knobs=knobs, control=True), threads=1)
    elapsed = 0.0
    sums = {p: 0.0 for p in OWNER}
    weight = 0.0
    start_avg = (1.0 - AVERAGE_FRACTION) * lifetimes
    while elapsed < lifetimes:
        sim.step()
        dl = sim.params["dt"] / lifetime(sim.params)
        elapsed += dl
        if elapsed >= start_avg:
            for p in OWNER:
                sums[p] += sim.params[p] * dl
            weight += dl
    report = sim.observer("control").report()
    return {"knob": knob, "value": value, "params": {p: s / weight for p, s in sums.items()},
            "saturated": report["saturated"], "measured": {m: l["measured"] for m, l in report["loops"].items()},
            "steps": sim.step_index}


def run_controlled(scene, points: int, workers: int, lifetimes: float = SETTLE_LIFETIMES, progress=None):
    """A controlled sweep of every knob over ``points`` values, the others at 0.5."""
    jobs = [(scene, k, float(v), lifetimes) for k in KNOBS if k != "volume" for v in np.linspace(0, 1, points)]
    # volume is open-loop in R; its sweep still measures how the other parameters must move
    jobs += [(scene, "volume", float(v), lifetimes) for v in np.linspace(0, 1, points)]
    return parallel_map(controlled_run, jobs, workers, progress)


def check_sweeps(scene, points: int, seeds: int, workers: int, window="auto", progress=None) -> dict[str, Any]:
    """Linearity and cross-talk of every knob for ``scene``'s mapper: a sweep per knob, the
    others at their preset values; cross-talk relative to each metric's own range."""
    from . import measure as m

    values = [float(v) for v in np.linspace(0, 1, points)]
    jobs = [(scene.with_changes(knobs={k: v}), window, seeds, 1) for k in KNOBS for v in values]
    results = parallel_map(m._measure_point, jobs, workers, progress)
    sweeps = {}
    for i, k in enumerate(KNOBS):
        rows = [{"value": v, **r["size"], "turbulence_metric": r["turbulence_metric"]}
                for v, r in zip(values, results[i * points:(i + 1) * points])]
        sweeps[k] = rows
    own_ranges = {}
    for k, rows in sweeps.items():
        metric = tg.OWN[k]
        own_ranges[metric] = m.line_fit([r["value"] for r in rows], [r[metric] for r in rows])["range"]
    return {k: {"rows": rows, "analysis": m.analyse(k, rows, own_ranges)} for k, rows in sweeps.items()}


def summary_rows(checks: Mapping[str, Any]) -> list[dict[str, Any]]:
    out = []
    for k, c in checks.items():
        a = c["analysis"]
        row = {"knob": k, "metric": a["own_metric"], "r2": a["linearity"]["r2"],
               "max_deviation": a["linearity"]["max_deviation"]}
        row["cross_talk"] = {m: v.get("of_own_range") for m, v in a["cross_talk"].items()}
        out.append(row)
    return out
