"""Calibration of the visual parameters to this solver (issue 3).

``flame calibrate`` runs, for each knob, a sweep of *controlled* flames (the feedback
controller of :mod:`flamecli.lab.control` holds every metric at the knobs' linear targets of
:mod:`flamecli.config.targets`) with the other knobs at 0.5, and records the physical parameters
each settles at.  From those it fits, per physical parameter ``p_j`` owned by knob ``o(j)``:

- a monotone curve ``f_j(knob_o(j))`` (isotonic, then PCHIP interpolation), and
- a compensation factor ``c_kj(knob_k) = P_j(k, knob_k) / P_j(k, 0.5)`` for every other knob
  ``k`` (a quadratic fit; the generalisation of eq. 2.52, which compensates spread's effect
  on height); for vorticity an additive shift ``P_j(k, knob_k) - P_j(k, 0.5)`` instead,

and the calibrated mapper evaluates ``p_j = f_j(knob_o(j)) * prod_k c_kj(knob_k)`` (vorticity:
``f_j + sum_k c_kj``).  With ``--grid-levels`` (3 by default) it also runs controlled flames
at every combination of the knobs at those levels; their multilinear interpolation ``G``
then replaces the separable factors: ``p_j = f_j(own) * G(knobs) / G(own, others at 0.5)``.
The separable form cannot represent interactions such as a tall flame's own swirl at
turbulence 0; the grid can (measured: README, "Measuring, calibrating, controlling").  The
emitter radius is open-loop (``2R = width* - spread*``) and the emission rate follows
``n ~ R^2`` (eq. 2.48).  A controlled run is only as accurate as its loops settle through
the flame's flicker (the nodes were off by rms 2.4-2.8% of the spread's and swirl's
ranges), so :func:`refine` then measures the open-loop flame at every node and adds a
correction table that moves each node onto its targets (a Newton step on the Jacobian
that :func:`measure_jacobian` measures).  The file records the solver settings it was fitted for; a scene
whose settings differ is reported (stderr and the run's report), never silently used.
"""
from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..runs.parallel import parallel_map
from ..config import targets as tg
from ..errors import FlameWarning
from ..config.scene import CORE_PARAMS, KNOBS

OWNER = {"cooling_rate": "height", "buoyancy": "spread", "vorticity": "turbulence"}
INCREASING = {"cooling_rate": False, "buoyancy": False, "vorticity": True}
#: compensation that adds instead of multiplying: a flame's natural swirl adds to what
#: confinement makes, so the vorticity a knob needs shifts rather than scales
ADDITIVE = {"vorticity"}
FORMAT_VERSION = 1
SETTLE_LIFETIMES = 40.0  # controlled runs last this many particle lifetimes ...
AVERAGE_FRACTION = 0.4  # ... and the parameters are averaged over the last 40% of them

#: settings a calibration depends on: every core parameter the mapper does not set, except
#: time-step-like numerics that the rates already make irrelevant and drawing-only ones
_NOT_FINGERPRINTED = {"dt", "particle_radius", "temperature_tolerance", "reorder_every", "emitter_radius", "emission_rate",
                      "buoyancy", "cooling_rate", "vorticity", "time_scale", "puffing", "curl_noise",
                      "resolution"}  # a calibration holds at every resolution (tested)
FINGERPRINT_KEYS = tuple(p.name for p in CORE_PARAMS if p.name not in _NOT_FINGERPRINTED)


def fingerprint(params: Mapping[str, Any]) -> dict[str, Any]:
    """The settings a calibration depends on, in the thesis's time at resolution 1 (resolved
    ``params`` are in seconds at their ``time_scale`` and ``resolution``; the mapper works in
    the thesis's time at resolution 1)."""
    from ..config.scene import to_scene_units

    reference = to_scene_units(params, params, inverse=True)
    return {k: reference[k] for k in FINGERPRINT_KEYS if k in reference}


