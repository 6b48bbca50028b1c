"""Feedback control of the flame's shape (the thesis's future work, chapter 4).

While the flame runs, a :class:`Controller` measures it every step, and every ``interval``
(a fraction of a particle lifetime) reduces the last lifetime's values the way
``flame measure`` does (the median for the sizes, the mean for the swirl) and corrects one
physical parameter per metric by integral action.  (A mean of the sizes would not do: the
box's spikes from strays skew it, and with the mean the spread loop settled 1.6-2.3% of the
spread's range below the measured median; `python docs/studies/control_study.py`.)

====================  ======================  ==========================================
metric (target)       parameter               update per control interval
====================  ======================  ==========================================
``ly``                ``cooling_rate``        ``log c += g * (ly - ly*) / ly*``
``spread``            ``buoyancy`` (beta)     ``log b -= g * (s* - s) / range_s``
``turbulence_metric`` ``vorticity`` (eps)     ``eps += g_v * eps_max * (w* - w) / range_w``
width                 ``emitter_radius``      open loop: 2R = width* - spread*
====================  ======================  ==========================================

``g`` is the gain per lifetime (0.35 by default) times the interval in lifetimes, divided
by ``1 + n / N`` after ``n`` corrections (``N`` = 15 lifetimes' worth): with the plant's
response delayed by about one lifetime, that loop gain settles without overshoot, and the
decreasing gain then averages the measurement noise (stochastic approximation) so the
parameters converge instead of wandering.  ``ly`` depends on cooling as about
``cooling^-2`` and on buoyancy as ``beta^0.7``; the buoyancy loop moves cooling along with
beta (feed-forward) so that spread corrections do not disturb the height.  Each parameter
is clamped to its bounds; a clamped parameter is *saturated*: the controller stops
pushing it (the integrator is the parameter itself, so there is no wind-up), reports it,
and never oscillates or diverges.  ``emitter_radius`` and ``emission_rate`` (n ~ R^2, eq.
2.48) are set once at the start: the floor is built for them.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..config import targets as tg
from ..metrics import lifetime, snapshot
from ..config.params import BadInput, Param, settings_of
from ..config.scene import to_scene_units

#: measured sensitivities of ly (d log ly / d log parameter) on this solver
LY_PER_COOLING = 2.0
LY_PER_BETA = 0.7

#: a loop has settled once its parameter stays this close to its final value (relative)
SETTLE_BAND = 0.02

#: the loops, in the order they correct (buoyancy's feed-forward into cooling comes first)
LOOPS = ("spread", "ly", "turbulence_metric")
PARAM_OF = {"ly": "cooling_rate", "spread": "buoyancy", "turbulence_metric": "vorticity"}

_UNITS = "in the thesis's time at resolution 1, as the calibration"
#: the controller's gains and bounds, settable as ``control.KEY`` (``--set control.gain=0.5``)
PARAMS = (
    Param("gain", 0.35, "integral gain per particle lifetime: the share of a loop's relative error "
          "corrected per lifetime", "", 0.0, 10.0, group="control"),
    Param("interval", 0.25, "particle lifetimes between corrections", "lifetimes", 0.0, 10.0, open_low=True,
          group="control"),
    Param("decay", 15.0, "lifetimes' worth of corrections after which the gain is halved (it is divided "
          "by 1 + n / (decay / interval) after n corrections, so it averages the flicker)", "lifetimes",
          0.0, 1e6, open_low=True, group="control"),
    Param("cooling_min", 500.0, f"lower bound of cooling_rate ({_UNITS})", "K/s", 0.0, 1e9, open_low=True,
          group="control"),
    Param("cooling_max", 60000.0, f"upper bound of cooling_rate ({_UNITS})", "K/s", 0.0, 1e9, open_low=True,
          group="control"),
    Param("buoyancy_min", 0.02, "lower bound of buoyancy (beta of eq. 2.12)", "", 0.0, 1e3, open_low=True,
          group="control"),
    Param("buoyancy_max", 2.0, "upper bound of buoyancy (beta of eq. 2.12)", "", 0.0, 1e3, open_low=True,
          group="control"),
    Param("vorticity_max", 0.05, f"upper bound of vorticity (eps_vort, {_UNITS}) and the scale of its "
          "steps; confinement above about 0.05 blows the flame apart on this solver (METHOD.md 9.6)", "",
          0.0, 1.0, open_low=True, group="control"),
)


@dataclass
class LoopState:
    metric: str
    param: str
    target: float
    value: float | None = None  # the last lifetime's median (sizes) or mean (swirl)
    recent: deque = field(default_factory=deque)  # this lifetime's per-step measurements
    saturated: bool = False
    history: list = field(default_factory=list)  # (step, reduced metric, parameter)


class Controller:
    """Integral feedback on cooling, buoyancy and vorticity towards the knobs' targets.

    An observer of the run (``flame simulate --control``): :meth:`prepare` sets the open-loop
    emitter before the floor is built, :meth:`observe` measures and corrects after every
    step, :meth:`report` says where each loop stands.  It is registered as the ``control``
    plugin of the kind ``observer``, so its :data:`PARAMS` are ``control.KEY``."""

    name = "control"
    params = PARAMS
    adjusts = tuple(PARAM_OF.values())  # the parameters it changes while the flame runs

    def __init__(self, knobs: Mapping[str, float] | None = None, *, loops: tuple[str, ...] = LOOPS,
                 target_values: Mapping[str, float] | None = None, **settings: Any):
        s = settings_of(self.name, self.params, settings)
        for low, high in (("cooling_min", "cooling_max"), ("buoyancy_min", "buoyancy_max")):
            if s[low] >= s[high]:
                raise BadInput(f"control.{low} = {s[low]:g} must be below control.{high} = {s[high]:g}")
        self.gain = s["gain"]
        self.interval_lifetimes = s["interval"]
        self.vorticity_max = s["vorticity_max"]
        self.bounds = {"cooling_rate": (s["cooling_min"], s["cooling_max"]),
                       "buoyancy": (s["buoyancy_min"], s["buoyancy_max"]),
                       "vorticity": (0.0, s["vorticity_max"])}
        self._loop_names = loops
        self._target_values = dict(target_values or {})
        self._next = None
        self._interval = None
        self._feedforward = 0.0
        self._dt = None
        self.corrections = 0
        self.decay_corrections = s["decay"] / s["interval"]
        if knobs is not None:
            self.set_knobs(knobs)

    def set_knobs(self, knobs: Mapping[str, float]) -> None:
        """Aim the loops at ``knobs``' targets (or the ``target_values`` given)."""
        self.knobs = dict(knobs)
        self.targets = {**tg.targets(knobs), **self._target_values}
        self.loops = {m: LoopState(m, PARAM_OF[m], self.targets[m]) for m in self._loop_names}

    def prepare(self, params: dict[str, Any], knobs: Mapping[str, float]) -> None:
        """Before the run: aim at ``knobs`` and set the open-loop emitter in ``params``."""
        self.set_knobs(knobs)
        self.apply_open_loop(params)

    # ------------------------------------------------------------------ set-up
    def apply_open_loop(self, params: dict[str, Any], base_rate_per_area: float | None = None) -> None:
        """Set the emitter radius from the targets, and the emission rate with n ~ R^2."""
        radius = tg.emitter_radius(self.knobs, params["domain_size"])
        if base_rate_per_area is None:
            base_rate_per_area = params["emission_rate"] / params["emitter_radius"] ** 2
        params["emitter_radius"] = radius
        params["emission_rate"] = base_rate_per_area * radius ** 2

    # ------------------------------------------------------------------ the loop
    def observe(self, sim) -> None:
        """After each step: measure, and correct every ``interval``.  It counts the step just
        taken from 0 and its start time (a controller that corrects after step n changes
        step n + 1 onward)."""
        p = sim.params
        tau = lifetime(p)
        self._dt = p["dt"]
        step = sim.step_index - 1
        if self._interval is None:
            self._interval = max(1, int(round(self.interval_lifetimes * tau / p["dt"])))
            self._next = step + self._interval
        # the last lifetime's values, reduced as `flame measure` reduces them
        keep = max(1, int(round(tau / p["dt"]))) if math.isfinite(tau) else 1
        metrics = snapshot(sim)
        for loop in self.loops.values():
            loop.recent.append(metrics[loop.metric])
            while len(loop.recent) > keep:
                loop.recent.popleft()
        if step < self._next:
            return
        for loop in self.loops.values():
            reduce = np.mean if loop.metric == "turbulence_metric" else np.median
            loop.value = float(reduce(loop.recent))
        # wait one lifetime before the first correction: the flame must exist first
        if step * p["dt"] < tau:
            self._next = step + self._interval
            return
        # decreasing gain (stochastic approximation): fast at first, then it averages the
        # measurement noise instead of following it, so the parameters converge
        g = self.gain * self.interval_lifetimes / (1.0 + self.corrections / self.decay_corrections)
        self.corrections += 1
        # the gains, bounds and steps are in the thesis's time at resolution 1 (as the
        # calibration is)
        thesis_units = to_scene_units(p, p, inverse=True)
        for loop in self.loops.values():
            self._correct(loop, thesis_units, g)
            p[loop.param] = to_scene_units({loop.param: thesis_units[loop.param]}, p)[loop.param]
            loop.history.append((step, loop.value, p[loop.param]))
        # the interval follows the lifetime as cooling changes
        self._interval = max(1, int(round(self.interval_lifetimes * lifetime(p) / p["dt"])))
        self._next = step + self._interval

    __call__ = observe  # a callback for ``Simulation.run`` too

    def _correct(self, loop: LoopState, p: dict[str, Any], g: float) -> None:
        lo, hi = self.bounds[loop.param]
        target, value = loop.target, loop.value
        if loop.param == "cooling_rate":
            # ly ~ cooling^-2 (measured), so the log-gain is divided by 2
            step = g * (value - target) / target / LY_PER_COOLING
            new = p["cooling_rate"] * math.exp(float(np.clip(step, -0.3, 0.3)) + self._feedforward)
            self._feedforward = 0.0
        elif loop.param == "buoyancy":
            lo_s, hi_s = tg.RANGES["spread"]
            step = g * (target - value) / (hi_s - lo_s)
            log_step = -float(np.clip(step, -0.3, 0.3))
            new = p["buoyancy"] * math.exp(log_step)
            new_c = min(max(new, lo), hi)
            # decoupling: ly ~ beta^0.7, so hold ly by moving cooling with beta
            self._feedforward = LY_PER_BETA / LY_PER_COOLING * math.log(new_c / p["buoyancy"])
        else:
            lo_w, hi_w = tg.RANGES["turbulence_metric"]
            step = g * (target - value) / (hi_w - lo_w)
            new = p["vorticity"] + self.vorticity_max * float(np.clip(step, -0.1, 0.1))
        clamped = min(max(new, lo), hi)
        loop.saturated = clamped != new or (clamped in (lo, hi) and _pushing_out(loop, clamped, lo, hi, step))
        p[loop.param] = clamped

    def report(self) -> dict[str, Any]:
        return {
            "targets": dict(self.targets),
            "loops": {m: {"param": l.param, "target": l.target, "measured": l.value, "saturated": l.saturated,
                          "error": None if l.value is None else l.value - l.target,
                          "settled_after_s": self.settled_after(m),
                          "param_value": l.history[-1][2] if l.history else None}
                      for m, l in self.loops.items()},
            "saturated": [m for m, l in self.loops.items() if l.saturated],
            "settle_band": SETTLE_BAND,
        }

    def settled_after(self, metric: str) -> float | None:
        """Simulated seconds after which the loop's parameter stayed within ``SETTLE_BAND``
        (relative) of its final value: the loop has stopped moving, and the metric then
        averages onto its target (its per-lifetime value keeps the flame's own flicker,
        4-6% of the spread's range and 3% of the swirl's, so the metric itself is no clock).
        None while it is still moving at the end of the run."""
        loop = self.loops[metric]
        if not loop.history or self._dt is None:
            return None
        final = loop.history[-1][2]
        settled = 0
        for i, (_, _, value) in enumerate(loop.history):
            if abs(value - final) > SETTLE_BAND * abs(final):
                settled = i + 1
        if settled >= len(loop.history) - 1:
            return None  # still moving at the end of the run (or one correction only)
        return loop.history[settled][0] * self._dt


def _pushing_out(loop: LoopState, value: float, lo: float, hi: float, step: float) -> bool:
    """At a bound and the error still pushes past it."""
    if loop.param == "cooling_rate":
        return (value == hi and step > 0) or (value == lo and step < 0)
    if loop.param == "buoyancy":
        return (value == lo and step > 0) or (value == hi and step < 0)
    return (value == hi and step > 0) or (value == lo and step < 0)
