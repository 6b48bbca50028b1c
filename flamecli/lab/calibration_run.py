"""``flame calibrate`` as a procedure: settings, the refinement plan, the checks made before any
work, and the run (controlled runs, grid, Jacobian, refinement passes, check sweeps).

The numerics live in :mod:`flamecli.lab.calibration`; this module only orders them, so the CLI
command is options in and a report out.  A run resumes from a calibration file
(``start_from``): the controlled runs are skipped, the file's grid, Jacobian and refinement
so far are kept, and the plan says which nodes the next passes measure.

A refinement plan is a small TOML file (``flame calibrate --plan FILE``)::

    levels = [0, 0.5, 0.75, 1]      # every knob's node levels (default: the file's, or the grid's)
    only_new = true                 # measure only nodes never measured before
    fresh = false                   # first pass: full Newton steps (after the Jacobian changed)
    jacobian_turbulence = 1.0       # measure the Jacobian's face at this turbulence first
    [knob_levels]                   # one knob's own levels (the others keep `levels`)
    spread = [0, 0.25, 0.5, 0.75, 1]
    [only]                          # measure only the nodes with these knobs at these levels
    height = [0, 0.25]
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from . import calibration as cal
from . import calibration_refine as refinement
from . import calibration_sweeps as sweeps
from ..config.params import BadInput
from ..config.scene import KNOBS

PLAN_KEYS = {"levels": "list", "knob_levels": "table", "only": "table", "only_new": "bool", "fresh": "bool",
             "jacobian_turbulence": "number"}


@dataclass(frozen=True)
class Settings:
    """The sizes of a calibration run (the CLI's options, with its defaults)."""
    points: int = 6  # controlled runs per knob
    lifetimes: float = sweeps.SETTLE_LIFETIMES  # length of each controlled run
    grid_levels: int = 3  # controlled runs at every combination of this many levels (0: none)
    refine_passes: int = 1
    refine_seeds: int = 5
    jacobian_seeds: int = 4  # 0: the curves' secants
    check_points: int = 6  # per knob, before/after (0: no check sweeps)
    check_seeds: int = 2


@dataclass(frozen=True)
class RefinePlan:
    """Which grid nodes the refinement passes measure (see the module's docstring)."""
    levels: dict[str, list[float]] | None = None  # None: the levels so far
    only: dict[str, set[float]] = field(default_factory=dict)
    only_new: bool = False
    fresh: bool = False
    jacobian_turbulence: float | None = None  # measure the Jacobian's face there first


def _levels(where: str, values: Any) -> list[float]:
    if not isinstance(values, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                               for v in values):
        raise BadInput(f"{where} = {values!r}: expected a list of numbers, e.g. [0, 0.5, 1]")
    out = sorted({float(v) for v in values})
    if len(out) < 2 or out[0] != 0.0 or out[-1] != 1.0 or not all(0.0 <= v <= 1.0 for v in out):
        raise BadInput(f"{where} = {values!r}: need at least 0 and 1, all within [0, 1] (no NaN)")
    return out


def _knob_table(where: str, table: Any) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise BadInput(f"{where}: expected a table of KNOB = [levels], got {table!r:.40}")
    for knob in table:
        if knob not in KNOBS:
            raise BadInput(f"{where}.{knob}: unknown knob; allowed: {', '.join(KNOBS)}")
    return table


def plan_from_mapping(data: Mapping[str, Any], default_levels: Mapping[str, list[float]],
                      source: str = "--plan") -> RefinePlan:
    """The plan in ``data`` (a parsed plan file), checked against ``default_levels`` (the
    levels so far): unknown keys, knobs and levels outside the refinement's fail, named."""
    for key, value in data.items():
        if key not in PLAN_KEYS:
            raise BadInput(f"{source}: unknown key {key!r}; allowed: {', '.join(PLAN_KEYS)}")
        if PLAN_KEYS[key] == "bool" and not isinstance(value, bool):
            raise BadInput(f"{source}: {key} = {value!r}: expected true or false")
    chosen = {k: list(v) for k, v in default_levels.items()}
    if "levels" in data:
        chosen = cal.knob_levels(_levels(f"{source}: levels", data["levels"]))
    for knob, values in _knob_table(f"{source}: knob_levels", data.get("knob_levels", {})).items():
        chosen[knob] = _levels(f"{source}: knob_levels.{knob}", values)
    only = {}
    for knob, values in _knob_table(f"{source}: only", data.get("only", {})).items():
        if not isinstance(values, list) or not values or not all(isinstance(v, (int, float)) for v in values) \
                or not {float(v) for v in values} <= set(chosen[knob]):
            raise BadInput(f"{source}: only.{knob} = {values!r}: expected levels among the refinement's: "
                           f"{chosen[knob]}")
        only[knob] = {float(v) for v in values}
    fresh, only_new = bool(data.get("fresh", False)), bool(data.get("only_new", False))
    if fresh and only_new:
        raise BadInput(f"{source}: fresh measures every node; it cannot go with only_new")
    face = data.get("jacobian_turbulence")
    top = max(p["turbulence"] for p in refinement.JACOBIAN_POINTS)
    if face is not None and (isinstance(face, bool) or not isinstance(face, (int, float))
                             or not top < float(face) <= 1.0):
        raise BadInput(f"{source}: jacobian_turbulence = {face!r}: expected a number in ({top}, 1], "
                       f"above the diagonal's highest turbulence")
    changed = "levels" in data or "knob_levels" in data
    return RefinePlan(chosen if changed else None, only, only_new, fresh,
                      None if face is None else float(face))


def load_plan(path: str | Path, default_levels: Mapping[str, list[float]]) -> RefinePlan:
    """:func:`plan_from_mapping` of the TOML file ``path``."""
    from ..io import read_text

    try:
        data = tomllib.loads(read_text(Path(path), "plan file"))
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"--plan {path}: not valid TOML: {exc}") from None
    return plan_from_mapping(data, default_levels, f"--plan {path}")


