"""``flame bench``: speed, scale and render timings (``bench trade`` and ``bench look`` are
added by :mod:`flamecli.cli.lab` and :mod:`flamecli.cli.look`)."""
from __future__ import annotations

import sys
import time
from typing import Sequence

import click

from .options import MAX_MEMORY_OPTION, declared_option, parse_memory
from .exits import handle_errors, print_json
from ..config.params import BadInput


# --------------------------------------------------------------------------- bench
@click.group()
def bench() -> None:
    """Benchmarks: solver speed (`speed`), cost and memory as particles grow (`scale`), rendering
    speed (`render`), cost against error (`trade`), the look of every preset (`look`)."""


@bench.command("speed")
@click.option("--case", "cases", multiple=True, type=click.Choice(["default", "large", "dambreak"]),
              help="Case(s) to run (repeatable; default: all three).")
@declared_option("--particles", kind=int, low=8, high=50_000_000,
                 help="Particles for `large` (live, default 100000) and `dambreak` (default 80000).")
@declared_option("--iterations", kind=int, low=1, high=100,
                 help="PBF iterations (default: the case's own, 3 for flames, 4 for dambreak).")
@declared_option("--steps", kind=int, low=1, high=100_000, help="Timed steps per repeat (default per case).")
@declared_option("--repeats", kind=int, default=3, low=1, high=1000, show_default=True,
                 help="Repeats; the median is reported.")
@declared_option("--threads", kind=int, low=1, high=4096, help="Worker threads (default: all cores).")
@MAX_MEMORY_OPTION
@click.option("--peer-python", default=None, metavar="PATH",
              help="An interpreter with taichi installed, for Taichi's dam break beside ours (default: this one; "
                   "skipped where it has no taichi).")
@click.option("--json", "as_json", is_flag=True, help='Print one JSON object {"cases": {NAME: ...}}.')
@handle_errors
def bench_speed(cases, particles, iterations, steps, repeats, threads, max_memory, peer_python, as_json) -> None:
    """Particle-steps per second with the time split by stage (medians after warm-up), and the
    bytes of memory per particle (each case runs in a fresh process).

    \b
    default   the `thesis` preset's flame (about 1,250 live particles)
    large     the same flame scaled to --particles live particles (emitter R ~ sqrt(n), eq. 2.48)
    dambreak  PBF only: a cube of --particles fluid particles in a box, 4 iterations; Taichi's
              dam break (shared/peers/taichi_pbf3d.py) runs beside it when taichi is installed
    """
    from ..lab.bench import DAMBREAK_DEFAULT, run_measured, run_peer
    from ..lab.bench import check_memory as check_bench_memory

    names = list(dict.fromkeys(cases)) or ["default", "large", "dambreak"]
    for name in names:  # every case must fit before the first one starts
        check_bench_memory(name, particles, parse_memory(max_memory))
    results = {}
    for name in names:
        print(f"flame bench speed: {name} ...", file=sys.stderr, flush=True)
        r = run_measured(name, particles=particles, iterations=iterations, steps=steps, repeats=repeats,
                         threads=threads)
        if name == "dambreak":
            peer = run_peer(particles or DAMBREAK_DEFAULT, threads=r["threads"], python=peer_python)
            r["taichi"] = peer
            r["ratio_to_taichi"] = r["particle_steps_per_second"] / peer["psps"] if "psps" in peer else None
        results[name] = r
    if as_json:
        print_json({"cases": results})  # the same shape for one case or several
        return
    for name, r in results.items():
        click.echo(f"{name}: {r['particles']:,.0f} particles, {r['steps_per_second']:.1f} steps/s, "
                   f"{r['particle_steps_per_second']:,.0f} particle-steps/s ({r['threads']} threads), "
                   f"{r['memory']['bytes_per_particle'] or 0:,.0f} bytes/particle "
                   f"(peak {r['memory']['peak_bytes'] / 2 ** 20:,.0f} MiB)")
        total = sum(r["stage_seconds_per_step"].values()) or 1.0
        for stage, secs in r["stage_seconds_per_step"].items():
            click.echo(f"    {stage:<20} {1000 * secs:8.3f} ms/step  {100 * secs / total:5.1f}%")
        if "taichi" in r:
            peer = r["taichi"]
            click.echo(f"    taichi {peer.get('version', '')}: " + (f"{peer['psps']:,.0f} particle-steps/s; "
                       f"ours is x{r['ratio_to_taichi']:.2f}" if "psps" in peer else f"skipped: {peer['skipped']}"))


@bench.command("scale")
@click.option("--size", "sizes", multiple=True, type=int, metavar="N",
              help="Particle counts (repeatable; default 10000 30000 100000 300000 1000000).")
@click.option("--case", type=click.Choice(["large", "dambreak"]), default="large", show_default=True,
              help="The full flame step with heat (large) or PBF only (dambreak).")
@declared_option("--steps", kind=int, default=3, low=1, high=100_000, show_default=True, help="Timed steps per size.")
@declared_option("--preroll", kind=int, low=0, high=100_000,
                 help="Pre-roll steps of the flame before timing (default: the large case's 90).")
