"""What ``flame render`` takes from its user, checked: the frame size, camera, flipbook and
preview options and the time-based frame schedule (``--duration``, ``--fps``; ``--steps``
and ``--every`` the expert override).  Everything a user can get wrong raises
:class:`~flamecli.config.params.BadInput` with the option, the value and what was expected.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from ..config.params import BadInput
from . import output
from .camera import Camera

SIZE_LIMITS = (8, 8192)

def parse_size(text: Any) -> tuple[int, int]:
    """``--size WxH`` (e.g. ``512x512``) -> ``(width, height)``."""
    if isinstance(text, (tuple, list)) and len(text) == 2:
        w, h = text
    else:
        parts = str(text).lower().replace(" ", "").split("x")
        if len(parts) != 2 or not all(p.isdigit() for p in parts):
            raise BadInput(f"--size {text!r}: expected WIDTHxHEIGHT in pixels, e.g. 512x512")
        w, h = (int(p) for p in parts)
    lo, hi = SIZE_LIMITS
    if not (lo <= int(w) <= hi and lo <= int(h) <= hi):
        raise BadInput(f"--size {text!r}: width and height must each be in [{lo}, {hi}] pixels")
    return int(w), int(h)


_CAMERA_KEYS = ("distance", "elevation", "azimuth", "fov")


def parse_camera(text: Any) -> Camera:
    """``--camera distance=6,elevation=10,azimuth=30,fov=30`` -> :class:`Camera`; any subset
    of the keys, the rest default (distance ``auto``: fit the flame into the picture)."""
    if isinstance(text, Camera):
        return text
    if text is None or text == "":
        return Camera()
    if isinstance(text, Mapping):
        items = dict(text)
    else:
        items = {}
        for part in str(text).split(","):
            if not part.strip():
                continue
            if "=" not in part:
                raise BadInput(f"--camera {text!r}: expected KEY=VALUE pairs separated by commas "
                               f"(keys: {', '.join(_CAMERA_KEYS)}), e.g. distance=6,elevation=10")
            key, value = (s.strip() for s in part.split("=", 1))
            if key in items:
                raise BadInput(f"--camera {text!r}: {key!r} is given twice")
            items[key] = value
    unknown = set(items) - set(_CAMERA_KEYS)
    if unknown:
        raise BadInput(f"--camera {text!r}: unknown key(s) {', '.join(sorted(unknown))}; "
                       f"allowed: {', '.join(_CAMERA_KEYS)}")
    values: dict[str, Any] = {}
    for key, value in items.items():
        if key == "distance" and str(value).lower() == "auto":
            values[key] = None
            continue
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise BadInput(f"--camera {key}={value!r} is not a number"
                           + (" (or 'auto')" if key == "distance" else "")) from None
        if not math.isfinite(number):
            raise BadInput(f"--camera {key}={value!r} is not finite")
        values[key] = number
    try:
        return Camera(**values)
    except BadInput as exc:
        raise BadInput(f"--camera {text!r}: {exc}") from None


def parse_flipbook(text: Any) -> tuple[int, int] | None:
    """``--flipbook COLSxROWS`` (e.g. ``8x4``) -> ``(cols, rows)``; None/empty: no sheet."""
    if text is None or text == "":
        return None
    if isinstance(text, (tuple, list)) and len(text) == 2:
        cols, rows = text
    else:
        parts = str(text).lower().replace(" ", "").split("x")
        if len(parts) != 2 or not all(p.isdigit() for p in parts):
            raise BadInput(f"--flipbook {text!r}: expected COLSxROWS, e.g. 8x4")
        cols, rows = (int(p) for p in parts)
    if not (1 <= int(cols) <= 256 and 1 <= int(rows) <= 256):
        raise BadInput(f"--flipbook {text!r}: columns and rows must each be in [1, 256]")
    return int(cols), int(rows)


def parse_preview(text: Any) -> str | None:
    """``--preview gif|apng`` (or none)."""
    if text is None or text == "" or str(text).lower() == "none":
        return None
    kind = str(text).lower()
    if kind not in output.PREVIEWS:
        raise BadInput(f"--preview {text!r}: expected one of {', '.join(output.PREVIEWS)} (or none)")
    return kind


def positive_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise BadInput(f"{name} {value!r}: expected an integer >= {minimum}")
    return int(value)


#: Defaults of the time-based schedule (``--duration``, ``--fps``) and their allowed ranges.
DEFAULT_DURATION_S = 4.0
DEFAULT_FPS = 30.0
DURATION_RANGE_S = (0.0, 600.0)  # (exclusive, inclusive]
FPS_RANGE = (0.0, 240.0)  # (exclusive, inclusive]


def number_in(name: str, value: Any, low: float, high: float, unit: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise BadInput(f"{name} {value!r} is not a number (allowed ({low:g}, {high:g}] {unit})") from None
    if not (math.isfinite(number) and low < number <= high):
        raise BadInput(f"{name} {value!r} is out of range: allowed ({low:g}, {high:g}] {unit}")
    return number


def frame_schedule(dt: float, *, duration: Any = None, fps: Any = DEFAULT_FPS, steps: Any = None,
                   every: Any = None) -> list[int]:
    """The step (counted after the pre-roll) each frame shows.

    Time-based (the default): ``round(duration * fps)`` frames, frame ``k`` at ``k / fps``
    simulated seconds after the pre-roll, rounded to the nearest step (frame 0 is the state
    right after the pre-roll).  Expert override: ``steps`` and/or ``every`` given, frame
    ``i`` shows the state ``(i + 1) * every`` steps after the pre-roll, ``steps // every``
    frames."""
    fps = number_in("--fps", fps, *FPS_RANGE, "frames per second")
    if steps is not None or every is not None:
        every = positive_int("--every", 1 if every is None else every, 1)
        steps = positive_int("--steps", every if steps is None else steps, 1)
        if steps // every < 1:
            raise BadInput(f"--steps {steps} with --every {every} renders no frame: --steps must be at least --every")
        return [(i + 1) * every for i in range(steps // every)]
    duration = number_in("--duration", DEFAULT_DURATION_S if duration is None else duration,
                          *DURATION_RANGE_S, "seconds")
    n = max(1, int(round(duration * fps)))
    return [int(round(k / (fps * dt))) for k in range(n)]
