"""The thesis's mapper: eqs. 2.47-2.54 taken literally (Tashiro 2021, section 2.5), through
the pure functions of :mod:`flamecli.config.thesis`.

The thesis's quantities are per 0.001 s step (``Delta_T`` in K per step, ``n_gene``
particles per step); they are returned as rates (K/s, 1/s) so that a change of ``dt``
keeps the flame's look (METHOD.md section 9 item 7).
"""
from __future__ import annotations

from typing import Any, Mapping

from flamecli.config import thesis
from flamecli.config.params import Param, settings_of


class ThesisMapper:
    name = "thesis"
    params = (
        Param("r_min", thesis.R_MIN, "R_min of eq. 2.47", "m", 0.001, 100.0),
        Param("r_max", thesis.R_MAX, "R_max of eq. 2.47", "m", 0.001, 100.0),
        Param("n_min", thesis.N_MIN, "n_min of eq. 2.48: particles per 0.001 s step at R_min", "", 0.0, 1e5),
        Param("tau", thesis.TAU, "range of Delta_T (K per 0.001 s step) given to the height knob, "
              "eq. 2.53 (not stated in the thesis; decision: 8)", "K", 0.0, 100.0),
    )

    def __init__(self, **settings):
        s = settings_of(self.name, self.params, settings)
        self.r_min, self.r_max, self.n_min, self.tau = s["r_min"], s["r_max"], s["n_min"], s["tau"]

    def radius(self, volume: float) -> float:
        return thesis.radius(volume, self.r_min, self.r_max)  # eq. 2.47

    def particles_per_step(self, volume: float) -> float:
        return thesis.particles_per_step(volume, self.r_min, self.r_max, self.n_min)  # eq. 2.48

    beta = staticmethod(thesis.beta)  # eqs. 2.49-2.51
    eps_vort = staticmethod(thesis.eps_vort)  # eq. 2.54

    def delta_t(self, height: float, beta: float) -> float:
        return thesis.delta_t(height, beta, self.tau)  # eqs. 2.52-2.53

    def physical(self, knobs: Mapping[str, float], fixed: Mapping[str, Any]) -> dict[str, Any]:
        return thesis.physical(knobs, self.r_min, self.r_max, self.n_min, self.tau)