@declared_option("--threads", kind=int, low=1, high=4096, help="Worker threads (default: all cores).")
@MAX_MEMORY_OPTION
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def bench_scale(sizes, case, steps, preroll, threads, max_memory, as_json) -> None:
    """Particle-steps per second and peak memory as the particle count grows (each size in a
    fresh process): a flat cost per particle means no super-linear term."""
    from ..lab.bench import SCALE_SIZES, run_scale
    from ..lab.bench import check_memory as check_bench_memory

    sizes = tuple(sizes) or SCALE_SIZES
    for n in sizes:
        if n < 8:
            raise BadInput(f"--size {n}: at least 8 particles")
        check_bench_memory(case, n, parse_memory(max_memory))
    say = lambda row: print(f"flame bench scale: {row['particles']:,.0f} particles: "  # noqa: E731
                            f"{row['particle_steps_per_second']:,.0f} particle-steps/s", file=sys.stderr, flush=True)
    result = run_scale(sizes, case=case, steps=steps, threads=threads, preroll=preroll, progress=say)
    if as_json:
        print_json(result)
        return
    click.echo(f"{'particles':>10} {'particle-steps/s':>17} {'ns/particle-step':>17} {'ms/step':>9} "
               f"{'peak MiB':>9} {'bytes/particle':>15}")
    for row in result["sizes"]:
        click.echo(f"{row['particles']:>10,.0f} {row['particle_steps_per_second']:>17,.0f} "
                   f"{row['ns_per_particle_step']:>17,.0f} {row['ms_per_step']:>9.1f} "
                   f"{row['peak_bytes'] / 2 ** 20:>9,.0f} {row['bytes_per_particle'] or 0:>15,.0f}")


@bench.command("render")
@click.option("--size", "sizes", multiple=True, default=("256x256", "512x512"), show_default=True,
              help="Frame sizes (repeatable).")
@click.option("--renderer", "renderers", multiple=True, default=("raymarch", "gl"), show_default=True,
              help="Renderers (repeatable).")
@declared_option("--particles", kind=int, default=1250, low=1, high=10_000_000, show_default=True,
                 help="Particles of the flame-like cloud.")
@declared_option("--repeats", kind=int, default=10, low=1, high=10_000, show_default=True, help="Frames timed per case.")
@click.option("--default/--no-default", "default_render", default=True,
              help="Also time `flame render --preset default` (on by default) with its default options (JSON key `default`; "
                   "`default.realtime_factor`: its wall seconds, compilation excluded, over the simulated seconds "
                   "it covers, pre-roll plus duration).")
@click.option("--default-set", "default_sets", multiple=True, metavar="KEY=VALUE",
              help="A --set for that default render, e.g. --default-set resolution=8 (repeatable).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def bench_render_cmd(sizes, renderers, particles, repeats, default_render, default_sets, as_json) -> None:
    """Milliseconds per frame for each renderer and size, PNG encoding reported separately; and
    the default render's wall time against the simulated time it covers."""
    from ..render.bench import bench_render, format_bench
    from ..render.options import parse_size

    result = bench_render(tuple(parse_size(s) for s in sizes), tuple(renderers), particles=particles,
                          repeats=repeats)
    if default_render:
        print("flame bench render: timing flame render --preset default ...", file=sys.stderr, flush=True)
        result["default"] = bench_default_render(default_sets)
    if as_json:
        print_json(result)
    else:
        click.echo(format_bench(result))


def bench_default_render(sets: Sequence[str] = (), preset: str = "default", options: Sequence[str] = ()) -> dict:
    """``flame render --preset PRESET`` with its default options (plus ``--set`` values, and
    ``options``, other command options: for tests), timed after a warm-up; returns ``{"command", "wall_seconds", "simulated_seconds", "preroll_seconds",
    "duration_seconds", "realtime_factor", "warmup_seconds", "frames", "size", "renderer",
    "particles", "stage_seconds"}``."""
    import json
    import tempfile
    from pathlib import Path

    from click.testing import CliRunner

    from .render import render as render_command

    extra = [a for kv in sets for a in ("--set", kv)]
    runner = CliRunner()

    def render(folder, *options):
        args = ["render", "--preset", preset, "--out", str(folder), *options, *extra, "--json", "--quiet"]
        t0 = time.perf_counter()
        res = runner.invoke(render_command, args[1:], catch_exceptions=False)  # args[0] is "render"
        wall = time.perf_counter() - t0
        if res.exit_code != 0:
            from ..config.params import BadInput

            raise BadInput(f"flame {' '.join(args)} failed (exit {res.exit_code}): {res.stderr.strip()[-500:]}")
        return json.loads(res.stdout), wall

    with tempfile.TemporaryDirectory(prefix="flamecli-bench-render-") as tmp:
        # the same preset and renderer, a few small frames: compiles (or loads) every kernel
        _, warm = render(Path(tmp) / "warm", "--duration", "0.1", "--size", "32x32")
        manifest, wall = render(Path(tmp) / "run", *options)
    seq = manifest["sequence"]
    preroll = seq["preroll_steps"] * seq["dt"]
    duration = seq["duration"] if seq["duration"] is not None else seq["steps"] * seq["dt"]
    compile_s = manifest["simulation"]["compile_seconds"]
    simulated = preroll + duration
    wall_run = wall - compile_s  # nothing is left to compile after the warm-up; subtracted if anything was
    return {"command": " ".join(["flame render --preset", preset, *options, *extra]),
            "wall_seconds": wall_run, "compile_seconds": compile_s, "warmup_seconds": warm,
            "preroll_seconds": preroll, "duration_seconds": duration, "simulated_seconds": simulated,
            "realtime_factor": wall_run / simulated if simulated > 0 else None,
            "frames": seq["frame_count"], "size": manifest["render"]["size"],
            "renderer": manifest["renderer"]["name"], "particles": manifest["simulation"]["particles"],
            "stage_seconds": manifest["stage_seconds"]}
