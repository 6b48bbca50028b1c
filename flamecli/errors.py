"""Errors with a kind, so the CLI can map them to exit codes and JSON error objects."""
from __future__ import annotations

from .config.params import BadInput  # noqa: F401  (re-exported: bad user input, exit code 2)


class FlameWarning(UserWarning):
    """Something a run should say but that does not stop it (the library warns with
    :mod:`warnings`; the CLI prints each distinct one once on stderr)."""


class Unstable(RuntimeError):
    """Raised by a stage whose result is unstable, non-finite or out of physical bounds.

    The message carries the cause with its numbers, e.g. ``dt*lambda_max = 182 > 2``.
    """


class SimulationError(RuntimeError):
    """A run that failed (exit code 1): which kind, which stage, which step, and why."""

    def __init__(self, kind: str, message: str, stage: str | None = None, step: int | None = None):
        super().__init__(message)
        self.kind = kind
        self.message = message
        self.stage = stage
        self.step = step

    def as_dict(self) -> dict:
        return {"kind": self.kind, "message": self.message, "stage": self.stage, "step": self.step}

    def __str__(self) -> str:
        where = []
        if self.stage:
            where.append(f"stage {self.stage}")
        if self.step is not None:
            where.append(f"step {self.step}")
        return f"{self.kind}: {self.message}" + (f" ({', '.join(where)})" if where else "")
