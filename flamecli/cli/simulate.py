"""``flame simulate``: run a scene for a number of steps; a table or one JSON object."""
from __future__ import annotations

import json
from pathlib import Path

import click

from ..io import Progress, atomic_path, probe_writable
from .options import check_memory, declared_option, pop_scene_options, scene_from_options, scene_options
from .exits import handle_errors, print_json
from ..config.params import BadInput
from ..recording import chain
from .rerun import check_rerun_options, pop_rerun_options, rerun_options
from .shared import run_recording


SCHEMA_VERSION = 1


# --------------------------------------------------------------------------- simulate
@click.command()
@scene_options
@rerun_options
@declared_option("--steps", kind=int, default=200, low=0, high=10_000_000, show_default=True,
                 help="Time steps to simulate (0: resolve and report only).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@click.option("--save", type=click.Path(dir_okay=False), default=None, metavar="FILE.npz",
              help="Save the final particle state (positions, velocities, temperatures, densities).")
@click.option("--save-preset", type=click.Path(dir_okay=False), default=None, metavar="FILE.toml",
              help="Save the run's scene as a preset; `--preset FILE.toml` runs it again.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@handle_errors
def simulate(steps: int, as_json: bool, save: str | None, save_preset: str | None, quiet: bool, **kwargs) -> None:
    """Simulate a flame for --steps time steps and report what happened.

    The report gives live particles, speed (wall_seconds exclude kernel compilation,
    reported as compile_seconds), the temperature range over every step, the flame's size
    (filtered bounding box normalised by the domain), deleted particles and the stages that
    ran, with their seconds.
    """
    from ..solver import Simulation

    opts = pop_scene_options(kwargs)
    rerun_opts = pop_rerun_options(kwargs)
    if save is not None and not save.endswith(".npz"):
        raise BadInput(f"--save {save!r}: the file name must end in .npz")
    if save_preset is not None and not save_preset.endswith(".toml"):
        raise BadInput(f"--save-preset {save_preset!r}: the file name must end in .toml")
    check_rerun_options(rerun_opts)
    for flag, path in (("--save", save), ("--save-preset", save_preset)):
        if path is not None:
            probe_writable(path, flag)  # before the run, not after it
    scene = scene_from_options(opts)
    resolved = scene.resolve()
    check_memory(resolved.params, steps * resolved["dt"], opts)
    sim = Simulation(resolved, threads=opts.get("threads"))
    with run_recording(rerun_opts, sim) as rec:
        progress = Progress(steps, "simulating", quiet)
        try:
            sim.run(steps, callback=chain(lambda s: progress.update(), rec))
        finally:
            progress.close()
    report = sim.report()
    if rec is not None:
        report["recording"] = {"file": rerun_opts.get("rerun"), "seconds": rec.seconds}
    result = {"schema_version": SCHEMA_VERSION, **report, "scene": sim.scene.to_preset(),
              "params": dict(sim.params)}
    if save is not None:
        import numpy as np

        with atomic_path(save) as tmp:
            np.savez(tmp, x=sim.state.x, v=sim.state.v, T=sim.state.T, rho=sim.state.rho,
                     step=sim.step_index, time=sim.time, params=json.dumps(sim.params))
        result["saved"] = save
    if save_preset is not None:
        from ..config.presets import to_toml

        with atomic_path(save_preset) as tmp:
            tmp.write_text(to_toml(_saved_preset(sim, opts, save_preset)), encoding="utf-8")
        result["saved_preset"] = save_preset
    if as_json:
        print_json(result)
    else:
        _print_simulate_table(result)


def _saved_preset(sim, opts: dict, path: str) -> dict:
    """The run's scene as a preset named after its file, with the resolved values of every
    override and a description of what it changed (not the base preset's description)."""
    from pathlib import Path

    preset = sim.scene.to_preset()
    preset["params"] = {k: sim.params[k] for k in preset["params"]}
    changed = [f"--{k} {opts[k]:g}" for k in ("volume", "height", "spread", "turbulence", "dt", "conductivity")
               if opts.get(k) is not None]
    changed += [f"--{k} {opts[k]}" for k in ("mapper", "thermal", "neighbours") if opts.get(k)]
    changed += [f"--set {item}" for item in opts.get("sets") or ()]
    base = str(opts.get("preset") or "default")
    preset["description"] = (f"saved by `flame simulate` from preset {base!r}"
                             + (f" with {' '.join(changed)}" if changed else ""))
    preset["name"] = Path(path).stem
    return preset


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
    if "control" in r:
        for metric, loop in r["control"]["loops"].items():
            measured = "-" if loop["measured"] is None else f"{loop['measured']:.4f}"
            flag = "  SATURATED" if loop["saturated"] else ""
            param = "-" if loop["param_value"] is None else f"{loop['param_value']:.4g}"
            settled = "" if loop["settled_after_s"] is None else f", settled after {loop['settled_after_s']:.2f} s"
            click.echo(f"{'control ' + metric:<{width}}  {measured} (target {loop['target']:.4f}, "
                       f"via {loop['param']} = {param}{settled}){flag}")
    click.echo("stage seconds:")
    total = sum(r["stage_seconds"].values()) or 1.0
    for stage, secs in r["stage_seconds"].items():
        click.echo(f"  {stage:<20} {secs:9.4f}  {100 * secs / total:5.1f}%")


def _num(x) -> str:
    return "-" if x is None else f"{x:.2f}"
