"""``flame look`` (the look metrics of a folder of frames) and ``flame bench look`` (every
preset and a few knob combinations rendered with the standard measuring set-up, as one table).

The metrics and their definitions are in :mod:`flamecli.render.look`.  stdout carries the result
(a table, or exactly one JSON object with ``--json``); progress goes to stderr.
"""
from __future__ import annotations

import math
import tempfile
from pathlib import Path

import click

from .options import declared_option
from .exits import handle_errors, print_json
from ..render.look import KEYS

#: The standard measuring set-up (`flame render --preset P --duration 4 --fps 30 --size
#: 192x288 --renderer raymarch`).
STANDARD = {"duration": 4.0, "fps": 30.0, "size": (192, 288), "renderer": "raymarch"}
#: Knob combinations that no preset uses, measured beside the presets.
EXTRA_CASES = (
    ("default, turbulence 0.5", "default", {"turbulence": 0.5}),
    ("default, turbulence 1", "default", {"turbulence": 1.0}),
    ("volume 0.6 height 0.3 spread 0.8 turbulence 0.7", "default",
     {"volume": 0.6, "height": 0.3, "spread": 0.8, "turbulence": 0.7}),
)
TABLE_KEYS = ("taper", "tip_width", "flicker_cv", "intermittent_band", "overlap", "pieces", "low_high",
              "flicker_hz", "f_law_hz")


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.3g}"
    return str(v)


@click.command("look")
@click.argument("folder", type=click.Path(file_okay=False))
@click.option("--particles", is_flag=True,
              help="Measure the simulation's particles behind the frames (particles.npz, written by "
                   "`flame render`) instead of the pixels: the particles hotter than the visible "
                   "temperature, drawn as discs of the support radius with the render's camera.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@handle_errors
def look(folder: str, particles: bool, as_json: bool) -> None:
    """The look metrics of a folder of frames and its manifest.json: taper, tip width,
    flicker (coefficient of variation and strongest frequency), intermittent band, overlap of
    consecutive frames, pieces, low/high brightness, and the puffing law's frequency.

    Only frames[].file and frames[].time are read from the manifest (and the emitter radius
    for f_law_hz), so folders other tools made can be measured too. Definitions:
    docs/look.md.
    """
    from ..render.look import look_of_folder
    from ..render.look_particles import look_of_particles

    result = look_of_particles(folder) if particles else look_of_folder(folder)
    if as_json:
        print_json(result)
        return
    for key in KEYS + (("visible_temperature",) if particles else ()):
        click.echo(f"{key:<20} {_fmt(result.get(key))}")


def render_case(preset: str, knobs: dict, out: Path, seed: int, quiet: bool = True) -> dict:
    """Render one case with the standard set-up and return its manifest."""
    from ..lab.measure import default_preroll
    from ..config.presets import load_preset
    from ..render.run import run_render
    from ..solver import Simulation

    scene = load_preset(preset).with_changes(knobs=knobs, seed=seed)
    resolved = scene.resolve()
    preroll = default_preroll(resolved.params)
    return run_render(lambda: Simulation(resolved, threads=None), duration=STANDARD["duration"],
                      fps=STANDARD["fps"], preroll=int(math.ceil(preroll / resolved["dt"] - 1e-9)),
                      out_dir=out, size=STANDARD["size"], renderer=STANDARD["renderer"],
                      ramp=scene.ramp or "blackbody", quiet=quiet, settings=dict(resolved.params))


@click.command("look")
@click.option("--preset", "presets", multiple=True, metavar="NAME",
              help="Preset(s) to measure (repeatable; default: every preset and a few knob combinations).")
@declared_option("--seed", kind=int, default=3, low=0, high=2 ** 63 - 1, show_default=True, show_range=False,
                 help="Seed of every case (0 or more).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help="Keep each case's frames under DIR/<case> (default: a temporary folder).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")
@click.option("--quiet", is_flag=True, help="No progress.")
@handle_errors
def bench_look(presets: tuple[str, ...], seed: int, out_dir: str | None, as_json: bool, quiet: bool) -> None:
    """Render every preset (and a few knob combinations no preset uses) with the standard
    measuring set-up (--duration 4 --fps 30 --size 192x288 --renderer raymarch) and print
    their look metrics, the particle silhouette's taper and flicker beside the pixels', the
    live particle count and dt."""
    import sys

    from ..render.look_particles import agreement
    from ..config.presets import list_presets

    if presets:
        cases = [(p, p, {}) for p in presets]
    else:
        cases = [(p["name"], p["name"], {}) for p in list_presets()] + list(EXTRA_CASES)
    rows = {}
    with tempfile.TemporaryDirectory(prefix="flame-bench-look-") as tmp:
        base = Path(out_dir) if out_dir else Path(tmp)
        for i, (label, preset, knobs) in enumerate(cases):
            if not quiet:
                print(f"bench look: [{i + 1}/{len(cases)}] {label}", file=sys.stderr, flush=True)
            slug = "".join(c if c.isalnum() else "_" for c in label).strip("_")
            m = render_case(preset, knobs, base / slug, seed, quiet=True)
            look = dict(m["look"])
            parts = look.pop("particles")
            live = [f["particles"] for f in m["frames"]]
            rows[label] = {**look, "particles_look": parts, "agreement": agreement(look, parts),
                           "live_particles": sum(live) / len(live), "dt": m["sequence"]["dt"],
                           "knobs": m["scene"]["knobs"], "realtime_factor": m["realtime_factor"]}
    if as_json:
        print_json({"setup": {**STANDARD, "seed": seed}, "cases": rows})
        return
    head = ["case"] + list(TABLE_KEYS) + ["particles taper", "particles flicker", "live", "dt"]
    click.echo("| " + " | ".join(head) + " |")
    click.echo("|" + "---|" * len(head))
    for label, r in rows.items():
        cells = [label] + [_fmt(r.get(k)) for k in TABLE_KEYS]
        cells += [_fmt(r["particles_look"].get("taper")), _fmt(r["particles_look"].get("flicker_cv")),
                  f"{r['live_particles']:.0f}", _fmt(r["dt"])]
        click.echo("| " + " | ".join(cells) + " |")


def register(main: click.Group, bench: click.Group) -> None:
    main.add_command(look)
    bench.add_command(bench_look)
