"""``flame measure``: the thesis's size measurement, over seeds or along a knob's sweep."""
from __future__ import annotations

import click

from ..io import Progress
from .options import check_memory, declared_option, pop_scene_options, scene_from_options, scene_options
from .exits import handle_errors, print_json
from ..runs.distributed import cluster_option, for_command
from ..config.params import BadInput
from .rerun import check_rerun_options, pop_rerun_options, rerun_options
from .shared import MAX_SIM_SECONDS, print_summary, run_recording


# --------------------------------------------------------------------------- measure
@click.command()
@scene_options
@rerun_options
@click.option("--window", default="auto", show_default=True, metavar="auto|thesis|START:END",
              help="Steps measured: 'auto' starts after 4 particle lifetimes and lasts 10; 'thesis' is "
                   "steps 71-100 exactly; START:END in simulated seconds.")
@declared_option("--seeds", kind=int, low=1, high=1000, metavar="N",
                 help="Independent seeds --seed .. --seed+N-1 (default 5; 1 with --window thesis).")
@click.option("--sweep", default=None, metavar="NAME",
              help="Sweep a knob (volume, height, spread, turbulence) or any declared parameter; 'all' "
                   "sweeps every knob (the others at the scene's values) and reports linearity and "
                   "cross-talk as fractions of each metric's own range.")
@declared_option("--points", kind=int, default=11, low=2, high=1000, show_default=True, help="Points of a sweep.")
@click.option("--range", "value_range", default=None, metavar="LO:HI",
              help="Range of a parameter sweep (knobs: 0:1; parameters: 0.5x to 1.5x of the resolved value).")
@declared_option("--workers", kind=int, default=1, low=1, high=1024, show_default=True,
                 help="Processes for a sweep.")
@cluster_option
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@handle_errors
def measure(window, seeds, sweep, points, value_range, workers, cluster, as_json, quiet, **kwargs) -> None:
    """Measure a flame's size and turbulence (thesis 2.5.1), or sweep one knob or parameter.

    Size is the bounding box of the particles with at least 10% of N_max neighbours,
    normalised by the domain, per step over the window, reduced by the median and averaged
    over the seeds, each with its standard error over the seeds (the JSON key "stderr"; "-"
    for one seed, which has none). The turbulence metric is the RMS
    azimuthal (swirling) velocity in m/s. A sweep prints the thesis's table (3.4-3.6) with the
    straight-line R^2 of the knob's own metric and its cross-talk into the others.
    """
    from ..lab import measure as m

    opts = pop_scene_options(kwargs)
    rerun_opts = pop_rerun_options(kwargs)
    scene = scene_from_options(opts)
    win = _checked_window(window)
    if seeds is None:
        seeds = 1 if win == "thesis" else m.DEFAULT_SEEDS
    check_rerun_options(rerun_opts)
    resolved = scene.resolve()
    check_memory(resolved.params, m.window_steps(win, resolved.params)[1] * resolved["dt"], opts)
    if sweep is None:
        with run_recording(rerun_opts) as rec:
            # the recording follows the first seed's run
            state = {"first": None}

            def record(sim):
                if state["first"] is None:
                    state["first"] = sim
                    rec.begin(sim)
                if sim is state["first"]:
                    rec.log_step(sim)

            result = m.measure(scene, window=win, seeds=seeds, threads=opts.get("threads"),
                               callback=record if rec is not None else None)
        result.pop("per_seed")
        if len(result["seeds"]) < 2:  # one seed has no standard error: null, not 0
            result["stderr"] = {k: None for k in result["stderr"]}
        if as_json:
            print_json(result)
        else:
            _print_measure(result)
        return
    if rerun_opts.get("rerun") or rerun_opts.get("rerun_connect"):
        raise BadInput("--rerun records one run; it cannot be combined with --sweep")
    if sweep == "all":
        from ..lab import calibration_sweeps as sweeps

        ex = for_command(cluster, workers, scenes=[scene], quiet=quiet)  # local processes or a Dask cluster
        progress = Progress(4 * points, "sweeping every knob", quiet)
        try:
            checks = sweeps.check_sweeps(scene, points, seeds, ex, window=win, progress=progress.update)
        finally:
            progress.close()
            ex.close()
        summary = sweeps.summary_rows(checks)
        if as_json:
            print_json({"summary": summary, "sweeps": checks})
        else:
            print_summary(summary)
        return
    values = _sweep_values(scene, sweep, points, value_range)
    from ..config.scene import KNOBS

    for v in values:  # the sweep's largest flame must fit too
        at = scene.with_changes(knobs={sweep: v}) if sweep in KNOBS else scene.with_changes(overrides={sweep: v})
        p = at.resolve().params
        check_memory(p, m.window_steps(win, p)[1] * p["dt"], opts)
    ex = for_command(cluster, workers, scenes=[scene], quiet=quiet)
    progress = Progress(len(values), f"sweeping {sweep}", quiet)
    try:
        result = m.sweep(scene, sweep, values, window=win, seeds=seeds, workers=ex, progress=progress.update)
    finally:
        progress.close()
        ex.close()
    _cross_talk_of_range(result)
    if as_json:
        print_json(result)
    else:
        _print_sweep(result)


