"""Refinement of a calibration (:mod:`.calibration`): the open-loop flame measured at every
node of a grid through the calibration itself, and a correction table that moves each node
onto the knobs' targets by a Newton step on the Jacobian (measured by
:func:`measure_jacobian`, else read off the curves' secants, :func:`sensitivities`)."""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from ..config import targets as tg
from ..config.scene import KNOBS, to_scene_units
from ..runs.parallel import parallel_map
from .calibration import ADDITIVE, OWNER, knob_levels, table_value

#: largest correction of one pass: log of the factor for cooling and buoyancy, eps for vorticity
MAX_STEP = {"cooling_rate": 0.5, "buoyancy": 0.5, "vorticity": 0.01}


def sensitivities(cal: Mapping[str, Any], knobs: Mapping[str, float]) -> dict[str, float]:
    """How each knob's own metric responds to its parameter near ``knobs``, read off the
    calibration's own curves (a secant over +-0.25 of the knob): ``d log ly / d log c``,
    ``d spread / d log beta`` and ``d swirl / d eps``."""
    from scipy.interpolate import PchipInterpolator

    out = {}
    for param, curve in cal["curves"].items():
        x, y = np.array(curve["x"]), np.array(curve["y"])
        f = PchipInterpolator(x, y if param in ADDITIVE else np.log(np.maximum(y, 1e-12)))

        def secant(a, b):
            dp = float(f(b) - f(a))
            ta, tb = tg.target(curve["knob"], a), tg.target(curve["knob"], b)
            dm = math.log(tb / ta) if param == "cooling_rate" else tb - ta
            return dm / dp if abs(dp) > 1e-12 else math.inf

        local = secant(max(0.0, knobs[curve["knob"]] - 0.25), min(1.0, knobs[curve["knob"]] + 0.25))
        whole = secant(0.0, 1.0)
        # a flat stretch of a monotone (pooled) curve must not stop the correction: the
        # local secant is held within a factor 3 of the whole curve's
        out[param] = float(np.clip(local, -3 * abs(whole), 3 * abs(whole))) if math.isfinite(whole) else local
    return out


#: the Newton step's unknowns (log of the factor for cooling and buoyancy, an added eps for
#: vorticity) and what they move (log ly, spread, swirl), in the Jacobian's column and row order
STEP_PARAMS = ("cooling_rate", "buoyancy", "vorticity")
STEP_METRICS = ("ly", "spread", "turbulence_metric")
#: where :func:`measure_jacobian` measures: along the knob cube's diagonal (spread 0.25 at the
#: low end, where the spread axis is most non-linear), and its central differences' half steps
JACOBIAN_POINTS = tuple(dict(zip(KNOBS, levels)) for levels in ((0.2, 0.2, 0.25, 0.2), (0.5,) * 4, (0.8,) * 4))
JACOBIAN_DELTA = {"cooling_rate": 0.05, "buoyancy": 0.2, "vorticity": 0.003}


def _step_metrics(metrics: Mapping[str, float]) -> np.ndarray:
    return np.array([math.log(metrics["ly"]), metrics["spread"], metrics["turbulence_metric"]])


def measure_jacobian(cal: Mapping[str, Any], scene, seeds: int, workers: int, path_for,
                     progress=None, points=JACOBIAN_POINTS) -> dict[str, Any]:
    """The open-loop flame's Jacobian ``d(log ly, spread, swirl) / d(log c, log beta, eps)``
    at ``points`` (default :data:`JACOBIAN_POINTS`), by central differences around ``cal``'s
    parameters with the same seeds on both sides (common random numbers: the flicker mostly
    cancels).  The curves' secants are total derivatives along controlled sweeps, where the
    other parameters moved too; measured this way, cooling moves the spread as much as
    buoyancy does, and vorticity widens it (README, "Measuring, calibrating, controlling")."""
    from . import measure as m

    points = [dict(p) for p in points]
    path = path_for(cal)
    base = scene.with_changes(plugins={"mapper": "calibrated"}, overrides={"calibrated.file": str(path)})
    jobs = []
    for knobs in points:
        at = base.with_changes(knobs=knobs)
        params = at.resolve().params
        # the overrides are in the scene's units (seconds, its resolution) and the step in
        # the mapper's (the thesis's time at resolution 1): an additive step converts, a
        # factor is the same in both
        unit = to_scene_units({p: 1.0 for p in ADDITIVE}, params)
        for p in STEP_PARAMS:
            if p in ADDITIVE:
                d = JACOBIAN_DELTA[p] * unit[p]
                # the stencil shifted up to stay in the range (>= 0: the weak vorticity of a
                # small turbulent flame is under one half step)
                centre = max(params[p], d)
                values = (centre - d, centre + d)
            else:
                values = tuple(params[p] * math.exp(sign * JACOBIAN_DELTA[p]) for sign in (-1, 1))
            jobs.extend((at.with_changes(overrides={p: v}), "auto", seeds, 1) for v in values)
    results = [_step_metrics(_metrics(r)) for r in parallel_map(m._measure_point, jobs, workers, progress)]
    matrices = []
    for i in range(len(points)):
        rows = results[6 * i:6 * i + 6]
        columns = [(rows[2 * j + 1] - rows[2 * j]) / (2 * JACOBIAN_DELTA[p]) for j, p in enumerate(STEP_PARAMS)]
        matrices.append(np.array(columns).T.tolist())
    return {"points": points, "delta": JACOBIAN_DELTA, "seeds": seeds, "matrices": matrices}


