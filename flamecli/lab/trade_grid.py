"""What ``flame bench trade`` measures (:mod:`.trade`): the grid of settings, the sections,
and the one row every section writes (:data:`COLUMNS`)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

COLUMNS = ("section", "choice", "setting", "snapshot", "initial", "k", "dt", "steps", "stable",
           "seconds_per_step", "iterations_per_step", "error", "error_unit", "error_vs_exact",
           "time_error", "dt_lambda_max", "note")

SECTIONS = ("thermal", "pbf", "neighbours", "render")
CG_RTOLS = (1e-2, 1e-4, 1e-6, 1e-8, 1e-10)
AMG_RTOL = 1e-8


@dataclass(frozen=True)
class Grid:
    """What ``bench trade`` measures; :func:`quick_grid` and :func:`full_grid` are the two
    the command offers."""

    ks: tuple[float, ...]
    dts: tuple[float, ...]
    t_end: float  # simulated seconds of every thermal run
    snapshots: tuple[tuple[str, Mapping[str, float]], ...]  # (name, knobs) of the thesis preset
    snapshot_steps: int
    initials: tuple[str, ...]  # "flame", "random"
    cg_rtols: tuple[float, ...] = CG_RTOLS
    repeats: int = 3  # thermal: the fastest of this many runs
    pbf_iterations: tuple[int, ...] = tuple(range(1, 11))
    pbf_relaxations: tuple[float, ...] = (0.001, 1.0)
    pbf_preroll: int = 100
    pbf_steps: int = 50
    neighbour_preroll: int = 100
    neighbour_steps: int = 30
    render_sizes: tuple[tuple[int, int], ...] = ((256, 256), (512, 512))
    render_repeats: int = 5


def full_grid() -> Grid:
    return Grid(ks=(0.01, 0.1, 0.5, 3.0, 10.0, 30.0), dts=(0.0005, 0.001, 0.002, 0.005, 0.01),
                t_end=0.01, snapshots=(("default", {}), ("wide", {"volume": 1.0, "spread": 1.0, "turbulence": 1.0})),
                snapshot_steps=150, initials=("flame", "random"))


def quick_grid() -> Grid:
    return Grid(ks=(0.5, 30.0), dts=(0.001, 0.01), t_end=0.01, snapshots=(("default", {}),),
                snapshot_steps=150, initials=("flame", "random"), repeats=3,
                pbf_iterations=(1, 3, 10), pbf_relaxations=(0.001, 1.0), pbf_preroll=60, pbf_steps=20,
                neighbour_preroll=60, neighbour_steps=10, render_sizes=((128, 128),), render_repeats=3)


def new_row(**kw) -> dict[str, Any]:
    """A row of :data:`COLUMNS`: ``kw`` filled in, the rest None."""
    row = {c: None for c in COLUMNS}
    row.update(kw)
    return row


def max_abs(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b))) if len(a) else 0.0
