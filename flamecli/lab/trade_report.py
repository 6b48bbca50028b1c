"""What ``flame bench trade`` (:mod:`.trade`) writes: ``trade.csv``, ``trade.md``, ``trade.png``
(:mod:`.trade_plot`, with matplotlib) and the summary it prints, with the cheapest thermal
choice as accurate as backward Euler for each problem."""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from . import trade_plot
from .trade_grid import COLUMNS


#: A choice is "as accurate as backward Euler" when its error from the exact solution is at
#: most this multiple of backward Euler's own (the direct solve's) time-discretisation error.
AS_ACCURATE = 1.1


def cheapest_as_accurate(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """For each thermal (snapshot, initial, k, dt): the cheapest stable choice whose error from
    the exact solution is within :data:`AS_ACCURATE` times backward Euler's own (a tighter
    solve buys nothing: the time step's error dominates; explicit qualifies where its own
    time error is as small)."""
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in rows:
        if r["section"] == "thermal":
            groups.setdefault((r["snapshot"], r["initial"], r["k"], r["dt"]), []).append(r)
    out = []
    for (snap, init, k, dt), rs in groups.items():
        limit = AS_ACCURATE * max(rs[0]["time_error"] or 0.0, 1e-12)
        ok = [r for r in rs if r["stable"] and r["error_vs_exact"] is not None and r["error_vs_exact"] <= limit]
        best = min(ok, key=lambda r: r["seconds_per_step"]) if ok else None
        explicit = next((r for r in rs if r["choice"] == "explicit"), None)
        out.append({"snapshot": snap, "initial": init, "k": k, "dt": dt,
                    "time_error": rs[0]["time_error"], "dt_lambda_max": rs[0]["dt_lambda_max"],
                    "best": f"{best['choice']} {best['setting']}".strip() if best else None,
                    "best_seconds_per_step": best["seconds_per_step"] if best else None,
                    "explicit_stable": explicit["stable"] if explicit else None})
    return out


# --------------------------------------------------------------------------- writing
def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "" if not math.isfinite(v) else repr(v)
    return str(v)


def to_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in COLUMNS])
    return buf.getvalue()


def _g(v: Any, spec: str = ".3g") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "**no**"
    if isinstance(v, (int, float)):
        return format(v, spec)
    return str(v)