def face_points(turbulence: float) -> list[dict[str, float]]:
    """:data:`JACOBIAN_POINTS` with the turbulence at ``turbulence``: where
    :func:`measure_jacobian` measures a face of the knob cube (``flame calibrate --plan``'s
    ``jacobian_turbulence``)."""
    return [{**p, "turbulence": float(turbulence)} for p in JACOBIAN_POINTS]


def _along_mean(measured: Mapping[str, Any], t: float, knobs_of=lambda p: p) -> np.ndarray:
    """``measured``'s matrices interpolated linearly in the mean of ``knobs_of(point)``'s
    values at ``t``, held beyond the first and last points."""
    at = [float(np.mean(list(knobs_of(p).values()))) for p in measured["points"]]
    mats = np.array(measured["matrices"], float)
    return np.array([[np.interp(t, at, mats[:, i, j]) for j in range(3)] for i in range(3)])


def jacobian(cal: Mapping[str, Any], knobs: Mapping[str, float]) -> np.ndarray:
    """The Newton step's Jacobian at ``knobs`` (rows :data:`STEP_METRICS`, columns
    :data:`STEP_PARAMS`).  Measured (``cal["jacobian"]``, :func:`measure_jacobian`):
    interpolated linearly in the knobs' mean between the points, held beyond them.  Where a
    face at turbulence ``T`` was measured too (``cal["jacobian"]["face"]``, at
    :func:`face_points`), it takes over linearly from the diagonal's highest turbulence
    (0.8) to ``T``, interpolated in the mean of the other three knobs (decision, eighth
    session: at turbulence 1 the pockets burn out, docs/look.md decision 21, and the flame
    answers cooling, buoyancy and vorticity differently from the diagonal's 0.8: the steps
    on the diagonal's matrix diverged there, docs/calibration.md).  Without one, from the
    curves' secants (:func:`sensitivities`) on the diagonal and buoyancy lifting the flame
    (``ly ~ beta^0.7``, as in the controller)."""
    measured = cal.get("jacobian")
    if measured is not None:
        diagonal = _along_mean(measured, float(np.mean([knobs[k] for k in measured["points"][0]])))
        face = measured.get("face")
        if face is None:
            return diagonal
        top = max(float(p["turbulence"]) for p in measured["points"])
        level = float(face["points"][0]["turbulence"])
        w = float(np.clip((knobs["turbulence"] - top) / (level - top), 0.0, 1.0)) if level > top else 0.0
        if w == 0.0:
            return diagonal
        others = lambda p: {k: v for k, v in p.items() if k != "turbulence"}  # noqa: E731
        on_face = _along_mean(face, float(np.mean(list(others(knobs).values()))), others)
        return (1.0 - w) * diagonal + w * on_face
    from .control import LY_PER_BETA

    s = sensitivities(cal, knobs)
    out = np.diag([s[p] for p in STEP_PARAMS])
    out[0, 1] = LY_PER_BETA
    return out


def newton_step(cal: Mapping[str, Any], knobs: Mapping[str, float], measured: Mapping[str, float]) -> dict[str, float]:
    """The correction that moves the measured flame at ``knobs`` onto the knobs' targets: one
    Newton step on the open-loop mapping with the Jacobian of :func:`jacobian` (log of the
    factor for cooling and buoyancy, an added eps for vorticity), each held within
    :data:`MAX_STEP`."""

    error = _step_metrics(tg.targets(knobs)) - _step_metrics(measured)
    step = np.linalg.solve(jacobian(cal, knobs), error)
    return {p: float(np.clip(v, -MAX_STEP[p], MAX_STEP[p])) for p, v in zip(STEP_PARAMS, step)}


def _metrics(result: Mapping[str, Any]) -> dict[str, float]:
    return {**result["size"], "turbulence_metric": result["turbulence_metric"]}


