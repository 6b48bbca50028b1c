"""The sections of ``flame bench trade`` (:mod:`.trade`) measured on running flames (``pbf``:
density-constraint iterations; ``neighbours``: every neighbour search, which must give
bit-identical runs) and ``render``, the renderers' own benchmark."""
from __future__ import annotations

import math
import statistics
from typing import Any, Callable

import numpy as np

from .trade_grid import Grid, max_abs, new_row, quick_grid


class _StepClock:
    """Step callback keeping each step's wall seconds and one stage's seconds; the sections
    report medians, which a busy machine's occasional stalls do not move."""

    def __init__(self, sim, stage: str):
        self.stage_name = stage
        self._wall = sim.stats.wall_seconds
        self._stage = sim.stats.stage_seconds[stage]
        self.wall: list[float] = []
        self.stage: list[float] = []

    def __call__(self, sim) -> None:
        st = sim.stats
        self.wall.append(st.wall_seconds - self._wall)
        self.stage.append(st.stage_seconds[self.stage_name] - self._stage)
        self._wall, self._stage = st.wall_seconds, st.stage_seconds[self.stage_name]


def pbf_rows(grid: Grid, *, preset: str = "thesis", threads: int | None = None, seed: int = 0,
             progress: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """The ``pbf`` section: one running flame per (relaxation, iteration count)."""
    from ..config.presets import load_preset
    from ..solver import Simulation

    rows = []
    base = load_preset(preset).with_changes(seed=seed)
    for relax in grid.pbf_relaxations:
        for its in grid.pbf_iterations:
            if progress:
                progress(f"pbf: relaxation {relax:g}, {its} iterations")
            sim = Simulation(base.with_changes(overrides={"pbf_iterations": its, "pbf_relaxation": relax}),
                             threads=threads)
            sim.run(grid.pbf_preroll)
            first, last = [], []
            clock = _StepClock(sim, "density_constraint")

            def collect(s) -> None:
                clock(s)
                if s.stats.density_error:
                    first.append(s.stats.density_error[0])
                    last.append(s.stats.density_error[-1])

            sim.run(grid.pbf_steps, callback=collect)
            steps = grid.pbf_steps
            pbf_secs = statistics.median(clock.stage)
            rows.append(new_row(section="pbf", choice=f"relaxation {relax:g}", setting=f"iterations={its}",
                                snapshot=preset, steps=steps, stable=True, dt=sim.dt,
                                seconds_per_step=statistics.median(clock.wall), iterations_per_step=its,
                                error=statistics.fmean(last) if last else None, error_unit="mean |C|",
                                note=(f"density_constraint {1e3 * pbf_secs:.2f} ms/step; first iteration "
                                      f"{statistics.fmean(first):.4f}; {sim.state.n} particles" if first else None)))
    return rows


def neighbour_rows(grid: Grid, *, preset: str = "thesis", threads: int | None = None, seed: int = 0,
                   progress: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """The ``neighbours`` section: the same flame with every neighbour plugin, which must give
    bit-identical runs (rows are by ascending j, so every sum is taken in the same order)."""
    from ..plugins import registry
    from ..config.presets import load_preset
    from ..solver import Simulation

    rows = []
    reference = None
    base = load_preset(preset).with_changes(seed=seed)
    for name in registry().names("neighbours"):
        if progress:
            progress(f"neighbours: {name}")
        sim = Simulation(base.with_changes(plugins={"neighbours": name}), threads=threads)
        sim.run(grid.neighbour_preroll)
        clock = _StepClock(sim, "neighbours")
        sim.run(grid.neighbour_steps, callback=clock)
        steps = grid.neighbour_steps
        state = (np.array(sim.state.x), np.array(sim.state.T))
        if reference is None:
            reference = (name, state)
            diff, same = 0.0, True
        else:
            same = state[0].shape == reference[1][0].shape and all(
                np.array_equal(a, b) for a, b in zip(state, reference[1]))
            diff = (max(max_abs(state[0].ravel(), reference[1][0].ravel()), max_abs(state[1], reference[1][1]))
                    if state[0].shape == reference[1][0].shape else math.inf)
        rows.append(new_row(section="neighbours", choice=name, setting="", snapshot=preset, steps=steps,
                            stable=same, dt=sim.dt,
                            seconds_per_step=statistics.median(clock.stage),
                            error=diff, error_unit="max |difference| from " + reference[0],
                            note=(f"whole step {1e3 * statistics.median(clock.wall):.2f} ms; "
                                  f"{sim.state.n} particles; " + ("identical" if same else "DIFFERS"))))
    return rows


def render_rows(grid: Grid | None = None) -> list[dict[str, Any]]:
    """The ``render`` section from :func:`flamecli.render.bench.bench_render`; ``[]`` when
    :mod:`flamecli.render` is not installed."""
    grid = grid or quick_grid()
    try:
        from ..render.bench import bench_render
    except ImportError:
        return []
    try:
        result = bench_render(sizes=grid.render_sizes, repeats=grid.render_repeats)
    except Exception as exc:  # the renderer is optional here: say why, keep the other sections
        return [new_row(section="render", choice="-", stable=False, note=f"render bench failed: {type(exc).__name__}: {exc}")]
    rows = []
    for c in result.get("cases", []):
        renderer, size = c.get("renderer", "?"), c.get("size")
        if "skipped" in c or c.get("ms_per_frame") is None:
            rows.append(new_row(section="render", choice=renderer, setting=size, stable=False,
                                note=f"skipped: {c.get('skipped', 'no timing reported')}"))
            continue
        settings = ",".join(f"{k}={v}" for k, v in (c.get("settings") or {}).items())
        first = c.get("first_frame_ms")
        rows.append(new_row(section="render", choice=renderer, setting=f"{size} {c.get('quality', '')}".strip(),
                            stable=True, seconds_per_step=float(c["ms_per_frame"]) / 1e3, error=c.get("error_percent"),
                            error_unit="% mean |RGBA| difference from the reference",
                            note=settings + (f"; first frame {first:.0f} ms" if first is not None else "")))
    return rows