def mismatches(recorded: Mapping[str, Any], params: Mapping[str, Any]) -> list[str]:
    """The fingerprinted settings where ``params`` (in the thesis's time, as the mapper sees
    them) differ from the calibration's; named in seconds at the scene's time scale."""
    from ..config.scene import to_time_scale

    scale = float(params.get("time_scale", 1.0))
    out = []
    for k, v in recorded.items():
        if k not in params or params[k] == v:
            continue
        if isinstance(v, float) and isinstance(params[k], (int, float)) and math.isclose(v, params[k], rel_tol=1e-9):
            continue  # the same value through the time scale's conversion and back
        was, now = (to_time_scale({k: x}, scale)[k] for x in (v, params[k]))
        show = (lambda x: f"{x:.6g}") if isinstance(v, float) and not isinstance(v, bool) else repr
        out.append(f"{k}: calibrated for {show(was)}, scene has {show(now)}")
    return out


def default_path() -> Path:
    import importlib.resources as resources

    return Path(str(resources.files("flamecli") / "data" / "calibration.json"))


class CalibrationWarning(FlameWarning):
    """A calibration used for solver settings other than those it was fitted for."""


def load(path: str | Path | None = None) -> dict[str, Any]:
    """The calibration in ``path`` (default: the one shipped), checked; a fresh object."""
    path, text = _read(path)
    return _parse(path, text)


def load_shared(path: str | Path | None = None) -> Mapping[str, Any]:
    """:func:`load`, but the same object for the same file contents (read, not mutated, by
    the calibrated mapper: a scene resolves without parsing the file again, and a file
    rewritten in place is read anew)."""
    path, text = _read(path)
    return _parsed(str(path), text)


def _read(path: str | Path | None) -> tuple[Path, str]:
    from ..io import read_text
    from ..config.params import BadInput

    path = Path(path) if path else default_path()
    if not path.exists():
        raise BadInput(f"calibration file {path} does not exist (make one with `flame calibrate --out FILE`)")
    return path, read_text(path, "calibration file")


@functools.lru_cache(maxsize=8)
def _parsed(path: str, text: str) -> dict[str, Any]:
    return _parse(Path(path), text)