def _md_table(header: Sequence[str], lines: Iterable[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(line) + " |" for line in lines]
    return out


def to_markdown(result: Mapping[str, Any]) -> str:
    rows = result["rows"]
    grid = result["grid"]
    md = ["# flame bench trade", "",
          f"{len(rows)} rows, {result['wall_seconds']:.1f} s. Columns of `trade.csv`: "
          + ", ".join(f"`{c}`" for c in COLUMNS) + ".", ""]
    thermal = [r for r in rows if r["section"] == "thermal"]
    if thermal:
        md += ["## Thermal solvers on frozen flames", "",
               f"Heat step only, {grid['t_end']:g} s simulated per run; `error`: max |T - T_direct| (K) at the "
               "same dt; `vs exact`: max |T - exp(-t L/dt) T0| (K); `time err`: the direct solve's own "
               "distance from exact (backward Euler's time-discretisation error). Explicit runs with "
               "dt*lambda_max > 2 are unstable and not reported.", "",
               "### Cheapest choice as accurate as backward Euler", "",
               f"Error from the exact solution within {AS_ACCURATE:g} times backward Euler's own time error.", ""]
        md += _md_table(["snapshot", "initial", "k", "dt", "dt λmax", "time err (K)", "cheapest", "ms/step",
                         "explicit stable"],
                        ([b["snapshot"], b["initial"], _g(b["k"]), _g(b["dt"]), _g(b["dt_lambda_max"]),
                          _g(b["time_error"]), b["best"] or "—",
                          _g(None if b["best_seconds_per_step"] is None else 1e3 * b["best_seconds_per_step"]),
                          _g(b["explicit_stable"])] for b in cheapest_as_accurate(rows)))
        md += ["", "### Every run", ""]
        md += _md_table(["snapshot", "initial", "k", "dt", "steps", "choice", "setting", "stable", "ms/step",
                         "iters/step", "error (K)", "vs exact (K)", "time err (K)", "dt λmax"],
                        ([r["snapshot"], r["initial"], _g(r["k"]), _g(r["dt"]), _g(r["steps"], "d"), r["choice"],
                          r["setting"] or "", _g(r["stable"]), _g(1e3 * r["seconds_per_step"]),
                          _g(r["iterations_per_step"]), _g(r["error"]), _g(r["error_vs_exact"]), _g(r["time_error"]),
                          _g(r["dt_lambda_max"])] for r in thermal))
    pbf = [r for r in rows if r["section"] == "pbf"]
    if pbf:
        md += ["", "## PBF iterations", "",
               "Running `thesis` flames; density error = mean |C| after the last iteration, averaged over "
               "the measured steps.", ""]
        md += _md_table(["relaxation", "iterations", "density error", "ms/step", "note"],
                        ([r["choice"], str(r["iterations_per_step"]), _g(r["error"], ".4f"),
                          _g(1e3 * r["seconds_per_step"]), r["note"] or ""] for r in pbf))
    nbr = [r for r in rows if r["section"] == "neighbours"]
    if nbr:
        md += ["", "## Neighbour search", ""]
        md += _md_table(["plugin", "ms/step (neighbour stage)", "identical", "note"],
                        ([r["choice"], _g(1e3 * r["seconds_per_step"]), _g(r["stable"]), r["note"] or ""] for r in nbr))
    ren = [r for r in rows if r["section"] == "render"]
    if ren:
        md += ["", "## Renderers", ""]
        md += _md_table(["renderer", "size", "ms/frame", "error %", "note"],
                        ([r["choice"], r["setting"] or "", _g(None if r["seconds_per_step"] is None else 1e3 * r["seconds_per_step"]),
                          _g(r["error"]), r["note"] or ""] for r in ren))
    return "\n".join(md) + "\n"


def write_outputs(result: Mapping[str, Any], out_dir: str | Path) -> dict[str, str]:
    """Write ``trade.csv``, ``trade.md`` and, where matplotlib is installed (the ``plots``
    extra), ``trade.png`` into ``out_dir`` (created if missing), each atomically; returns
    their paths."""
    from ..io import atomic_path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {"csv": out / "trade.csv", "markdown": out / "trade.md"}
    with atomic_path(files["csv"]) as tmp:
        tmp.write_text(to_csv(result["rows"]), encoding="utf-8")
    with atomic_path(files["markdown"]) as tmp:
        tmp.write_text(to_markdown(result), encoding="utf-8")
    if trade_plot.available():
        files["png"] = out / "trade.png"
        with atomic_path(files["png"]) as tmp:
            trade_plot.save_png(result, tmp)
    return {k: str(v) for k, v in files.items()}


def format_summary(result: Mapping[str, Any], files: Mapping[str, str] | None = None) -> str:
    """What ``bench trade`` prints: the cheapest choice as accurate as backward Euler for each
    thermal problem, then PBF, neighbours and renderers."""
    rows = result["rows"]
    lines = []
    best = cheapest_as_accurate(rows)
    if best:
        lines.append(f"{'snapshot':<8} {'initial':<7} {'k':>5} {'dt':>7} {'time err K':>10}  "
                     f"{'cheapest as accurate':<20} {'ms/step':>8}  explicit")
        for b in best:
            lines.append(f"{b['snapshot']:<8} {b['initial']:<7} {b['k']:>5g} {b['dt']:>7g} {_g(b['time_error']):>10}  "
                         f"{(b['best'] or '-'):<20} {_g(None if b['best_seconds_per_step'] is None else 1e3 * b['best_seconds_per_step']):>8}  "
                         f"{'stable' if b['explicit_stable'] else 'UNSTABLE'}")
    for r in rows:
        if r["section"] == "pbf":
            lines.append(f"pbf {r['choice']:<16} {r['setting']:<14} density error {_g(r['error'], '.4f')}  "
                         f"{1e3 * r['seconds_per_step']:.2f} ms/step")
        elif r["section"] == "neighbours":
            lines.append(f"neighbours {r['choice']:<8} {1e3 * r['seconds_per_step']:.2f} ms/step  "
                         f"{'identical' if r['stable'] else 'DIFFERS'}")
        elif r["section"] == "render":
            ms = None if r["seconds_per_step"] is None else 1e3 * r["seconds_per_step"]
            lines.append(f"render {r['choice']:<9} {r['setting'] or '':<16} {_g(ms)} ms/frame  error {_g(r['error'])} %"
                         + (f"  {r['note']}" if not r["stable"] else ""))
    lines.append(f"{len(rows)} rows in {result['wall_seconds']:.1f} s")
    if files:
        lines.append("wrote " + ", ".join(files.values()))
    return "\n".join(lines)
