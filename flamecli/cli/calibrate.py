"""``flame calibrate``: fit the calibrated mapper (the work is :mod:`flamecli.lab.calibration_run`)."""
from __future__ import annotations

import json

import click

from .options import MAX_MEMORY_OPTION, check_memory, declared_option
from .exits import handle_errors, print_json
from ..io import Progress, atomic_path, probe_writable
from ..runs.distributed import cluster_option, for_command, scratch_dir
from .shared import print_summary


# --------------------------------------------------------------------------- calibrate
@click.command()
@click.option("--preset", default="default", show_default=True, metavar="NAME|PATH",
              help="Scene whose solver settings the calibration is fitted for.")
@click.option("--out", type=click.Path(dir_okay=False), default=None, metavar="FILE",
              help="Where to write the calibration (default: print the tables only, write nothing).")
@declared_option("--points", kind=int, default=6, low=3, high=100, show_default=True, help="Controlled runs per knob.")
@declared_option("--lifetimes", default=40.0, low=0.0, open_low=True, high=1000.0, show_default=True,
                 help="Length of each controlled run, in particle lifetimes.")
@declared_option("--grid-levels", kind=int, default=3, low=0, high=20, show_default=True,
              help="Also run controlled flames at every combination of the knobs at this many levels "
                   "(3: 0, 0.5, 1; 81 runs) for the interactions; 0: separable compensation only.")
@declared_option("--refine", dest="refine_passes", kind=int, default=1, low=0, high=100, show_default=True,
              help="Refinement passes: measure the open-loop flame at every grid node through the "
                   "new calibration and correct it onto the targets (81 measurements a pass).")
@declared_option("--refine-seeds", kind=int, default=5, low=1, high=1000, show_default=True,
              help="Seeds of each refinement measurement (the default window).")
@click.option("--plan", "plan", type=click.Path(exists=True, dir_okay=False), default=None, metavar="FILE.toml",
              help="Refinement plan: which grid nodes the passes measure (levels, one knob's own levels, "
                   "only some nodes, only new ones, full steps; see docs/calibration.md). Default: every "
                   "node at the levels so far.")
@declared_option("--jacobian-seeds", kind=int, default=4, low=0, high=1000, show_default=True,
              help="Seeds of the Jacobian measurement before the first refinement pass (18 "
                   "measurements; 0: the curves' secants instead). A --start-from file's is kept.")
@click.option("--start-from", "start_from", type=click.Path(exists=True, dir_okay=False), default=None,
              metavar="FILE", help="Skip the controlled runs: refine and check this calibration instead.")
@declared_option("--check-points", kind=int, default=6, low=0, high=1000, show_default=True,
              help="Points per knob of the before/after linearity sweeps (0: skip them).")
@declared_option("--check-seeds", kind=int, default=2, low=1, high=1000, show_default=True,
                 help="Seeds of the check sweeps.")
@declared_option("--workers", kind=int, low=1, high=1024, help="Processes (default: all cores).")
@MAX_MEMORY_OPTION
@cluster_option
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@handle_errors
def calibrate(preset, out, points, lifetimes, grid_levels, refine_passes, refine_seeds, plan, jacobian_seeds,
              start_from, check_points, check_seeds, workers, max_memory, cluster, as_json, quiet) -> None:
    """Fit the calibrated mapper to this solver, and show linearity before and after.

    For each knob, a sweep of flames held at the knobs' linear targets by the feedback
    controller (the other knobs at 0.5) records the physical parameters they need; monotone
    curves per knob with compensation for the knobs' interactions are fitted to those, and
    a grid of controlled runs over the knobs' combinations carries their interactions.
    Each refinement pass then measures the open-loop flame at every grid node and corrects
    the calibration there onto the targets (one Newton step, on a Jacobian measured first). Then each knob is swept with
    the thesis mapper (before) and the new calibration (after): straight-line R^2 of its
    own metric and cross-talk into the others, as a fraction of their own ranges. Use the result with --calibration FILE (or ship it as
    flamecli/data/calibration.json).
    """
    import os

    from ..lab import calibration_run
    from ..config.presets import load_preset

    if out:
        probe_writable(out, "--out")  # before the run (a full calibration takes over half an hour)
    settings = calibration_run.Settings(points, lifetimes, grid_levels, refine_passes, refine_seeds, jacobian_seeds,
                                        check_points, check_seeds)
    job = calibration_run.prepare(load_preset(preset), settings, plan=plan, start_from=start_from)
    check_memory(job.largest_params, job.memory_seconds, {"max_memory": max_memory})
    workers = for_command(cluster, workers or os.cpu_count() or 1, scenes=[job.scene], quiet=quiet)
    progress = Progress(job.total, "calibrating", quiet)
    try:
        data, result = calibration_run.run(job, workers, progress.update, scratch_dir(workers))
    finally:
        progress.close()
        workers.close()
    if out:
        with atomic_path(out) as tmp:
            tmp.write_text(json.dumps(data, indent=1))
        result["written"] = out
    if as_json:
        print_json(result)
        return
    for i, res in enumerate(result.get("refine_residuals", [])):
        click.echo(f"grid nodes before refinement pass {i + 1} (measured - target, % of range): "
                   + ", ".join(f"{m} rms {100 * r['rms']:.1f} max {100 * r['max']:.1f}" for m, r in res.items()))
    for label in ("before", "after"):
        if label not in result:
            continue
        click.echo(f"{label} ({'thesis mapper' if label == 'before' else 'calibrated mapper'}):")
        print_summary(result[label])
    if result["saturated_runs"]:
        click.echo(f"saturated controlled runs: {len(result['saturated_runs'])}", err=True)
    if out:
        click.echo(f"written: {out}")