def _parse(path: Path, text: str) -> dict[str, Any]:
    from ..config.params import BadInput

    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise BadInput(f"calibration file {path} is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise BadInput(f"calibration file {path}: expected a JSON object, got a {type(data).__name__}")
    for key in ("curves", "compensation", "fingerprint", "grid", "refine", "jacobian"):
        if key in data and not isinstance(data[key], dict):
            raise BadInput(f"calibration file {path}: '{key}' must be an object, got {data[key]!r:.40}")
    if data.get("format") != FORMAT_VERSION:
        raise BadInput(f"calibration file {path}: format {data.get('format')!r}, expected {FORMAT_VERSION}")
    if "curves" in data:
        try:  # a file of the right shape but wrong contents fails here, named, not inside a run
            from ..config.scene import KNOB_SPACE

            evaluate(data, KNOB_SPACE.defaults())
            float(data["emission_per_area"])
        except (TypeError, KeyError, ValueError, IndexError, AttributeError) as exc:
            raise BadInput(f"calibration file {path}: malformed contents ({type(exc).__name__}: {exc})") from None
    return data


# --------------------------------------------------------------------------- fitting
def isotonic(y: np.ndarray, increasing: bool) -> np.ndarray:
    """Pool-adjacent-violators: the closest monotone sequence (least squares)."""
    y = np.asarray(y, float)
    sign = 1.0 if increasing else -1.0
    vals = list(sign * y)
    blocks = [[v, 1] for v in vals]
    i = 0
    while i < len(blocks) - 1:
        if blocks[i][0] > blocks[i + 1][0]:
            v = (blocks[i][0] * blocks[i][1] + blocks[i + 1][0] * blocks[i + 1][1]) / (blocks[i][1] + blocks[i + 1][1])
            blocks[i] = [v, blocks[i][1] + blocks[i + 1][1]]
            del blocks[i + 1]
            i = max(i - 1, 0)
        else:
            i += 1
    out = []
    for v, n in blocks:
        out += [v] * n
    return sign * np.array(out)


def fit(runs: list[dict[str, Any]], fingerprint_params: Mapping[str, Any], meta: Mapping[str, Any]) -> dict[str, Any]:
    """Calibration data from controlled runs: each ``{"knob", "value", "params": {...}}``."""

    curves: dict[str, Any] = {}
    compensation: dict[str, dict[str, Any]] = {}
    for param, owner in OWNER.items():
        own = sorted((r["value"], r["params"][param]) for r in runs if r["knob"] == owner)
        x = np.array([v for v, _ in own])
        y = isotonic(np.array([p for _, p in own]), INCREASING[param])
        if param != "vorticity":
            y = np.maximum(y, 1e-9)
        curves[param] = {"knob": owner, "x": x.tolist(), "y": y.tolist()}
        compensation[param] = {}
        for k in KNOBS:
            if k == owner:
                continue
            pts = sorted((r["value"], r["params"][param]) for r in runs if r["knob"] == k)
            if not pts:
                continue
            xs = np.array([v for v, _ in pts])
            ys = np.array([p for _, p in pts])
            centre = float(np.interp(0.5, xs, ys))
            if param in ADDITIVE:
                change = ys - centre
            elif centre > 0:
                change = ys / centre
            else:
                continue
            coef = np.polyfit(xs - 0.5, change, min(2, len(xs) - 1))
            # the quadratic is pinned (to 1, or 0 for additive) at the centre, where the own
            # curve was measured
            coef[-1] = 0.0 if param in ADDITIVE else 1.0
            compensation[param][k] = coef.tolist()
    return {"format": FORMAT_VERSION, "fingerprint": dict(fingerprint_params), "curves": curves,
            "compensation": compensation, "runs": runs, **meta}


def evaluate(cal: Mapping[str, Any], knobs: Mapping[str, float]) -> dict[str, float]:
    """Physical parameters for ``knobs`` (the calibrated mapper's core).

    With a grid of controlled runs over every combination of the knobs at a few levels
    (``cal["grid"]``), the interactions come from it: ``p = f(own) * G(knobs) / G(knobs,
    others at 0.5)`` (vorticity: ``f + G - G_0.5``), ``G`` multilinear in the other knobs and
    PCHIP along the own one (:func:`_apply_grid`); without one, from the separable
    compensation factors.  A refinement table multiplies (adds, for vorticity) last.

    Each parameter is then held monotone in its own knob (:func:`_monotone`): a refinement
    pass corrects each node by a measurement with a few seeds, and that noise must not make
    a knob reverse its parameter between two nodes (decision: docs/calibration.md,
    "Monotone by construction")."""

    out = {}
    for param, curve in cal["curves"].items():
        at = float(np.clip(knobs[curve["knob"]], 0.0, 1.0))
        raw = _raw(cal, param, knobs, np.append(MONOTONE_GRID, at))
        out[param] = max(_monotone(raw[:-1], raw[-1], at, INCREASING[param]), 0.0)
    return out


#: where :func:`evaluate` samples a parameter along its own knob to hold it monotone
MONOTONE_GRID = np.linspace(0.0, 1.0, 257)


def _monotone(on_grid: np.ndarray, value: float, knob: float, increasing: bool) -> float:
    """``value`` (the parameter at ``knob``) clipped into the monotone envelope of ``on_grid``
    (its values on :data:`MONOTONE_GRID`): the running extreme from knob 0 up to the grid
    point below the knob, and from 1 down to the one above.  A parameter already monotone is
    returned unchanged, bit for bit; any other is made monotone from one grid cell to the
    next (within a cell, 1/256 of the knob, it stays between the cell's ends)."""
    sign = 1.0 if increasing else -1.0
    up = np.maximum.accumulate(sign * on_grid)  # the envelope from knob 0 ...
    down = np.minimum.accumulate((sign * on_grid)[::-1])[::-1]  # ... and from knob 1
    # the knob's cell: MONOTONE_GRID[i] <= knob <= MONOTONE_GRID[i + 1]
    i = int(np.clip(np.searchsorted(MONOTONE_GRID, knob, side="right") - 1, 0, len(MONOTONE_GRID) - 2))
    lo, hi = up[i], max(up[i], down[i + 1])
    return float(sign * np.clip(sign * value, lo, hi))


def _raw(cal: Mapping[str, Any], param: str, knobs: Mapping[str, float], own_values: np.ndarray) -> np.ndarray:
    """``param`` before :func:`_monotone`, with its own knob at each of ``own_values`` and the
    other knobs at ``knobs``."""
    from scipy.interpolate import PchipInterpolator

    curve = cal["curves"][param]
    own = curve["knob"]
    x, y = np.array(curve["x"]), np.array(curve["y"])
    values = PchipInterpolator(x, y)(np.clip(own_values, x[0], x[-1]))
    grid = cal.get("grid")
    if grid is not None:
        values = _apply_grid(grid, param, own, knobs, own_values, values)
    else:
        for k, coef in cal["compensation"].get(param, {}).items():
            c = float(np.polyval(coef, knobs[k] - 0.5))
            values = values + c if param in ADDITIVE else values * max(0.05, c)
    refine = cal.get("refine")
    if refine is not None:
        c = _table_values(refine["levels"], refine["corrections"][param], knobs, own, own_values)
        values = values + c if param in ADDITIVE else values * np.exp(c)
    return np.asarray(values, float)


def _apply_grid(grid: Mapping[str, Any], param: str, own: str, knobs: Mapping[str, float],
                at: np.ndarray, value: np.ndarray) -> np.ndarray:
    """The interaction correction of ``value``, the own curve's values with the own knob at
    ``at`` and the others at ``knobs``: at each grid level of the own knob, the grid's value
    with the other knobs where they are against its value with them at 0.5 (multilinear in
    the other knobs), then interpolated smoothly (PCHIP) along the own knob, so the own
    curve gets no kink at the grid's levels."""
    from scipy.interpolate import PchipInterpolator

    levels = np.array(grid["levels"], float)
    corrections = []
    for level in levels:
        here = _grid_value(grid, param, {**knobs, own: level})
        there = _grid_value(grid, param, {**{k: 0.5 for k in knobs}, own: level})
        corrections.append(here - there if param in ADDITIVE else (here / there if there > 0 else 1.0))
    at = np.clip(at, levels[0], levels[-1])
    c = PchipInterpolator(levels, corrections)(at) if len(levels) > 2 else np.interp(at, levels, corrections)
    return value + c if param in ADDITIVE else value * np.maximum(0.05, c)


def _grid_value(grid: Mapping[str, Any], param: str, knobs: Mapping[str, float]) -> float:
    return _table_value(grid["levels"], grid["params"][param], knobs)


def knob_levels(levels) -> dict[str, list[float]]:
    """``levels`` as each knob's own list: one list for every knob, or ``{knob: list}``."""

    if isinstance(levels, Mapping):
        return {k: [float(v) for v in levels[k]] for k in KNOBS}
    return {k: [float(v) for v in levels] for k in KNOBS}


def _table_value(levels, table, knobs: Mapping[str, float]) -> float:
    """Multilinear interpolation of a table over every combination of the knobs at ``levels``
    (one list for every knob, or each knob's own)."""
    return float(_table_values(levels, table, knobs, KNOBS[0], np.array([knobs[KNOBS[0]]]))[0])


def _table_values(levels, table, knobs: Mapping[str, float], own: str, own_values: np.ndarray) -> np.ndarray:
    """:func:`_table_value` with the knob ``own`` at each of ``own_values``."""
    from scipy.interpolate import RegularGridInterpolator

    axes = [np.array(v, float) for v in knob_levels(levels).values()]
    points = np.empty((len(own_values), len(KNOBS)))
    for j, (k, a) in enumerate(zip(KNOBS, axes)):
        points[:, j] = np.clip(own_values if k == own else knobs[k], a[0], a[-1])
    return RegularGridInterpolator(axes, np.array(table, float))(points)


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


def grid_table(runs, levels) -> dict[str, Any]:

    index = {float(v): i for i, v in enumerate(levels)}
    shape = (len(levels),) * len(KNOBS)
    tables = {p: np.zeros(shape) for p in OWNER}
    for r in runs:
        at = tuple(index[float(r["knobs"][k])] for k in KNOBS)
        for p in OWNER:
            tables[p][at] = r["params"][p]
    return {"levels": [float(v) for v in levels], "params": {p: t.tolist() for p, t in tables.items()}}


# --------------------------------------------------------------------------- refinement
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
                     progress=None) -> dict[str, Any]:
    """The open-loop flame's Jacobian ``d(log ly, spread, swirl) / d(log c, log beta, eps)``
    at :data:`JACOBIAN_POINTS`, by central differences around ``cal``'s parameters with the
    same seeds on both sides (common random numbers: the flicker mostly cancels).  The
    curves' secants are total derivatives along controlled sweeps, where the other
    parameters moved too; measured this way, cooling moves the spread as much as buoyancy
    does, and vorticity widens it (README, "Measuring, calibrating, controlling")."""
    from . import measure as m

    path = path_for(cal)
    base = scene.with_changes(plugins={"mapper": "calibrated"}, overrides={"calibrated.file": str(path)})
    jobs = []
    for knobs in JACOBIAN_POINTS:
        at = base.with_changes(knobs=knobs)
        params = at.resolve().params
        for p in STEP_PARAMS:
            d = JACOBIAN_DELTA[p]
            for sign in (-1, 1):
                value = params[p] + sign * d if p in ADDITIVE else params[p] * math.exp(sign * d)
                jobs.append((at.with_changes(overrides={p: value}), "auto", seeds, 1))
    results = [_step_metrics(_metrics(r)) for r in parallel_map(m._measure_point, jobs, workers, progress)]
    matrices = []
    for i in range(len(JACOBIAN_POINTS)):
        rows = results[6 * i:6 * i + 6]
        columns = [(rows[2 * j + 1] - rows[2 * j]) / (2 * JACOBIAN_DELTA[p]) for j, p in enumerate(STEP_PARAMS)]
        matrices.append(np.array(columns).T.tolist())
    return {"points": list(JACOBIAN_POINTS), "delta": JACOBIAN_DELTA, "seeds": seeds, "matrices": matrices}


