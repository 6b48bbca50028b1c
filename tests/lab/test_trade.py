"""``flame bench trade`` on a tiny grid: the three files with the declared columns; CG's error
from the same-dt direct solve falls as its tolerance tightens; explicit beyond its limit is
marked unstable; neighbour searches agree bit for bit."""
from __future__ import annotations

import csv
import json

import click
import numpy as np
import pytest
from click.testing import CliRunner

from flamecli.lab import trade, trade_grid, trade_report, trade_runs
from flamecli.cli.lab import register

TINY = trade_grid.Grid(ks=(0.5, 30.0), dts=(0.001, 0.01), t_end=0.01, snapshots=(("default", {}),), snapshot_steps=40,
                       initials=("flame", "random"), repeats=1, pbf_iterations=(1, 3), pbf_relaxations=(0.001,),
                       pbf_preroll=10, pbf_steps=3, neighbour_preroll=10, neighbour_steps=3)


@pytest.fixture(scope="module")
def tiny_result():
    return trade.run_trade(TINY, sections=("thermal", "pbf", "neighbours"), threads=1)


def test_three_files_with_the_columns(tiny_result, tmp_path):
    files = trade_report.write_outputs(tiny_result, tmp_path / "out")
    with open(files["csv"], newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0].keys()) == trade_grid.COLUMNS
    assert {r["section"] for r in rows} == {"thermal", "pbf", "neighbours"}
    assert len(rows) == len(tiny_result["rows"])
    md = open(files["markdown"]).read()
    for heading in ("## Thermal solvers", "### Cheapest choice", "## PBF iterations", "## Neighbour search"):
        assert heading in md
    from PIL import Image

    with Image.open(files["png"]) as img:  # two dt columns of panels, three thermal/other rows
        assert img.format == "PNG" and img.size[0] >= 2 * 300 and img.size[1] >= 3 * 250
        assert len(img.convert("RGB").getcolors(1 << 16) or ()) > 20  # drawn on, not blank
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["trade.csv", "trade.md", "trade.png"]


def test_figure_has_a_panel_per_k_and_dt_and_one_per_other_section(tiny_result):
    from flamecli.lab import trade_plot

    fig = trade_plot.figure(tiny_result)
    drawn = [ax for ax in fig.axes if ax.axison]
    titles = {ax.get_title() for ax in drawn}
    assert {f"k = {k:g}, dt = {dt:g} s" for k in TINY.ks for dt in TINY.dts} <= titles
    assert {"neighbour search", "PBF iterations (labels): cost vs density error"} <= titles
    assert len(drawn) == len(TINY.ks) * len(TINY.dts) + 2
    thermal = [ax for ax in drawn if ax.get_title().startswith("k = ")]
    assert all(ax.get_xscale() == "log" and ax.get_yscale() == "log" for ax in thermal)


def test_without_matplotlib_the_csv_and_markdown_are_still_written(tiny_result, tmp_path, monkeypatch):
    from flamecli.lab import trade_plot

    monkeypatch.setattr(trade_plot, "available", lambda: False)
    files = trade_report.write_outputs(tiny_result, tmp_path / "out")
    assert set(files) == {"csv", "markdown"}
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["trade.csv", "trade.md"]


def test_cg_error_falls_as_the_tolerance_tightens(tiny_result):
    thermal = [r for r in tiny_result["rows"] if r["section"] == "thermal"]
    groups = {(r["initial"], r["k"], r["dt"]) for r in thermal}
    assert len(groups) == 2 * 2 * 2
    for key in groups:
        cg = [r for r in thermal if (r["initial"], r["k"], r["dt"]) == key and r["choice"] == "cg"]
        cg.sort(key=lambda r: -float(r["setting"].split("=")[1]))  # loose to tight
        errors = [r["error"] for r in cg]
        assert len(errors) == len(trade_grid.CG_RTOLS) and all(r["stable"] for r in cg)
        for looser, tighter in zip(errors, errors[1:]):
            assert tighter <= looser * (1 + 1e-9) or tighter < 1e-9, (key, errors)
        assert errors[-1] < 1e-3 * max(errors[0], 1e-9) or errors[-1] < 1e-9, (key, errors)
        iterations = [r["iterations_per_step"] for r in cg]
        assert iterations == sorted(iterations)
        direct = next(r for r in thermal if (r["initial"], r["k"], r["dt"]) == key and r["choice"] == "direct")
        assert direct["error"] == 0.0 and direct["time_error"] > 0
        # a converged solve inherits backward Euler's time error exactly
        assert cg[-1]["error_vs_exact"] == pytest.approx(direct["time_error"], rel=1e-3, abs=1e-6)


def test_explicit_beyond_its_limit_is_marked_unstable(tiny_result):
    explicit = [r for r in tiny_result["rows"] if r["section"] == "thermal" and r["choice"] == "explicit"]
    assert explicit
    for r in explicit:
        assert r["dt_lambda_max"] is not None
        if r["dt_lambda_max"] > 2:
            assert r["stable"] is False and r["error"] is None and "unstable" in r["note"]
        else:
            assert r["stable"] is True and np.isfinite(r["error"])
    assert any(r["stable"] is False for r in explicit)  # k = 30


def test_pbf_and_neighbours(tiny_result):
    pbf = [r for r in tiny_result["rows"] if r["section"] == "pbf"]
    assert [r["iterations_per_step"] for r in pbf] == [1, 3]
    assert all(r["error"] > 0 and r["seconds_per_step"] > 0 for r in pbf)
    nbr = [r for r in tiny_result["rows"] if r["section"] == "neighbours"]
    assert {"grid", "kdtree", "brute"} <= {r["choice"] for r in nbr}
    assert all(r["stable"] and r["error"] == 0.0 for r in nbr)


def test_render_rows_when_the_render_bench_fails(monkeypatch):
    """A failing render bench gives one row saying why; the other sections are kept."""
    from flamecli.render import bench

    def broken(**kwargs):
        raise RuntimeError("no context")

    monkeypatch.setattr(bench, "bench_render", broken)
    rows = trade_runs.render_rows(TINY)
    assert len(rows) == 1
    assert rows[0]["section"] == "render" and rows[0]["stable"] is False
    assert rows[0]["note"] == "render bench failed: RuntimeError: no context"


def test_cli_writes_the_files(tmp_path, monkeypatch):
    monkeypatch.setattr(trade_grid, "quick_grid", lambda: TINY)
    main, bench = click.Group("flame"), click.Group("bench")
    main.add_command(bench)
    register(main, bench)
    out = tmp_path / "t"
    res = CliRunner().invoke(main, ["bench", "trade", "--quick", "--section", "thermal", "--out", str(out),
                                    "--json", "--threads", "1"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert set(data["files"]) == {"csv", "markdown", "png"}
    assert all((out / name).exists() for name in ("trade.csv", "trade.md", "trade.png"))
    assert {r["section"] for r in data["rows"]} == {"thermal"}
    blocked = tmp_path / "file"
    blocked.write_text("x")
    res = CliRunner().invoke(main, ["bench", "trade", "--quick", "--out", str(blocked)])
    assert res.exit_code == 2
