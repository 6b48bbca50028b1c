"""The thesis's visual-parameter mapping, eqs. 2.47-2.54 (Tashiro 2021, section 2.5), as pure
functions of the knobs.

The ``thesis`` mapper plugin (plugins/mappers/thesis.py) is these functions with its
parameters; the scene's declared defaults of the mapped parameters are their values at the
knobs' defaults (flamecli/config/scene.py), so neither types the other's numbers.  The thesis's
quantities are per 0.001 s step (``Delta_T`` in K per step, ``n_gene`` particles per step);
:func:`physical` returns rates (K/s, 1/s) so that a change of ``dt`` keeps the flame's look
(METHOD.md section 9 item 7).  Imports nothing of flamecli.
"""
from __future__ import annotations

import math
from typing import Mapping

#: Thesis step length (table 3.2).  Per-step quantities of the thesis (Delta_T, n_gene)
#: are per this step; the mapper converts them to rates (METHOD.md section 9 item 7).
THESIS_DT = 0.001

R_MIN = 0.5  # m, eq. 2.47
R_MAX = 0.75  # m, eq. 2.47
N_MIN = 30.0  # particles per 0.001 s step at R_MIN, eq. 2.48
TAU = 8.0  # K per 0.001 s step: the range of Delta_T given to height, eq. 2.53 (not stated; decision)


def radius(volume: float, r_min: float = R_MIN, r_max: float = R_MAX) -> float:
    return r_min + volume * (r_max - r_min)  # eq. 2.47


def particles_per_step(volume: float, r_min: float = R_MIN, r_max: float = R_MAX, n_min: float = N_MIN) -> float:
    return (radius(volume, r_min, r_max) / r_min) ** 2 * n_min  # eq. 2.48


def beta(spread: float) -> float:
    l_ideal = 0.1 + 0.07 * spread  # eq. 2.50
    return (0.6 - math.sqrt(2.96 * l_ideal - 0.2912)) / 1.48  # eq. 2.51


def delta_t(height: float, beta_value: float, tau: float = TAU) -> float:
    return 3.66667 + 13.3333 * beta_value + tau / 2 - height * tau  # eqs. 2.52-2.53


def eps_vort(turbulence: float) -> float:
    return 0.01 + 0.01 * turbulence  # eq. 2.54


def physical(knobs: Mapping[str, float], r_min: float = R_MIN, r_max: float = R_MAX, n_min: float = N_MIN,
             tau: float = TAU) -> dict[str, float]:
    """The physical parameters of eqs. 2.47-2.54 for ``knobs``, per second."""
    b = beta(knobs["spread"])
    return {
        "emitter_radius": radius(knobs["volume"], r_min, r_max),
        "emission_rate": particles_per_step(knobs["volume"], r_min, r_max, n_min) / THESIS_DT,
        "buoyancy": b,
        "cooling_rate": max(0.0, delta_t(knobs["height"], b, tau)) / THESIS_DT,
        "vorticity": eps_vort(knobs["turbulence"]),
    }
