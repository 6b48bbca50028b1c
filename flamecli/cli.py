"""``flame``: the command line, a thin layer over the Python API (:mod:`flamecli.api`).

stdout carries results (a table, or exactly one JSON object with ``--json``); progress,
compile notices and warnings go to stderr.  Exit codes: 0 success, 1 the run failed,
2 bad input.
"""
from __future__ import annotations

import json
import sys

import click

from . import __version__
from .cli_common import (
    Progress,
    atomic_path,
    handle_errors,
    pop_scene_options,
    print_json,
    scene_from_options,
    scene_options,
)
from .params import BadInput

SCHEMA_VERSION = 1


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="flame")
def main() -> None:
    """Simulate, measure and render art-directable particle flames (Position Based Fluids with
    implicit heat diffusion, after Tashiro 2021).

    Four visual parameters, each 0..1, direct the flame: --volume, --height, --spread and
    --turbulence. Start from a preset (`flame presets`), change the knobs, and simulate:

    \b
        flame simulate --preset default --steps 200 --json
        flame simulate --height 0.8 --turbulence 0.5 --steps 300
        flame params          # every parameter, its unit, default and range
        flame plugins         # neighbour searches, thermal solvers, renderers
    """


# --------------------------------------------------------------------------- simulate
@main.command()
@scene_options
@click.option("--steps", type=int, default=200, show_default=True, help="Time steps to simulate.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@click.option("--save", type=click.Path(dir_okay=False), default=None, metavar="FILE.npz",
              help="Save the final particle state (positions, velocities, temperatures, densities).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@handle_errors
def simulate(steps: int, as_json: bool, save: str | None, quiet: bool, **kwargs) -> None:
    """Simulate a flame for --steps time steps and report what happened.

    The report gives live particles, speed (wall_seconds exclude kernel compilation,
    reported as compile_seconds), the temperature range over every step, the flame's size
    (filtered bounding box normalised by the domain), deleted particles and the stages that
    ran, with their seconds.
    """
    from .solver import Simulation

    opts = pop_scene_options(kwargs)
    if steps < 0:
        raise BadInput(f"--steps {steps}: must be zero or more")
    if save is not None and not save.endswith(".npz"):
        raise BadInput(f"--save {save!r}: the file name must end in .npz")
    scene = scene_from_options(opts)
    sim = Simulation(scene, threads=opts.get("threads"))
    progress = Progress(steps, "simulating", quiet)
    try:
        sim.run(steps, callback=lambda s: progress.update())
    finally:
        progress.close()
    report = sim.report()
    result = {"schema_version": SCHEMA_VERSION, **report, "scene": sim.scene.to_preset(),
              "params": dict(sim.params)}
    if save is not None:
        import numpy as np

        with atomic_path(save) as tmp:
            np.savez(tmp, x=sim.state.x, v=sim.state.v, T=sim.state.T, rho=sim.state.rho,
                     step=sim.step_index, time=sim.time, params=json.dumps(sim.params))
        result["saved"] = save
    if as_json:
        print_json(result)
    else:
        _print_simulate_table(result)


def _print_simulate_table(r: dict) -> None:
    size = r["size"]
    rows = [
        ("particles", f"{r['particles']}"),
        ("steps", f"{r['steps']} ({r['simulated_seconds']:.4g} s simulated)"),
        ("speed", f"{r['steps_per_second'] or 0:.1f} steps/s, "
                  f"{r['particle_steps_per_second'] or 0:,.0f} particle-steps/s "
                  f"({r['threads']} threads)"),
        ("wall / compile", f"{r['wall_seconds']:.3f} s / {r['compile_seconds']:.3f} s"),
        ("temperature", f"{_num(r['temperature']['min'])} .. {_num(r['temperature']['max'])} K"),
        ("size (normalised)", f"lx {size['lx']:.4f}  ly {size['ly']:.4f}  lz {size['lz']:.4f}  "
                              f"width {size['width']:.4f}  spread {size['spread']:.4f}"),
        ("deleted", f"cooled {r['deleted']['cooled']}, walls {r['deleted']['walls']}"),
        ("finite", "yes" if r["finite"] else "NO"),
        ("stages run", ", ".join(r["stages_run"])),
    ]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        click.echo(f"{key:<{width}}  {value}")
    click.echo("stage seconds:")
    total = sum(r["stage_seconds"].values()) or 1.0
    for stage, secs in r["stage_seconds"].items():
        click.echo(f"  {stage:<20} {secs:9.4f}  {100 * secs / total:5.1f}%")


def _num(x) -> str:
    return "-" if x is None else f"{x:.2f}"


# --------------------------------------------------------------------------- measure
@main.command()
@scene_options
@click.option("--window", default="auto", show_default=True, metavar="auto|thesis|START:END",
              help="Steps measured: 'auto' starts after 4 particle lifetimes and lasts 10; 'thesis' is "
                   "steps 71-100 exactly; START:END in simulated seconds.")
@click.option("--seeds", type=int, default=None, metavar="N",
              help="Independent seeds --seed .. --seed+N-1 (default 5; 1 with --window thesis).")
@click.option("--sweep", default=None, metavar="NAME",
              help="Sweep a knob (volume, height, spread, turbulence) or any declared parameter.")
@click.option("--points", type=int, default=11, show_default=True, help="Points of a sweep.")
@click.option("--range", "value_range", default=None, metavar="LO:HI",
              help="Range of a parameter sweep (knobs: 0:1; parameters: 0.5x to 1.5x of the resolved value).")
@click.option("--workers", type=int, default=1, show_default=True, help="Processes for a sweep.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@handle_errors
def measure(window, seeds, sweep, points, value_range, workers, as_json, quiet, **kwargs) -> None:
    """Measure a flame's size and turbulence (thesis 2.5.1), or sweep one knob or parameter.

    Size is the bounding box of the particles with at least 10% of N_max neighbours,
    normalised by the domain, per step over the window, reduced by the median and averaged
    over the seeds (stderr: standard error over seeds). The turbulence metric is the RMS
    azimuthal (swirling) velocity in m/s. A sweep prints the thesis's table (3.4-3.6) with the
    straight-line R^2 of the knob's own metric and its cross-talk into the others.
    """
    from . import measure as m
    from .scene import KNOBS

    opts = pop_scene_options(kwargs)
    scene = scene_from_options(opts)
    win = m.parse_window(window)
    if seeds is None:
        seeds = 1 if win == "thesis" else m.DEFAULT_SEEDS
    if sweep is None:
        result = m.measure(scene, window=win, seeds=seeds, threads=opts.get("threads"))
        result.pop("per_seed")
        if as_json:
            print_json(result)
        else:
            _print_measure(result)
        return
    if points < 2:
        raise BadInput(f"--points {points}: a sweep needs at least 2")
    values = _sweep_values(scene, sweep, points, value_range)
    progress = Progress(len(values), f"sweeping {sweep}", quiet)
    try:
        result = m.sweep(scene, sweep, values, window=win, seeds=seeds, workers=workers, progress=progress.update)
    finally:
        progress.close()
    if as_json:
        print_json(result)
    else:
        _print_sweep(result)


def _sweep_values(scene, name, points, value_range):
    import numpy as np

    from .scene import KNOBS, full_space
    from .plugins import registry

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
    values = np.linspace(lo, hi, points)
    if name not in KNOBS and param.kind is int:
        values = np.unique(np.round(values).astype(int))
    return [v.item() for v in values]


def _print_measure(r):
    size, err = r["size"], r["stderr"]
    w = r["window"]
    click.echo(f"window  steps {w['start_step']}-{w['end_step']} ({w['start_seconds']:.3f}-{w['end_seconds']:.3f} s), "
               f"seeds {r['seeds'][0]}..{r['seeds'][-1]}")
    for k in ("lx", "ly", "lz", "width", "spread", "turbulence_metric"):
        value = size[k] if k in size else r[k]
        click.echo(f"{k:<18} {value:10.5f}  +- {err[k]:.5f}")
    click.echo(f"{'steps/s':<18} {r['steps_per_second']:10.1f}")


def _print_sweep(r):
    cols = ("lx", "ly", "lz", "width", "spread", "turbulence_metric", "steps_per_second")
    click.echo(f"{r['name']:>10} " + " ".join(f"{c[:10]:>10}" for c in cols))
    for row in r["rows"]:
        click.echo(f"{row['value']:>10.4g} " + " ".join(f"{row[c]:>10.4f}" for c in cols))
    a = r["analysis"]
    if "own_metric" in a:
        lin = a["linearity"]
        click.echo(f"\n{r['name']} -> {a['own_metric']}: R^2 {lin['r2']:.4f}, largest deviation from the line "
                   f"{100 * lin['max_deviation']:.1f}% of its range")
        for metric, c in a["cross_talk"].items():
            of_mean = "-" if c["of_mean"] is None else f"{100 * c['of_mean']:+.1f}% of its mean"
            click.echo(f"cross-talk into {metric}: {c['change']:+.5f} over the sweep ({of_mean})")


# --------------------------------------------------------------------------- params / plugins / presets
@main.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def params(as_json: bool) -> None:
    """List every declared parameter: name, unit, default, allowed range, description.

    Plugin parameters are listed as PLUGIN.KEY. Set any of them with --set KEY=VALUE or in
    a preset's [params] table.
    """
    from .plugins import registry
    from .scene import KNOB_SPACE, full_space

    space = full_space(registry())
    entries = [p.as_dict() for p in KNOB_SPACE] + [p.as_dict() for p in space]
    if as_json:
        print_json({"params": entries})
        return
    group = None
    for e in entries:
        if e["group"] != group:
            group = e["group"]
            click.echo(f"\n[{group}]")
        unit = f" {e['unit']}" if e["unit"] else ""
        click.echo(f"  {e['name']:<24} {e['default']!s:<10}{unit:<10} {e['range']}")
        click.echo(f"      {e['description']}")


@main.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def plugins(as_json: bool) -> None:
    """List every plugin by kind, with the package that registered it and its parameters.

    Plugins are found through the entry-point groups flamecli.neighbours, flamecli.thermal,
    flamecli.mapper and flamecli.renderer; a plugin that fails to load is listed with its
    error and the others still work.
    """
    from .plugins import KINDS, registry

    reg = registry()
    out = {kind: [] for kind in KINDS}
    for e in reg.all():
        out[e.kind].append({
            "name": e.name, "origin": e.origin, "version": e.version, "ok": e.ok, "error": e.error,
            "params": [dict(p.as_dict(), name=f"{e.name}.{p.name}") for p in getattr(e.cls, "params", ())],
            "description": (e.cls.__doc__ or "").strip().splitlines()[0] if e.ok and e.cls.__doc__ else "",
        })
    if as_json:
        print_json({"plugins": out})
        return
    for kind in KINDS:
        click.echo(f"{kind}:")
        for e in out[kind]:
            status = "" if e["ok"] else f"  FAILED TO LOAD: {e['error']}"
            click.echo(f"  {e['name']:<10} ({e['origin']} {e['version']}){status}")
            if e["description"]:
                click.echo(f"      {e['description']}")
            for p in e["params"]:
                click.echo(f"      {p['name']:<22} {p['default']!s:<10} {p['range']}  {p['description']}")


@main.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def presets(as_json: bool) -> None:
    """List the built-in presets with their descriptions (use with --preset NAME)."""
    from .presets import list_presets

    items = list_presets()
    if as_json:
        print_json({"presets": items})
        return
    width = max(len(i["name"]) for i in items)
    for i in items:
        click.echo(f"{i['name']:<{width}}  {i['description']}")


# --------------------------------------------------------------------------- bench
@main.group()
def bench() -> None:
    """Benchmarks: speed of the solver (`flame bench speed`)."""


@bench.command("speed")
@click.option("--case", "cases", multiple=True, type=click.Choice(["default", "large", "dambreak"]),
              help="Case(s) to run (repeatable; default: all three).")
@click.option("--particles", type=int, default=None,
              help="Particles for `large` (live, default 100000) and `dambreak` (default 80000).")
@click.option("--iterations", type=int, default=None,
              help="PBF iterations (default: the case's own, 3 for flames, 4 for dambreak).")
@click.option("--steps", type=int, default=None, help="Timed steps per repeat (default per case).")
@click.option("--repeats", type=int, default=3, show_default=True, help="Repeats; the median is reported.")
@click.option("--threads", type=int, default=None, help="Worker threads (default: all cores).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def bench_speed(cases, particles, iterations, steps, repeats, threads, as_json) -> None:
    """Particle-steps per second with the time split by stage (medians after warm-up).

    \b
    default   the `thesis` preset's flame (about 1,250 live particles)
    large     the same flame scaled to --particles live particles (emitter R ~ sqrt(n), eq. 2.48)
    dambreak  PBF only: a cube of --particles fluid particles in a box, 4 iterations
    """
    from .bench import run_speed

    names = list(cases) or ["default", "large", "dambreak"]
    results = {}
    for name in names:
        results[name] = run_speed(name, particles=particles, iterations=iterations, steps=steps,
                                  repeats=repeats, threads=threads)
    if as_json:
        print_json(results[names[0]] if len(names) == 1 else {"cases": results})
        return
    for name, r in results.items():
        click.echo(f"{name}: {r['particles']:,.0f} particles, {r['steps_per_second']:.1f} steps/s, "
                   f"{r['particle_steps_per_second']:,.0f} particle-steps/s ({r['threads']} threads)")
        total = sum(r["stage_seconds_per_step"].values()) or 1.0
        for stage, secs in r["stage_seconds_per_step"].items():
            click.echo(f"    {stage:<20} {1000 * secs:8.3f} ms/step  {100 * secs / total:5.1f}%")


def run() -> None:  # pragma: no cover - console entry
    main()


if __name__ == "__main__":  # python -m flamecli.cli
    sys.exit(main())