def node_residuals(knob_sets, results) -> dict[str, dict[str, float]]:
    """Measured minus target at each node, as a fraction of each metric's range: rms and max,
    for the three metrics the refinement corrects (width is 2R + spread by design, so it is
    not held to volume's target when spread is up)."""

    out = {}
    for metric in ("ly", "spread", "turbulence_metric"):
        lo, hi = tg.RANGES[metric]
        errors = np.array([_metrics(r)[metric] - tg.targets(k)[metric]
                           for k, r in zip(knob_sets, results)]) / (hi - lo)
        out[metric] = {"rms": float(np.sqrt(np.mean(errors ** 2))), "max": float(np.max(np.abs(errors)))}
    return out


def refine(cal: dict[str, Any], scene, seeds: int, workers: int, path_for, progress=None, levels=None,
           only_new: bool = False, fresh: bool = False, only=None) -> dict[str, Any]:
    """One refinement pass: measure the open-loop flame (``flame measure``'s default window,
    ``seeds`` seeds) at every node of a grid through ``cal`` itself, and add to the
    calibration a correction table that moves each node onto the knobs' targets
    (:func:`newton_step`), interpolated multilinearly between nodes.  The controlled runs
    that made the grid are only as accurate as their loops settle (1-2% of a range, and
    single seeds); this pass is as accurate as the default measurement.

    ``levels`` (default: the grid's) may be finer than the grid's, e.g. 0, 0.5, 0.75, 1:
    the corrections so far are carried onto the new nodes by interpolation, and with
    ``only_new`` only the nodes never measured are measured.  ``path_for(cal)`` writes
    ``cal`` where the measuring processes can load it and returns the path.  The ``n``-th
    measurement of a node applies ``1/n`` of its step (stochastic approximation): the first
    removes the grid's error, later ones average the measurement noise down instead of
    replacing one noise by another.  ``fresh`` counts every node this pass measures as never
    measured (full steps), for when the steps so far were biased (a better Jacobian).  ``only``
    (``{knob: levels}``) measures only the nodes with those knobs at those levels.  Returns the
    measured residuals at the nodes measured, before this pass's correction."""
    import itertools

    from . import measure as m

    previous = cal.get("refine")
    levels = knob_levels(levels if levels is not None else (previous["levels"] if previous else cal["grid"]["levels"]))
    shape = tuple(len(levels[k]) for k in KNOBS)
    combos = list(itertools.product(*(range(n) for n in shape)))
    nodes = [{k: levels[k][i] for k, i in zip(KNOBS, c)} for c in combos]
    tables = {p: np.zeros(shape) for p in OWNER}
    counts = np.zeros(shape, int)
    if previous:  # carry the corrections (and how often each node was measured) over
        old = knob_levels(previous["levels"])
        old_counts = np.array(previous.get("counts", np.full(tuple(len(old[k]) for k in KNOBS), previous["passes"])))
        for c, k in zip(combos, nodes):
            for p in OWNER:
                tables[p][c] = table_value(previous["levels"], previous["corrections"][p], k)
            if all(k[name] in old[name] for name in KNOBS):
                counts[c] = old_counts[tuple(old[name].index(k[name]) for name in KNOBS)]
    todo = [i for i, c in enumerate(combos) if not (only_new and counts[c] > 0)
            and all(nodes[i][k] in v for k, v in (only or {}).items())]
    if fresh:  # the nodes this pass measures take full steps; the others keep their counts
        for i in todo:
            counts[combos[i]] = 0
    path = path_for(cal)
    base = scene.with_changes(plugins={"mapper": "calibrated"}, overrides={"calibrated.file": str(path)})
    jobs = [(base.with_changes(knobs=nodes[i]), "auto", seeds, 1) for i in todo]
    results = parallel_map(m._measure_point, jobs, workers, progress)
    measured = []
    for i, r in zip(todo, results):
        c, k = combos[i], nodes[i]
        step = newton_step(cal, k, _metrics(r))
        counts[c] += 1
        for p in OWNER:
            tables[p][c] += step[p] / counts[c]  # the n-th measurement moves 1/n of the way
        measured.append({"knobs": k, "measured": {key: _metrics(r)[key] for key in tg.RANGES}, "step": step})
    residuals = node_residuals([nodes[i] for i in todo], results)
    cal["refine"] = {"levels": levels, "passes": (previous["passes"] if previous else 0) + 1, "seeds": seeds,
                     "residuals": (previous["residuals"] if previous else []) + [residuals],
                     "last_pass": measured, "counts": counts.tolist(),
                     "jacobian": "measured" if "jacobian" in cal else "curve secants",
                     "corrections": {p: t.tolist() for p, t in tables.items()}}
    return residuals