def jacobian(cal: Mapping[str, Any], knobs: Mapping[str, float]) -> np.ndarray:
    """The Newton step's Jacobian at ``knobs`` (rows :data:`STEP_METRICS`, columns
    :data:`STEP_PARAMS`).  Measured (``cal["jacobian"]``, :func:`measure_jacobian`):
    interpolated linearly in the knobs' mean between the points, held beyond them.  Without
    one, from the curves' secants (:func:`sensitivities`) on the diagonal and buoyancy
    lifting the flame (``ly ~ beta^0.7``, as in the controller)."""
    measured = cal.get("jacobian")
    if measured is not None:
        at = [float(np.mean(list(p.values()))) for p in measured["points"]]
        t = float(np.mean([knobs[k] for k in measured["points"][0]]))
        mats = np.array(measured["matrices"], float)
        return np.array([[np.interp(t, at, mats[:, i, j]) for j in range(3)] for i in range(3)])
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
    replacing one noise by another.  ``fresh`` counts every node as never measured (full
    steps), for when the steps so far were biased (a better Jacobian).  ``only``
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
                tables[p][c] = _table_value(previous["levels"], previous["corrections"][p], k)
            if not fresh and all(k[name] in old[name] for name in KNOBS):
                counts[c] = old_counts[tuple(old[name].index(k[name]) for name in KNOBS)]
    todo = [i for i, c in enumerate(combos) if not (only_new and counts[c] > 0)
            and all(nodes[i][k] in v for k, v in (only or {}).items())]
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


# --------------------------------------------------------------------------- running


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
