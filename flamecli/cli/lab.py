"""Commands that inspect the method rather than make a flame: ``flame stress`` (stability at
the extremes, :mod:`flamecli.lab.stress`) and ``flame bench trade`` (cost against error of every
choice, :mod:`flamecli.lab.trade`).

``register(main, bench)`` attaches them to the ``flame`` group and its ``bench`` group.
stdout carries results only (a table, or exactly one JSON object with ``--json``); progress
goes to stderr.  Exit codes: 0 every check as expected, 1 a check failed (the results are
still printed in full), 2 bad input.
"""
from __future__ import annotations

import sys

import click

from .options import declared_option
from .exits import EXIT_FAILED, handle_errors, print_json, warn
from ..io import Progress, probe_folder
from ..runs.distributed import cluster_option, for_command


# --------------------------------------------------------------------------- stress
@click.command("stress")
@click.option("--quick", is_flag=True,
              help="A subset: 2 knob corners (0000, 1111), k 0.01 and 30, dt 0.0005 and 0.01 s, "
                   "emission 1x (24 cases, well under a minute on 2 cores).")
@declared_option("--workers", kind=int, low=1, high=1024, metavar="N",
                 help="Processes running cases in parallel (default: the cores; 1: in this process).")
@cluster_option
@click.option("--thermal", "thermals", multiple=True, metavar="NAME",
              help="Thermal solver(s) to stress (repeatable; default: explicit, cg, amg).")
@declared_option("--time", dest="sim_time", low=0.0, open_low=True, high=10.0, unit="s", metavar="SECONDS",
                 help="Simulated seconds per case (default 0.05).")
@click.option("--preset", default="default", show_default=True, metavar="NAME|PATH",
              help="Preset the knobs, k and dt are applied to.")
@click.option("--json", "as_json", is_flag=True, help='Print one JSON object {"cases": [...], "summary": {...}}.')
@click.option("--quiet", is_flag=True, help="No progress bar.")
@handle_errors
def stress(quick: bool, workers: int | None, cluster: str | None, thermals: tuple[str, ...],
           sim_time: float | None, preset: str, as_json: bool, quiet: bool) -> None:
    """Stability at the extremes: every thermal solver over every corner of the four knobs,
    k in {0.01, 0.5, 3, 30}, dt in {0.0005, 0.001, 0.004, 0.01} and emission 1x and 10x
    (10x the rate from an emitter sqrt(10) times wider), each case for the same simulated time.

    \b
    A case passes when the run ends without an instability, every heat step stays in
    [T_min, T0] within the solver's tolerance and no particle is below the floor.
    Verdicts: cg and amg must pass every case; explicit must fail where dt*lambda_max > 3
    and pass where it is < 1 (stable: null in between). dt*lambda_max is measured on the
    run's own matrices for every solver. Flames that hit the walls or the ceiling are
    flagged meaningless. Exit code 1 when any verdict is not as expected.
    """
    from ..plugins import registry
    from ..lab.stress import THERMALS, format_table, grid, run_stress

    names = thermals or THERMALS
    reg = registry()
    for name in names:
        reg.get("thermal", name)  # unknown names: BadInput, exit 2
    from ..config.presets import load_preset

    load_preset(preset)  # a bad preset fails here, once, not in every worker
    cases = grid(quick, thermals=names, sim_time=sim_time, preset=preset)
    ex = for_command(cluster, workers, warm=[("grid", name) for name in names], quiet=quiet)
    progress = Progress(len(cases), "stress", quiet)
    try:
        result = run_stress(cases, workers=ex, on_done=lambda case: progress.update())
    finally:
        progress.close()
        ex.close()
    if as_json:
        print_json(result)
    else:
        click.echo(format_table(result))
    if not result["summary"]["ok"]:
        warn(f"flame: failed: {result['summary']['unexpected']} stress verdict(s) not as expected")
        sys.exit(EXIT_FAILED)


# --------------------------------------------------------------------------- bench trade
@click.command("trade")
@click.option("--quick", is_flag=True,
              help="A small grid (k 0.5 and 30, dt 0.001 and 0.01 s, PBF iterations 1, 3, 10): a few minutes.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="trade", show_default=True,
              metavar="DIR", help="Folder for trade.csv, trade.md and trade.png (created if missing).")
@click.option("--section", "sections", multiple=True,
              type=click.Choice(["thermal", "pbf", "neighbours", "render"]),
              help="Section(s) to measure (repeatable; default: all).")
@declared_option("--threads", kind=int, low=1, high=4096, metavar="N", help="Worker threads (default: all cores).")
@cluster_option
@click.option("--json", "as_json", is_flag=True, help='Print one JSON object {"rows": [...], "files": {...}, ...}.')
@click.option("--quiet", is_flag=True, help="No progress messages.")
@handle_errors
def trade(quick: bool, out_dir: str, sections: tuple[str, ...], threads: int | None, cluster: str | None,
          as_json: bool, quiet: bool) -> None:
    """Cost against error of every choice, written as DIR/trade.csv, DIR/trade.md and a plot
    DIR/trade.png.

    \b
    thermal     explicit, cg (rtol 1e-2 .. 1e-10), amg and a direct solve on frozen flames
                (heat step only): seconds per step against the error from the direct solve
                at the same dt, and backward Euler's own time-discretisation error
                against the exact solution (expm_multiply); explicit where
                dt*lambda_max > 2 is marked unstable
    pbf         density-constraint iterations: density error and seconds per step
    neighbours  every neighbour search plugin: seconds per step; runs must be identical
    render      the renderers' own benchmark, when flamecli.render is installed

    Exit code 1 when neighbour searches disagree.
    """
    from pathlib import Path

    from ..lab.trade import run_trade
    from ..lab.trade_grid import SECTIONS, full_grid, quick_grid
    from ..lab.trade_report import format_summary, write_outputs

    out = Path(out_dir)
    probe_folder(out, "--out")  # before the measurements, not after them
    chosen = sections or SECTIONS
    say = (lambda message: None) if quiet else (lambda message: warn(f"flame: trade: {message}"))
    from ..lab import trade_plot

    if not trade_plot.available():  # said before the measurements, not after them
        warn("flame: trade: matplotlib is not installed (pip install 'flamecli[plots]'): no trade.png")
    # on a cluster: one job per thermal (snapshot, initial field), PBF and neighbours one each;
    # rows compared with each other are timed in one job (run one worker per machine)
    with for_command(cluster, 1, warm=[(n, t) for n in ("grid", "kdtree", "brute") for t in ("explicit", "cg", "amg")],
                     quiet=quiet) as ex:
        result = run_trade(quick_grid() if quick else full_grid(), sections=chosen, threads=threads, progress=say,
                           executor=ex)
    files = write_outputs(result, out)  # an OSError here (a full disk) is exit 1, kind io
    result["files"] = files
    if as_json:
        print_json(result)
    else:
        click.echo(format_summary(result, files))
    differ = [r["choice"] for r in result["rows"] if r["section"] == "neighbours" and not r["stable"]]
    if differ:
        warn(f"flame: failed: neighbour search(es) {', '.join(differ)} gave different results")
        sys.exit(EXIT_FAILED)


def register(main_group: click.Group, bench_group: click.Group) -> None:
    """Attach ``stress`` to ``main_group`` (``flame stress``) and ``trade`` to ``bench_group``
    (``flame bench trade``)."""
    main_group.add_command(stress)
    bench_group.add_command(trade)