@dataclass(frozen=True)
class Job:
    """A calibration checked before any work: what to run and how much of it there is."""
    scene: Any  # the scene through the thesis mapper, uncontrolled
    settings: Settings
    plan: RefinePlan
    start: dict[str, Any] | None  # the calibration resumed from, or None
    total: int  # measurements and runs, for a progress bar
    largest_params: Mapping[str, Any]  # every knob at 1: the memory check's flame
    memory_seconds: float  # the longest run, in simulated seconds

    @property
    def measures_jacobian(self) -> bool:
        s = self.settings
        return bool(s.refine_passes and s.jacobian_seeds and not (self.start and "jacobian" in self.start))

    @property
    def measures_face(self) -> bool:
        return bool(self.settings.refine_passes and self.plan.jacobian_turbulence is not None)


def prepare(scene, settings: Settings = Settings(), *, plan: str | Path | Mapping[str, Any] | None = None,
            start_from: str | Path | None = None) -> Job:
    """Check everything (``BadInput``, naming the option) before a run of perhaps an hour."""
    from .measure import lifetime

    # decision: the mapper is calibrated at resolution 1, whatever the preset renders at (the
    # presets' 4 would make the hour four); the calibration is used at every resolution
    scene = scene.with_changes(plugins={"mapper": "thesis"}, control=False, overrides={"resolution": 1.0})
    resolved = scene.resolve()
    if settings.grid_levels == 1:
        raise BadInput(f"--grid-levels {settings.grid_levels}: 0, or at least 2")
    if settings.check_points == 1:
        raise BadInput(f"--check-points {settings.check_points}: 0 (no check sweeps), or at least 2")
    start = None
    if start_from:
        start = cal.load(start_from)
        settings = replace(settings, grid_levels=len(start["grid"]["levels"]) if "grid" in start else 0)
        # both in the thesis's time, as the mapper compares them (resolved.params are in seconds)
        current = cal.fingerprint(resolved.params)
        stale = cal.mismatches(start["fingerprint"], {**current, "time_scale": resolved["time_scale"]})
        if stale:
            raise BadInput(f"--start-from {start_from}: fitted for other solver settings ({'; '.join(stale)})")
        # it matched every setting it records; a setting added since, or dropped, is recorded
        # as this run measures it
        start["fingerprint"] = {k: start["fingerprint"].get(k, v) for k, v in current.items()}
    if settings.refine_passes and not settings.grid_levels:
        raise BadInput("--refine needs a grid (--grid-levels 2 or more): it corrects the grid's nodes")
    old_levels = cal.knob_levels((start.get("refine") or start["grid"])["levels"]) if start and "grid" in start \
        else None
    defaults = old_levels or cal.knob_levels([float(v) for v in np.linspace(0, 1, max(settings.grid_levels, 2))])
    if plan is None:
        chosen = RefinePlan()
    elif isinstance(plan, Mapping):
        chosen = plan_from_mapping(plan, defaults)
    else:
        chosen = load_plan(plan, defaults)
    if chosen.jacobian_turbulence is not None and not (settings.jacobian_seeds and settings.refine_passes):
        # measured with the diagonal's seeds, for the passes that use it
        raise BadInput("--plan: jacobian_turbulence needs --jacobian-seeds 1 or more and --refine 1 or more")
    largest = scene.with_changes(knobs={k: 1.0 for k in KNOBS}).resolve()
    tau = lifetime(largest.params)
    job = Job(scene, settings, chosen, start, 0, largest.params,
              settings.lifetimes * (tau if math.isfinite(tau) else 0.05))
    return replace(job, total=_total(job, defaults, old_levels))


