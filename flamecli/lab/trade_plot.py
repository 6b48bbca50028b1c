"""The trade benchmark's figure (``trade.png``), drawn with matplotlib (the ``plots`` extra).

One cost-vs-error panel per (k, dt) for the first snapshot and initial field (cg's curve
through its tolerances, amg and explicit as markers, the direct solve's cost and backward
Euler's time error as dashed lines), then one panel each for PBF iterations, neighbour search
and renderers.  matplotlib is imported only here and only when a figure is drawn, through its
object interface (no pyplot state).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

PANEL_INCHES = (3.6, 2.8)
COLOURS = {"cg": "tab:blue", "amg": "tab:red", "explicit": "tab:green", "direct": "0.45", "time": "tab:orange"}


class PlotsUnavailable(RuntimeError):
    """matplotlib is not installed: ``pip install 'flamecli[plots]'``."""


def available() -> bool:
    """Whether matplotlib (the ``plots`` extra) can be imported."""
    import importlib.util

    return importlib.util.find_spec("matplotlib") is not None


def _figure_class():
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:  # the optional extra
        raise PlotsUnavailable("trade.png needs matplotlib: pip install 'flamecli[plots]'") from exc
    return Figure


def _positive(values) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(v) and v > 0]


def _thermal_panel(ax, rows, t_end: float) -> None:
    cg = [r for r in rows if r["choice"] == "cg" and r["stable"]]
    if cg:
        ax.plot([r["error"] for r in cg], [r["seconds_per_step"] for r in cg], "o-", color=COLOURS["cg"],
                label="cg (rtol 1e-2 .. 1e-10)")
        for r in (cg[0], cg[-1]):
            ax.annotate(r["setting"].split("e")[-1], (r["error"], r["seconds_per_step"]), fontsize=7,
                        color=COLOURS["cg"], xytext=(3, 3), textcoords="offset points")
    notes = []
    for r in rows:
        if r["choice"] == "amg" and r["stable"]:
            ax.plot([r["error"]], [r["seconds_per_step"]], "s", color=COLOURS["amg"], label="amg")
        elif r["choice"] == "explicit":
            if r["stable"]:
                ax.plot([r["error"]], [r["seconds_per_step"]], "^", color=COLOURS["explicit"], label="explicit")
            else:
                notes.append(f"explicit unstable (dt*lambda_max {r['dt_lambda_max']:.3g})")
        elif r["choice"] == "direct":
            ax.axhline(r["seconds_per_step"], ls="--", lw=1, color=COLOURS["direct"], label="direct: cost")
    if rows[0]["time_error"] and rows[0]["time_error"] > 0:
        ax.axvline(rows[0]["time_error"], ls="--", lw=1, color=COLOURS["time"], label="backward Euler's time error")
    zero = [f"{r['choice']} {r['setting'] or ''}".strip() for r in rows
            if r["stable"] and r["choice"] != "direct" and r["error"] is not None and r["error"] <= 0]
    if zero:
        notes.append("error 0 (not drawn): " + ", ".join(zero)[:60])
    for i, note in enumerate(notes):
        ax.text(0.02, 0.97 - 0.07 * i, note, transform=ax.transAxes, fontsize=7, va="top", color="0.35")
    if _positive(r["error"] for r in rows) and _positive(r["seconds_per_step"] for r in rows):
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_xlabel(f"max |T - T_direct| (K) after {t_end:g} s")
    ax.set_ylabel("seconds per step")


def _pbf_panel(ax, rows) -> None:
    for choice in dict.fromkeys(r["choice"] for r in rows):
        cr = [r for r in rows if r["choice"] == choice]
        line, = ax.plot([r["error"] for r in cr], [r["seconds_per_step"] for r in cr], "o-", label=choice)
        for r in cr:
            ax.annotate(str(r["iterations_per_step"]), (r["error"], r["seconds_per_step"]), fontsize=7,
                        color=line.get_color(), xytext=(3, 3), textcoords="offset points")
    ax.set_yscale("log")
    ax.set(title="PBF iterations (labels): cost vs density error", xlabel="mean |C|", ylabel="seconds per step")
    ax.legend(fontsize=7)


def _neighbour_panel(ax, rows) -> None:
    names = [r["choice"] + ("" if r["stable"] else " DIFFERS") for r in rows]
    ax.bar(names, [r["seconds_per_step"] for r in rows], color=[f"C{i}" for i in range(len(rows))])
    ax.set_yscale("log")
    ax.set(title="neighbour search", ylabel="seconds per step (stage)")


def _render_panel(ax, rows) -> None:
    ok = [r for r in rows if r["stable"] and r["seconds_per_step"] is not None]
    for choice in dict.fromkeys(r["choice"] for r in ok):
        cr = [r for r in ok if r["choice"] == choice]
        ax.plot([r["error"] for r in cr], [r["seconds_per_step"] for r in cr], "s", label=choice)
    if ok:
        ax.set_yscale("log")
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no renderer measured", transform=ax.transAxes, ha="center")
    ax.set(title="renderers: cost vs error", xlabel="error %", ylabel="seconds per frame")


def figure(result: Mapping[str, Any]):
    """The trade figure of ``result`` (from :func:`flamecli.lab.trade.run_trade`) as a matplotlib
    ``Figure``; raises :class:`PlotsUnavailable` without matplotlib."""
    Figure = _figure_class()
    rows = result["rows"]
    thermal = [r for r in rows if r["section"] == "thermal"]
    first = (thermal[0]["snapshot"], thermal[0]["initial"]) if thermal else None
    ks = sorted({r["k"] for r in thermal})
    dts = sorted({r["dt"] for r in thermal})
    others = [s for s in ("pbf", "neighbours", "render") if any(r["section"] == s for r in rows)]
    cols = max(len(dts), len(others), 1)
    n_rows = max(1, len(ks) + (1 if others else 0))
    fig = Figure(figsize=(cols * PANEL_INCHES[0], n_rows * PANEL_INCHES[1] + 0.6), layout="constrained")
    axes = fig.subplots(n_rows, cols, squeeze=False)
    used = set()
    for i, k in enumerate(ks):
        for j, dt in enumerate(dts):
            rs = [r for r in thermal if r["k"] == k and r["dt"] == dt and (r["snapshot"], r["initial"]) == first]
            if rs:
                _thermal_panel(axes[i][j], rs, result["grid"]["t_end"])
                axes[i][j].set_title(f"k = {k:g}, dt = {dt:g} s", fontsize=9)
                used.add((i, j))
    draw = {"pbf": _pbf_panel, "neighbours": _neighbour_panel, "render": _render_panel}
    for j, section in enumerate(others):
        draw[section](axes[len(ks)][j], [r for r in rows if r["section"] == section])
        axes[len(ks)][j].title.set_fontsize(9)
        used.add((len(ks), j))
    for i in range(n_rows):
        for j in range(cols):
            if (i, j) not in used:
                axes[i][j].set_axis_off()
    if thermal:
        handles = {}
        for i, j in used:
            for h, label in zip(*axes[i][j].get_legend_handles_labels()):
                if i < len(ks):
                    handles.setdefault(label, h)
        fig.legend(handles.values(), handles.keys(), loc="outside upper center", ncols=len(handles), fontsize=8,
                   title=f"thermal: seconds per heat step vs error; snapshot {first[0]}, initial {first[1]}",
                   title_fontsize=8)
    return fig


def save_png(result: Mapping[str, Any], path: str | Path) -> None:
    """Draw :func:`figure` into the PNG file ``path``."""
    figure(result).savefig(path, format="png", dpi=100)
