"""What the knobs promise: each knob's own metric, linear in the knob (issue 3).

``volume`` -> width, ``height`` -> ly, ``spread`` -> spread (width - 2R),
``turbulence`` -> the swirl metric (m/s).  The ranges below are what the calibrated mapper
and the feedback controller aim at; they were chosen inside what this solver can reach
with stable flames (see the README's "Visual parameters" section for the measurements):

- width 0.06 .. 0.16 of the domain (0.6 m .. 1.6 m) with spread at its lowest: volume sets
  the emitter radius open-loop, 2R = width*(volume) - spread*(0), which may go below the
  thesis's R_min = 0.5 m (a width below 2 R_min is otherwise unreachable); spread then widens
  the body on top of that, by design;
- ly 0.12 .. 0.50;
- spread 0.004 .. 0.030 (the thesis's table 3.6 spans 0.005 .. 0.073 with its own solver);
- swirl 1.0 .. 2.2 m/s (in the thesis's time): the low end sits above the natural swirl of
  the flames the other knobs make, so the vorticity has room to compensate; confinement
  becomes explosive above eps_vort ~ 0.05 here. With the stages of flamecli/sph/fire.py that
  natural swirl is 0.50 .. 0.76 m/s (knobs at 0.2 / 0.5 / 0.8), so 0.8 would leave the
  confinement nearly off at turbulence 0, a calm flame (docs/look.md, decision 8); that
  change waits for the recalibration it needs (the shipped calibration holds 1.0).
"""
from __future__ import annotations

from typing import Mapping

from .scene import KNOBS

#: The metric each knob is meant to move (in the order of :data:`flamecli.config.scene.KNOBS`) ...
OWN = dict(zip(KNOBS, ("width", "ly", "spread", "turbulence_metric")))
#: ... and the ones it must leave alone (issue 3)
LEAVE_ALONE = {"volume": ("ly", "turbulence_metric"), "height": ("width", "turbulence_metric"),
               "spread": ("ly", "turbulence_metric"), "turbulence": ("width", "ly")}

RANGES: dict[str, tuple[float, float]] = {
    "width": (0.06, 0.16),
    "ly": (0.12, 0.50),
    "spread": (0.004, 0.030),
    "turbulence_metric": (0.8, 2.2),
}


def target(knob: str, value: float) -> float:
    lo, hi = RANGES[OWN[knob]]
    return lo + value * (hi - lo)


def targets(knobs: Mapping[str, float]) -> dict[str, float]:
    """Target of each metric for the given knobs."""
    return {OWN[k]: target(k, knobs[k]) for k in OWN}


def emitter_radius(knobs: Mapping[str, float], domain_size: float) -> float:
    """Open-loop radius from volume alone: 2R = width*(volume) - spread*(0), normalised by the
    domain, so that width = 2R + spread grows with spread by design and volume alone sets R."""
    return 0.5 * (target("volume", knobs["volume"]) - RANGES["spread"][0]) * domain_size