def _total(job: Job, defaults, old_levels) -> int:
    s, plan = job.settings, job.plan
    levels = plan.levels or defaults
    counted = {k: plan.only.get(k, levels[k]) for k in KNOBS}
    nodes = int(np.prod([len(v) for v in counted.values()]))
    if plan.only_new and old_levels and plan.levels:
        nodes -= int(np.prod([len(set(counted[k]) & set(old_levels[k])) for k in KNOBS]))
    runs = 0 if job.start else 4 * s.points + s.grid_levels ** 4
    return (runs + s.refine_passes * nodes + (2 * 4 * s.check_points if s.check_points else 0)
            + (6 * len(refinement.JACOBIAN_POINTS) if job.measures_jacobian else 0)
            + (6 * len(refinement.JACOBIAN_POINTS) if job.measures_face else 0))


def run(job: Job, workers, progress: Callable[[int], None] | None = None,
        scratch: str | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run ``job`` on ``workers`` (a count or an executor): returns the calibration and the
    report (``saturated_runs``, ``refine_residuals``, the ``before``/``after`` check rows).
    ``scratch`` is the folder where the workers can read the calibrations being refined."""
    import copy
    import json
    import os
    import tempfile

    from .. import __version__

    s, scene = job.settings, job.scene
    result: dict[str, Any] = {"saturated_runs": []}
    data = job.start
    if data is None:
        runs = sweeps.run_controlled(scene, s.points, workers, s.lifetimes, progress)
        resolved = scene.resolve()
        data = cal.fit(runs, cal.fingerprint(resolved.params),
                       {"emission_per_area": resolved["emission_rate"] / resolved["emitter_radius"] ** 2,
                        "points": s.points, "lifetimes": s.lifetimes, "flamecli_version": __version__,
                        "preset": scene.name})
        result["saturated_runs"] = [r for r in runs if r["saturated"]]
        if s.grid_levels:
            levels = [float(v) for v in np.linspace(0, 1, s.grid_levels)]
            data["grid"] = cal.grid_table(sweeps.grid_runs(scene, levels, workers, s.lifetimes, progress), levels)
    else:
        data = copy.deepcopy(data)  # the job's copy stays as it was
    with tempfile.TemporaryDirectory(dir=scratch) as tmp:  # the workers read it
        def path_for(calibration_data):
            # one name, rewritten before each stage (the stages run one after another; the
            # calibrated mapper reads a file's current contents, calibration.load_shared)
            path = os.path.join(tmp, "calibration.json")
            with open(path, "w") as fh:
                json.dump(calibration_data, fh)
            return path

        if job.measures_jacobian:
            data["jacobian"] = refinement.measure_jacobian(data, scene, s.jacobian_seeds, workers, path_for, progress)
        plan = job.plan
        if job.measures_face:
            data["jacobian"] = {**data["jacobian"], "face": refinement.measure_jacobian(
                data, scene, s.jacobian_seeds, workers, path_for, progress,
                points=refinement.face_points(plan.jacobian_turbulence))}
        for i in range(s.refine_passes):
            refinement.refine(data, scene, s.refine_seeds, workers, path_for, progress, levels=plan.levels,
                       only_new=plan.only_new, fresh=plan.fresh and i == 0, only=plan.only)
        if s.check_points:
            before = sweeps.check_sweeps(scene, s.check_points, s.check_seeds, workers, progress=progress)
            after_scene = scene.with_changes(plugins={"mapper": "calibrated"},
                                             overrides={"calibrated.file": path_for(data)})
            after = sweeps.check_sweeps(after_scene, s.check_points, s.check_seeds, workers, progress=progress)
            result["before"] = sweeps.summary_rows(before)
            result["after"] = sweeps.summary_rows(after)
            data["check"] = {"before": result["before"], "after": result["after"],
                             "points": s.check_points, "seeds": s.check_seeds}
    result["calibration"] = {k: data[k] for k in ("curves", "compensation", "fingerprint")}
    if "refine" in data:
        result["refine_residuals"] = data["refine"]["residuals"]
    return data, result