def _checked_window(text):
    """--window START:END within [0, MAX_SIM_SECONDS] seconds, NaN and infinities refused by name."""
    from ..lab.measure import parse_window
    from ..config.params import Param

    parts = str(text).split(":")
    if len(parts) == 2:
        bound = Param("window", 0.0, "", "s", 0.0, MAX_SIM_SECONDS)
        for label, value in zip(("START", "END"), parts):
            bound.coerce(value.strip(), where=f"--window {text}: {label}")
    return parse_window(text)


def _sweep_values(scene, name, points, value_range):
    import numpy as np

    from ..config.scene import KNOB_SPACE, KNOBS, full_space
    from ..plugins import registry

    if name in KNOBS:
        lo, hi = 0.0, 1.0
    else:
        space = full_space(registry())
        param = space[name]
        if param.kind not in (int, float) or param.choices is not None:
            raise BadInput(f"--sweep {name}: only numeric parameters can be swept")
        base = scene.resolve()[name]
        lo, hi = 0.5 * base, 1.5 * base
    if value_range:
        try:
            lo, hi = (float(t) for t in value_range.split(":"))
        except ValueError:
            raise BadInput(f"--range {value_range!r}: expected LO:HI") from None
        declared = KNOB_SPACE[name] if name in KNOBS else param
        for label, value in (("LO", lo), ("HI", hi)):
            declared.coerce(value, where=f"--range {value_range}: {label} ({name})")
    values = np.linspace(lo, hi, points)
    if name not in KNOBS and param.kind is int:
        values = np.unique(np.round(values).astype(int))
    return [v.item() for v in values]


def _cross_talk_of_range(result) -> None:
    """Cross-talk as a fraction of each metric's range, as in --sweep all and the README: a
    one-knob sweep does not measure the other knobs, so the range is the one they aim at
    (:data:`flamecli.config.targets.RANGES`)."""
    from ..config.targets import RANGES

    for metric, c in result["analysis"].get("cross_talk", {}).items():
        if c.get("of_own_range") is None and metric in RANGES:
            lo, hi = RANGES[metric]
            c["of_own_range"] = c["change"] / (hi - lo)


def _print_measure(r):
    size, err = r["size"], r["stderr"]
    w = r["window"]
    click.echo(f"window  steps {w['start_step']}-{w['end_step']} ({w['start_seconds']:.3f}-{w['end_seconds']:.3f} s), "
               f"seeds {r['seeds'][0]}..{r['seeds'][-1]}")
    one_seed = len(r["seeds"]) < 2
    for k in ("lx", "ly", "lz", "width", "spread", "turbulence_metric"):
        value = size[k] if k in size else r[k]
        spread = "  +- -  (one seed: no standard error)" if one_seed else f"  +- {err[k]:.5f}"
        click.echo(f"{k:<18} {value:10.5f}{spread}")
    click.echo(f"{'steps/s':<18} {r['steps_per_second']:10.1f}")


def _print_sweep(r):
    cols = ("lx", "ly", "lz", "width", "spread", "turbulence_metric", "steps_per_second")
    widths = [max(10, len(c)) for c in cols]
    click.echo(f"{r['name']:>10} " + " ".join(f"{c:>{w}}" for c, w in zip(cols, widths)))
    for row in r["rows"]:
        click.echo(f"{row['value']:>10.4g} " + " ".join(f"{row[c]:>{w}.4f}" for c, w in zip(cols, widths)))
    a = r["analysis"]
    if "own_metric" in a:
        lin = a["linearity"]
        click.echo(f"\n{r['name']} -> {a['own_metric']}: R^2 {lin['r2']:.4f}, largest deviation from the line "
                   f"{100 * lin['max_deviation']:.1f}% of its range")
        for metric, c in a["cross_talk"].items():
            of_range = "-" if c.get("of_own_range") is None else f"{100 * c['of_own_range']:+.1f}% of its range"
            click.echo(f"cross-talk into {metric}: {c['change']:+.5f} over the sweep ({of_range})")
