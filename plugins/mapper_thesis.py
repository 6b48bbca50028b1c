"""The thesis's mapper: eqs. 2.47-2.54 taken literally (Tashiro 2021, section 2.5).

The thesis's quantities are per 0.001 s step (``Delta_T`` in K per step, ``n_gene``
particles per step); they are returned as rates (K/s, 1/s) so that a change of ``dt``
keeps the flame's look (METHOD.md section 9 item 7).
"""
from __future__ import annotations

import math
from typing import Any, Mapping

from flamecli.params import Param
from flamecli.scene import THESIS_DT


class ThesisMapper:
    name = "thesis"
    params = (
        Param("r_min", 0.5, "R_min of eq. 2.47", "m", 0.001, 100.0),
        Param("r_max", 0.75, "R_max of eq. 2.47", "m", 0.001, 100.0),
        Param("n_min", 30.0, "n_min of eq. 2.48: particles per 0.001 s step at R_min", "", 0.0, 1e5),
        Param("tau", 8.0, "range of Delta_T (K per 0.001 s step) given to the height knob, "
              "eq. 2.53 (not stated in the thesis; decision: 8)", "K", 0.0, 100.0),
    )

    def __init__(self, r_min=0.5, r_max=0.75, n_min=30.0, tau=8.0):
        self.r_min, self.r_max, self.n_min, self.tau = r_min, r_max, n_min, tau

    def radius(self, volume: float) -> float:
        return self.r_min + volume * (self.r_max - self.r_min)  # eq. 2.47

    def particles_per_step(self, volume: float) -> float:
        return (self.radius(volume) / self.r_min) ** 2 * self.n_min  # eq. 2.48

    @staticmethod
    def beta(spread: float) -> float:
        l_ideal = 0.1 + 0.07 * spread  # eq. 2.50
        return (0.6 - math.sqrt(2.96 * l_ideal - 0.2912)) / 1.48  # eq. 2.51

    def delta_t(self, height: float, beta: float) -> float:
        return 3.66667 + 13.3333 * beta + self.tau / 2 - height * self.tau  # eqs. 2.52-2.53

    @staticmethod
    def eps_vort(turbulence: float) -> float:
        return 0.01 + 0.01 * turbulence  # eq. 2.54

    def physical(self, knobs: Mapping[str, float], fixed: Mapping[str, Any]) -> dict[str, Any]:
        beta = self.beta(knobs["spread"])
        return {
            "emitter_radius": self.radius(knobs["volume"]),
            "emission_rate": self.particles_per_step(knobs["volume"]) / THESIS_DT,
            "buoyancy": beta,
            "cooling_rate": max(0.0, self.delta_t(knobs["height"], beta)) / THESIS_DT,
            "vorticity": self.eps_vort(knobs["turbulence"]),
        }
