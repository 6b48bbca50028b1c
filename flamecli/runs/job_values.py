"""The words of a job specification (:mod:`flamecli.runs.jobs`): its kinds and option names,
the operator's :class:`Limits`, the error that names a field, and the checks of one JSON
value (a number, an integer, an object) that every part of the validation shares."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping

from ..config.params import BadInput, Param

KINDS = ("render", "simulate", "measure")
TOP_KEYS = ("kind", "preset", "knobs", "set", "seed", "control", "threads", "options")
OPTION_KEYS = {
    "render": ("duration", "fps", "size", "renderer", "ramp", "camera", "preview", "flipbook",
               "preroll", "steps", "every", "format", "export", "motion_vectors"),
    "simulate": ("steps",),
    "measure": ("window", "seeds"),
}
#: The CLI's default where a job leaves ``steps`` out (``flame simulate --help``; the render's
#: duration and fps come from :mod:`flamecli.render.options`).
SIMULATE_DEFAULT_STEPS = 200


@dataclass(frozen=True)
class Limits:
    """What an operator allows one job (``flame serve --max-...``); sane defaults."""

    max_side: int = 1024            # pixels, each of width and height
    max_frames: int = 600           # frames of a render
    max_duration: float = 20.0      # simulated seconds (render duration, pre-roll, simulate, window end)
    max_particles: int = 200_000    # estimated live particles: emission rate x lifetime
    max_seeds: int = 10             # seeds of a measurement

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class JobError(BadInput):
    """A job that does not validate: ``field`` names the part (``knobs.height``)."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name
        self.message = message

    def as_dict(self) -> dict[str, str]:
        return {"kind": "bad_input", "field": self.field, "message": self.message}



def is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def typed(field_name: str, param: Param, value: Any) -> Any:
    """JSON values must already have the declared type (no "0.5" for a number)."""
    kind = param.kind
    if param.choices is not None or kind is str:
        ok = isinstance(value, str)
        expected = "text" if param.choices is None else param.range_text()
    elif kind is bool:
        ok, expected = isinstance(value, bool), "true or false"
    elif kind is int:
        ok = is_number(value) and float(value).is_integer()
        expected = f"an integer in {param.range_text()}"
    else:
        ok, expected = is_number(value), f"a number in {param.range_text()}"
    if not ok:
        raise JobError(field_name, f"{value!r} has the wrong type: expected {expected}")
    try:
        return param.coerce(value)
    except BadInput as exc:
        raise JobError(field_name, str(exc)) from None


def mapping(field_name: str, value: Any) -> dict:
    if not isinstance(value, Mapping):
        raise JobError(field_name, f"expected an object, got {type(value).__name__}")
    return dict(value)


def integer(field_name: str, value: Any, low: int, high: int | None = None) -> int:
    if not is_number(value) or not float(value).is_integer():
        raise JobError(field_name, f"{value!r} is not an integer")
    value = int(value)
    if value < low or (high is not None and value > high):
        hi = "inf" if high is None else str(high)
        raise JobError(field_name, f"{value} is out of range: allowed [{low}, {hi}]")
    return value


def number(field_name: str, value: Any, low: float, high: float, low_open: bool = False,
           unit: str = "") -> float:
    if not is_number(value) or not math.isfinite(float(value)):
        raise JobError(field_name, f"{value!r} is not a finite number")
    value = float(value)
    if (value <= low if low_open else value < low) or value > high:
        bracket = "(" if low_open else "["
        raise JobError(field_name, f"{value:g} is out of range: allowed {bracket}{low:g}, {high:g}]"
                       + (f" {unit}" if unit else ""))
    return value


def refuse_path(field_name: str, text: str, allow_paths: bool, what: str) -> None:
    if not allow_paths:
        raise JobError(field_name, f"{text!r}: a job may name only {what}, not a file on the machine "
                                   f"that runs it")



def cli_text(value: Any) -> str:
    """A value as the command line takes it (floats exactly, booleans as true/false)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if value is None:
        return "auto"
    return str(value)
