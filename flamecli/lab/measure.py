"""Measuring a flame (thesis 2.5.1) over runs: windows, seeds, sweeps and their linearity.

What one step's flame measures (the filtered bounding box, the swirl, the snapshot) is in
:mod:`flamecli.metrics`, re-exported here; this module runs simulations to measure them.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from ..config.targets import LEAVE_ALONE, OWN
from ..metrics import (STRAY_FRACTION, filtered_aabb, flame_size, lifetime, min_neighbours,  # noqa: F401
                      size_from_extent, snapshot, swirl)

# --------------------------------------------------------------------------- measurement runs
SIZE_KEYS = ("lx", "ly", "lz", "width", "spread")
DEFAULT_SEEDS = 5
SETTLE_LIFETIMES = 4.0  # the default window starts after this many particle lifetimes ...
WINDOW_LIFETIMES = 10.0  # ... and lasts this many


def default_preroll(params: Mapping[str, Any]) -> float:
    """Simulated seconds a render lets the flame settle before its first frame:
    ``SETTLE_LIFETIMES`` particle lifetimes (of 0.05 s when nothing cools)."""
    tau = lifetime(params)
    return SETTLE_LIFETIMES * (tau if math.isfinite(tau) else 0.05)


def default_window(params: Mapping[str, Any]) -> tuple[float, float]:
    """(start, end) in simulated seconds: after the flame has settled, long enough to be steady."""
    tau = lifetime(params)
    if not math.isfinite(tau):
        tau = 0.05
    tau = max(tau, 5 * params["dt"])
    start = SETTLE_LIFETIMES * tau
    return start, start + WINDOW_LIFETIMES * tau


def window_steps(window, params: Mapping[str, Any]) -> tuple[int, int]:
    """First and last step (1-based, inclusive) of a window: ``"thesis"`` is steps 71-100
    exactly; ``"auto"`` the default window; ``(start, end)`` seconds."""
    if window == "thesis":
        return 71, 100
    start, end = default_window(params) if window in (None, "auto") else window
    dt = params["dt"]
    first = max(1, int(math.ceil(start / dt - 1e-9)))
    last = max(first, int(math.floor(end / dt + 1e-9)))
    return first, last


def parse_window(text: str | None):
    from ..config.params import BadInput

    if text in (None, "", "auto"):
        return "auto"
    if text == "thesis":
        return "thesis"
    try:
        a, b = (float(t) for t in text.split(":"))
    except ValueError:
        raise BadInput(f"--window {text!r}: expected thesis, auto or START:END in simulated seconds") from None
    if not (0 <= a < b):
        raise BadInput(f"--window {text!r}: need 0 <= START < END (seconds)")
    return a, b


def measure_run(sim, first: int, last: int, callback=None) -> dict[str, Any]:
    """Run ``sim`` to step ``last``; per step from ``first`` on, the filtered AABB and swirl.
    Returns the per-seed reduction: medians of the sizes, mean of the swirl."""
    import time

    per_step = {k: [] for k in SIZE_KEYS}
    turb = []
    t0 = time.perf_counter()
    wall0 = sim.stats.wall_seconds
    while sim.step_index < last:
        sim.step()
        if callback is not None:
            callback(sim)
        if sim.step_index >= first:
            now = snapshot(sim)
            for k in SIZE_KEYS:
                per_step[k].append(now[k])
            turb.append(now["turbulence_metric"])
    steps = sim.step_index
    return {
        "size": {k: float(np.median(v)) if v else 0.0 for k, v in per_step.items()},
        "turbulence_metric": float(np.mean(turb)) if turb else 0.0,
        "steps_per_second": steps / max(sim.stats.wall_seconds - wall0, 1e-12),
        "seconds": time.perf_counter() - t0,
        "particles": int(sim.state.n),
        **{o.name: o.report() for o in sim.observers},
    }


def measure(scene, *, window="auto", seeds: int = DEFAULT_SEEDS, threads: int | None = None,
            registry=None, callback=None) -> dict[str, Any]:
    """Measure a flame over ``seeds`` independent seeds (scene.seed .. scene.seed + seeds - 1).

    Sizes are the median over the window's steps for each seed, then the mean over seeds;
    ``stderr`` is the standard error of that mean (the sample standard deviation over seeds
    divided by sqrt(seeds); 0 for one seed)."""
    from ..config.params import BadInput
    from ..solver import Simulation

    if seeds < 1:
        raise BadInput(f"--seeds {seeds}: must be at least 1")
    resolved = scene.resolve(registry)
    first, last = window_steps(window, resolved.params)
    runs = []
    for s in range(scene.seed, scene.seed + seeds):
        sim = Simulation(scene.with_changes(seed=s), threads=threads, registry=registry)
        runs.append(measure_run(sim, first, last, callback))
    keys = SIZE_KEYS + ("turbulence_metric",)
    values = {k: np.array([r["size"][k] if k in SIZE_KEYS else r[k] for r in runs]) for k in keys}
    mean = {k: float(v.mean()) for k, v in values.items()}
    err = {k: float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else 0.0 for k, v in values.items()}
    dt = resolved["dt"]
    return {
        "size": {k: mean[k] for k in SIZE_KEYS},
        "turbulence_metric": mean["turbulence_metric"],
        "stderr": err,
        "window": {"kind": window if isinstance(window, str) else "seconds",
                   "start_step": first, "end_step": last,
                   "start_seconds": first * dt, "end_seconds": last * dt},
        "seeds": list(range(scene.seed, scene.seed + seeds)),
        "per_seed": runs,
        "steps_per_second": float(np.mean([r["steps_per_second"] for r in runs])),
        "params": dict(resolved.params),
        **({"control": [r["control"] for r in runs]} if scene.control else {}),
    }


# --------------------------------------------------------------------------- sweeps
METRICS = SIZE_KEYS + ("turbulence_metric",)


def _measure_point(args):
    scene, window, seeds, threads = args
    return measure(scene, window=window, seeds=seeds, threads=threads)


def sweep(scene, name: str, values, *, window="auto", seeds: int = DEFAULT_SEEDS, workers: int = 1,
          progress=None) -> dict[str, Any]:
    """Measure the flame at each value of a knob or declared parameter (thesis tables 3.4-3.6)."""
    from ..config.scene import KNOBS

    scenes = []
    for v in values:
        if name in KNOBS:
            scenes.append(scene.with_changes(knobs={name: float(v)}))
        else:
            scenes.append(scene.with_changes(overrides={name: v}))
    for s in scenes:
        s.resolve()  # bad values fail before any work starts
    from ..runs.parallel import job_threads, parallel_map

    jobs = [(s, window, seeds, job_threads(workers)) for s in scenes]  # workers: int or executor

    results = parallel_map(_measure_point, jobs, workers, progress)
    rows = [{"value": float(v), **r["size"], "turbulence_metric": r["turbulence_metric"],
             "stderr": r["stderr"], "steps_per_second": r["steps_per_second"]} for v, r in zip(values, results)]
    return {"name": name, "rows": rows, "window": results[0]["window"], "seeds": results[0]["seeds"],
            "analysis": analyse(name, rows)}


def line_fit(x, y) -> dict[str, float]:
    """Least-squares straight line: slope, R^2 and the largest distance of a point from the
    line as a fraction of the metric's range over the sweep."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    slope, intercept = np.polyfit(x, y, 1)
    fit = slope * x + intercept
    ss_res = float(((y - fit) ** 2).sum())
    ss_tot = float(((y - y.mean()) ** 2).sum())
    span = float(y.max() - y.min())
    return {"slope": float(slope), "intercept": float(intercept),
            "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0,
            "max_deviation": float(np.abs(y - fit).max() / span) if span > 0 else 0.0,
            "range": span}


def analyse(name: str, rows, own_ranges: Mapping[str, float] | None = None) -> dict[str, Any]:
    """Linearity of the knob's own metric and cross-talk into the metrics it should leave
    alone: the fitted slope times the sweep's span, as a fraction of that metric's own range
    (the range its own knob gives it, when known: ``own_ranges``) and of its mean."""
    x = [r["value"] for r in rows]
    span = max(x) - min(x)
    out: dict[str, Any] = {"fits": {m: line_fit(x, [r[m] for r in rows]) for m in METRICS}}
    if name in OWN:
        own = OWN[name]
        out["own_metric"] = own
        out["linearity"] = {"r2": out["fits"][own]["r2"], "max_deviation": out["fits"][own]["max_deviation"]}
        cross = {}
        for m in LEAVE_ALONE[name]:
            change = out["fits"][m]["slope"] * span
            mean = float(np.mean([r[m] for r in rows]))
            entry = {"change": change, "of_mean": change / mean if mean else None}
            if own_ranges and own_ranges.get(m):
                entry["of_own_range"] = change / own_ranges[m]
            cross[m] = entry
        out["cross_talk"] = cross
    return out
