"""Helpers that several command modules share (the run's rerun recording block, the JSON
schema version)."""
from __future__ import annotations

import click

from ..recording import recorder_from_options


class run_recording:
    """The run's rerun recorder (or None), closed as complete only when the block succeeds."""

    def __init__(self, opts, sim=None):
        self.opts, self.sim, self.rec = opts, sim, None

    def __enter__(self):
        self.rec = recorder_from_options(self.opts, self.sim)
        return self.rec

    def __exit__(self, exc_type, exc, tb):
        if self.rec is not None:
            self.rec.close(ok=exc_type is None)
        return False


#: The longest simulated time any command runs (--window, --preroll, --duration), seconds.
MAX_SIM_SECONDS = 600.0


def print_summary(rows) -> None:
    click.echo(f"  {'knob':<11} {'metric':<18} {'R^2':>7} {'max dev':>8}  cross-talk (fraction of own range)")
    for row in rows:
        ct = ", ".join(f"{m} {v:+.3f}" if v is not None else f"{m} -" for m, v in row["cross_talk"].items())
        click.echo(f"  {row['knob']:<11} {row['metric']:<18} {row['r2']:7.4f} {100 * row['max_deviation']:7.1f}%  {ct}")
