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

This module is the calibration itself (the file, the fit, :func:`evaluate`, which the
calibrated mapper runs); the runs it is made from are :mod:`.calibration_sweeps`, the
refinement :mod:`.calibration_refine`, and :mod:`.calibration_run` orders them.
"""
from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..errors import FlameWarning
from ..config.scene import CORE_PARAMS, KNOBS

OWNER = {"cooling_rate": "height", "buoyancy": "spread", "vorticity": "turbulence"}
INCREASING = {"cooling_rate": False, "buoyancy": False, "vorticity": True}
#: compensation that adds instead of multiplying: a flame's natural swirl adds to what
#: confinement makes, so the vorticity a knob needs shifts rather than scales
ADDITIVE = {"vorticity"}
FORMAT_VERSION = 1

#: settings a calibration depends on: every core parameter the mapper does not set, except
#: time-step-like numerics that the rates already make irrelevant and drawing-only ones
_NOT_FINGERPRINTED = {"dt", "particle_radius", "temperature_tolerance", "reorder_every", "emitter_radius", "emission_rate",
                      "buoyancy", "cooling_rate", "vorticity", "time_scale", "puffing", "curl_noise",
                      "surface_cooling", "resolution"}  # a calibration holds at every resolution (tested)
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
    return table_value(grid["levels"], grid["params"][param], knobs)


def knob_levels(levels) -> dict[str, list[float]]:
    """``levels`` as each knob's own list: one list for every knob, or ``{knob: list}``."""

    if isinstance(levels, Mapping):
        return {k: [float(v) for v in levels[k]] for k in KNOBS}
    return {k: [float(v) for v in levels] for k in KNOBS}


def table_value(levels, table, knobs: Mapping[str, float]) -> float:
    """Multilinear interpolation of a table over every combination of the knobs at ``levels``
    (one list for every knob, or each knob's own)."""
    return float(_table_values(levels, table, knobs, KNOBS[0], np.array([knobs[KNOBS[0]]]))[0])


def _table_values(levels, table, knobs: Mapping[str, float], own: str, own_values: np.ndarray) -> np.ndarray:
    """:func:`table_value` with the knob ``own`` at each of ``own_values``."""
    from scipy.interpolate import RegularGridInterpolator

    axes = [np.array(v, float) for v in knob_levels(levels).values()]
    points = np.empty((len(own_values), len(KNOBS)))
    for j, (k, a) in enumerate(zip(KNOBS, axes)):
        points[:, j] = np.clip(own_values if k == own else knobs[k], a[0], a[-1])
    return RegularGridInterpolator(axes, np.array(table, float))(points)


def grid_table(runs, levels) -> dict[str, Any]:
    """The controlled grid runs (:func:`~flamecli.lab.calibration_sweeps.grid_runs`) as a table
    of each parameter over the knobs' levels (what :func:`evaluate` interpolates)."""
    index = {float(v): i for i, v in enumerate(levels)}
    shape = (len(levels),) * len(KNOBS)
    tables = {p: np.zeros(shape) for p in OWNER}
    for r in runs:
        at = tuple(index[float(r["knobs"][k])] for k in KNOBS)
        for p in OWNER:
            tables[p][at] = r["params"][p]
    return {"levels": [float(v) for v in levels], "params": {p: t.tolist() for p, t in tables.items()}}
