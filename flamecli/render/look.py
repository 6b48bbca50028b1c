"""The look meter: what the frames of a flame show, measured from the PNG frames alone (or,
for comparison, from the simulation's particles drawn as discs with the render's camera).

The definitions are fixed so that everyone measures the same thing (issue "Time in seconds,
and a meter for the look"):

* decode sRGB to linear; luminance ``Y = 0.2126 R + 0.7152 G + 0.0722 B``; premultiply by alpha;
* threshold: 10% of the 99.5th percentile of ``Y`` over all pixels with ``Y > 0`` in the whole
  sequence; a frame's silhouette is its pixels above the threshold;
* ``height_px``: per frame, lowest minus highest silhouette row plus one (0 for an empty
  frame); its mean over frames is ``H``; the base is the median over frames of the lowest
  silhouette row;
* width of a row: its silhouette pixels, averaged over frames;
* ``taper``: the width of the row ``0.8 H`` above the base over the largest width among the
  rows from the base up to ``0.8 H``; ``tip_width``: the width at ``0.95 H`` over the largest
  width from the base up to ``0.95 H`` (the widest row is low in a flame, so the two
  denominators agree there; decision: each ratio uses the rows below its own row);
* ``flicker_cv``: standard deviation (population) over mean of ``height_px``;
* ``intermittent_band``: (the highest row lit in at least 10% of frames) minus (the highest
  row lit in at least 90% of frames), in rows, over ``H``;
* ``overlap``: the mean over consecutive frame pairs of intersection over union;
* ``pieces``: 4-connected parts of a silhouette with at least 20 pixels, averaged over frames;
* ``low_high``: mean premultiplied ``Y`` in the rows from the base up to ``H/3`` over the same
  from ``2H/3`` to ``H``;
* ``flicker_hz``: ``height_px`` against the frames' times: least-squares line removed, Hann
  window, the strongest bin of the real FFT's power among frequencies of at least
  ``2 / (last time - first time)``; None with fewer than 16 frames;
* ``f_law_hz``: ``1.5 / sqrt(D)``, ``D`` twice the emitter radius in metres (Cetegen & Ahmed
  1993), None when the manifest does not give the radius.

The particle silhouette (``flame look --particles``): the live particles hotter than the
temperature the renderer makes visible, projected with the render's camera and drawn as
discs of the support radius; each pixel counts the discs over it, and that image is
thresholded the same way (10% of the sequence's 99.5th percentile; decision: the count plays
the part of the luminance, so a lone particle beside a dense flame counts as little as its
glow does).

Nothing here imports the solver or the renderers: the meter also measures folders that
other tools made, from ``manifest.json``'s ``frames[].file`` and ``frames[].time``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..config.params import BadInput

THRESHOLD_FRACTION = 0.10
THRESHOLD_PERCENTILE = 99.5
MIN_PIECE_PIXELS = 20
MIN_FFT_FRAMES = 16
STROUHAL_LAW = 1.5  # f = 1.5 / sqrt(D) Hz, D in m (Cetegen & Ahmed 1993)
#: the file the renderer writes beside the frames for ``flame look --particles``
PARTICLES_FILE = "particles.npz"

KEYS = ("frames", "height_px", "taper", "tip_width", "flicker_cv", "intermittent_band", "overlap",
        "pieces", "low_high", "flicker_hz", "f_law_hz")


# --------------------------------------------------------------------------- pixels
_C8 = np.arange(256, dtype=np.float64) / 255.0
#: sRGB decoding of every 8-bit value, by the formula below (a table: one look-up a channel)
_SRGB8_LINEAR = np.where(_C8 <= 0.04045, _C8 / 12.92, ((_C8 + 0.055) / 1.055) ** 2.4)


def srgb8_to_linear(c8: np.ndarray) -> np.ndarray:
    return _SRGB8_LINEAR[np.asarray(c8, dtype=np.uint8)]


def luminance(rgba8: np.ndarray) -> np.ndarray:
    """Premultiplied linear luminance of an 8-bit sRGB, straight-alpha RGBA frame."""
    lin = srgb8_to_linear(rgba8[..., :3])
    y = lin @ np.array([0.2126, 0.7152, 0.0722])
    return y * (np.asarray(rgba8[..., 3], dtype=np.float64) / 255.0)


def threshold(frames_y: Sequence[np.ndarray]) -> float:
    lit = np.concatenate([y[y > 0] for y in frames_y]) if frames_y else np.zeros(0)
    if lit.size == 0:
        return math.inf
    return THRESHOLD_FRACTION * float(np.percentile(lit, THRESHOLD_PERCENTILE))


def metrics_from_luminance(frames_y: Sequence[np.ndarray], times: Sequence[float],
                           emitter_radius: float | None = None) -> dict[str, Any]:
    """The look metrics of a sequence of premultiplied-luminance images."""
    if not len(frames_y):
        raise BadInput("the look meter needs at least one frame")
    thr = threshold(frames_y)
    masks = [y > thr for y in frames_y]
    return metrics_from_masks(masks, times, emitter_radius, weights=frames_y)


def metrics_from_masks(masks: Sequence[np.ndarray], times: Sequence[float],
                       emitter_radius: float | None = None,
                       weights: Sequence[np.ndarray] | None = None) -> dict[str, Any]:
    """The look metrics of a sequence of silhouettes (boolean images, row 0 at the top).
    ``weights`` (premultiplied luminance per pixel) give ``low_high``; without them the
    silhouette itself is the weight."""
    from scipy import ndimage

    masks = [np.asarray(m, dtype=bool) for m in masks]
    n = len(masks)
    if n == 0:
        raise BadInput("the look meter needs at least one frame")
    shape = masks[0].shape
    if any(m.shape != shape for m in masks):
        raise BadInput("the look meter needs frames of one size")
    rows = shape[0]
    lowest = np.full(n, -1)
    highest = np.full(n, -1)
    heights = np.zeros(n)
    for i, m in enumerate(masks):
        lit = np.flatnonzero(m.any(axis=1))
        if lit.size:
            highest[i], lowest[i] = lit[0], lit[-1]
            heights[i] = lit[-1] - lit[0] + 1
    out: dict[str, Any] = {"frames": n, "height_px": float(heights.mean())}
    f_law = None
    if emitter_radius is not None and emitter_radius > 0:
        f_law = STROUHAL_LAW / math.sqrt(2.0 * float(emitter_radius))
    out["f_law_hz"] = f_law
    H = float(heights.mean())
    nonempty = lowest >= 0
    if H <= 0 or not nonempty.any():
        out.update(taper=None, tip_width=None, flicker_cv=None, intermittent_band=None, overlap=None,
                   pieces=0.0, low_high=None, flicker_hz=None)
        return out
    base = int(round(float(np.median(lowest[nonempty]))))
    stack = np.stack(masks)
    width = stack.sum(axis=2).mean(axis=0)  # per row, averaged over frames

    def row_at(fraction: float) -> int:
        return base - int(round(fraction * H))

    def width_ratio(fraction: float) -> float | None:
        r = row_at(fraction)
        if r < 0 or r > base:
            return None
        widest = float(width[r:base + 1].max())
        return float(width[r]) / widest if widest > 0 else None

    out["taper"] = width_ratio(0.8)
    out["tip_width"] = width_ratio(0.95)
    out["flicker_cv"] = float(heights.std() / heights.mean())
    lit_fraction = stack.any(axis=2).mean(axis=0)  # per row: fraction of frames it is lit in
    r10 = np.flatnonzero(lit_fraction >= 0.10)
    r90 = np.flatnonzero(lit_fraction >= 0.90)
    out["intermittent_band"] = (float(r90[0] - r10[0]) / H) if (r10.size and r90.size) else None
    if n > 1:
        ious = []
        for a, b in zip(masks, masks[1:]):
            union = np.count_nonzero(a | b)
            ious.append(np.count_nonzero(a & b) / union if union else 1.0)
        out["overlap"] = float(np.mean(ious))
    else:
        out["overlap"] = None
    pieces = []
    for m in masks:
        labels, count = ndimage.label(m)  # the default structure is 4-connected in 2D
        sizes = np.bincount(labels.ravel())[1:] if count else np.zeros(0)
        pieces.append(int(np.count_nonzero(sizes >= MIN_PIECE_PIXELS)))
    out["pieces"] = float(np.mean(pieces))
    w = np.stack([np.asarray(x, dtype=np.float64) for x in weights]) if weights is not None \
        else stack.astype(np.float64)
    per_row = w.mean(axis=(0, 2))

    top = base - int(round(H)) + 1  # the top of a flame H rows tall standing on the base

    def band_mean(f0: float, f1: float) -> float:
        r_hi, r_lo = row_at(f1), row_at(f0)  # r_hi is the upper (smaller) row index
        r_hi, r_lo = max(r_hi, top, 0), min(r_lo, rows - 1)
        return float(per_row[r_hi:r_lo + 1].mean()) if r_lo >= r_hi else 0.0

    low, high = band_mean(0.0, 1.0 / 3.0), band_mean(2.0 / 3.0, 1.0)
    out["low_high"] = low / high if high > 0 else (math.inf if low > 0 else None)
    out["flicker_hz"] = dominant_frequency(heights, times)
    return out


def dominant_frequency(signal: Sequence[float], times: Sequence[float]) -> float | None:
    """The strongest frequency of ``signal(times)``: linear trend removed, Hann window, real
    FFT power, among frequencies of at least ``2 / (last - first time)``."""
    y = np.asarray(signal, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    if len(y) < MIN_FFT_FRAMES or len(t) != len(y):
        return None
    span = float(t[-1] - t[0])
    if not span > 0:
        return None
    slope, intercept = np.polyfit(t, y, 1)
    y = y - (slope * t + intercept)
    if not np.abs(y).max() > 1e-9 * max(1.0, float(np.abs(intercept))):
        return None  # a steady signal (or a straight line) has no strongest frequency
    y = y * np.hanning(len(y))
    power = np.abs(np.fft.rfft(y)) ** 2
    freqs = np.fft.rfftfreq(len(y), d=span / (len(y) - 1))
    allowed = freqs >= 2.0 / span
    if not allowed.any() or not np.any(power[allowed] > 0):
        return None
    return float(freqs[allowed][np.argmax(power[allowed])])


# --------------------------------------------------------------------------- folders
def read_manifest(folder: str | Path) -> dict:
    path = Path(folder) / "manifest.json"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BadInput(f"{str(folder)!r} holds no manifest.json: `flame look` measures a folder "
                       f"written by `flame render` (or one with the same manifest)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInput(f"cannot read {str(path)!r}: {exc}") from None
    try:
        manifest = json.loads(text)
        frames = manifest["frames"]
        [(f["file"], float(f["time"])) for f in frames]
    except (ValueError, KeyError, TypeError) as exc:
        raise BadInput(f"{str(path)!r} is not a render manifest: it needs frames[].file and "
                       f"frames[].time ({type(exc).__name__}: {exc})") from None
    if not frames:
        raise BadInput(f"{str(path)!r} lists no frames")
    return manifest


def emitter_radius_of(manifest: Mapping[str, Any]) -> float | None:
    """The resolved emitter radius (m): the simulation report's params, or the scene's."""
    for path in (("simulation", "params", "emitter_radius"), ("params", "emitter_radius"),
                 ("scene", "params", "emitter_radius"), ("emitter_radius",)):
        node: Any = manifest
        for key in path:
            node = node.get(key) if isinstance(node, Mapping) else None
        if isinstance(node, (int, float)) and not isinstance(node, bool) and node > 0:
            return float(node)
    return None


def look_of_frames(frames_rgba8: Iterable[np.ndarray], times: Sequence[float],
                   emitter_radius: float | None = None) -> dict[str, Any]:
    return metrics_from_luminance([luminance(f) for f in frames_rgba8], times, emitter_radius)


def look_of_folder(folder: str | Path) -> dict[str, Any]:
    """The look metrics of a render folder's frames (``manifest.json`` says which, and when)."""
    from PIL import Image

    folder = Path(folder)
    manifest = read_manifest(folder)
    ys, times = [], []
    for f in manifest["frames"]:
        path = folder / f["file"]
        try:
            with Image.open(path) as im:
                ys.append(luminance(np.asarray(im.convert("RGBA"))))
        except FileNotFoundError:
            raise BadInput(f"frame {str(path)!r} listed in the manifest does not exist") from None
        except OSError as exc:
            raise BadInput(f"frame {str(path)!r} cannot be read as an image: {exc}") from None
        times.append(float(f["time"]))
    return metrics_from_luminance(ys, times, emitter_radius_of(manifest))
