"""Colour: the flame colour ramps, the transfer function and the sRGB conversion.

Transfer function (the one both renderers apply, per sample, after trilinear interpolation):

* the volume holds, per voxel, ``rho`` (splatted SPH density / rest density) and
  ``rho * t`` with ``t = (T - T_cool) / (T_hot - T_cool)`` clipped to [0, 1]; at a sample,
  ``t = (rho t) / rho``: the density-weighted mean temperature, interpolated consistently;
* colour ``c = ramp(t)`` (linear RGB) and an opacity multiplier ``a = ramp_alpha(t)``
  (1 for the built-in ramps) from a 256-entry lookup table, linearly interpolated;
* extinction ``sigma = opacity * rho * a`` per metre: ``opacity`` (``render.opacity``) is the
  extinction coefficient of gas at rest density, so a path of length ``L`` through gas at rest
  density has alpha ``1 - exp(-opacity L)``;
* emission-absorption (Cabral 1994, as in thesis section 2.6): a segment of length ``ds`` has
  ``alpha = 1 - exp(-sigma ds)`` and adds premultiplied ``(alpha c, alpha)``, composited with
  "over" in linear space.

The composite is converted once, by :func:`to_srgb8`, to 8-bit sRGB with straight alpha.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numba as nb
import numpy as np

from ..config.params import BadInput

LUT_SIZE = 256

#: Black-body colour temperatures the ``blackbody`` ramp spans: the flame's own 650-1000 K
#: are almost invisible deep red, so t in [0, 1] is mapped onto this visible range.
BLACKBODY_RANGE_K = (1000.0, 4500.0)
#: The blackbody ramp's colour is the black body's chromaticity (largest channel 1: the eye
#: adapts to the flame's own white, Nguyen, Fedkiw & Jensen 2002) and its opacity multiplier
#: the gas's radiance above the burnout temperature, ``(T^4 - T_min^4) / (T_hot^4 - T_min^4)``
#: (Stefan-Boltzmann, FIRE.md: the hot core dominates the picture); emission
#: and absorption in proportion (Kirchhoff), so thin gas glows in proportion to its radiance
#: and thick gas shows the black body's colour.  Decisions: cool gas is transparent, not a
#: dark smoke; and the glow fades to nothing at T_min, where the simulation removes a
#: particle, so that no particle blinks out while it shines (against the ambient, 300 K, a
#: particle at T_min still glowed at 17% of the hottest gas's radiance, and at exposure 2.5
#: the burnout of each one was a visible blink: docs/look.md, decision 11).
#: The gas temperatures (K) the ramp's t spans (the default T_min and T0).
GAS_RANGE_K = (650.0, 1000.0)

#: The thesis's ramp (section 2.6, fig. 2.22, whose exact colours are not in the text):
#: red when cooler, through orange and yellow-white, towards blue when hotter. sRGB stops.
THESIS_STOPS = (
    (0.00, 0.35, 0.02, 0.00),
    (0.25, 0.85, 0.12, 0.00),
    (0.50, 1.00, 0.50, 0.05),
    (0.70, 1.00, 0.85, 0.35),
    (0.85, 0.85, 0.90, 1.00),
    (1.00, 0.35, 0.55, 1.00),
)

BUILTIN_RAMPS = ("blackbody", "thesis")


# --------------------------------------------------------------------------- sRGB
def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1.0 / 2.4) - 0.055)


_SRGB8_LUT_BITS = 16
_srgb8_lut: np.ndarray | None = None


def _srgb8_table() -> np.ndarray:
    # 8-bit sRGB of every 16-bit linear level: adjacent levels differ by at most 0.05 of an
    # 8-bit step (the steepest part of the curve, near black), so the table is exact to rounding
    global _srgb8_lut
    if _srgb8_lut is None:
        levels = np.arange(2 ** _SRGB8_LUT_BITS) / (2 ** _SRGB8_LUT_BITS - 1)
        _srgb8_lut = np.rint(linear_to_srgb(levels) * 255.0).astype(np.uint8)
    return _srgb8_lut


@nb.njit(cache=True)
def _encode(p, table, scale, out):  # pragma: no cover - compiled
    h, w = p.shape[0], p.shape[1]
    for i in range(h):
        for j in range(w):
            # a flame is a light source: where its light exceeds its opacity (exposure > 1)
            # the alpha is raised to the brightest channel's light, so that the PNG over
            # black shows the light rendered, not the light clipped to the opacity
            a = min(max(p[i, j, 3], p[i, j, 0], p[i, j, 1], p[i, j, 2], 0.0), 1.0)
            a8 = int(a * 255.0 + 0.5)
            if a8 == 0:
                out[i, j, 0] = out[i, j, 1] = out[i, j, 2] = out[i, j, 3] = 0
                continue
            inv = 1.0 / a
            for c in range(3):
                v = min(max(p[i, j, c] * inv, 0.0), 1.0)
                out[i, j, c] = table[int(v * scale + 0.5)]
            out[i, j, 3] = a8


def to_srgb8(premultiplied: np.ndarray) -> np.ndarray:
    """Premultiplied linear RGBA (H, W, 4) -> 8-bit sRGB RGBA with straight alpha; the alpha
    is at least the brightest channel's light (a light source: over black the PNG shows the
    light rendered, up to white).

    Colour is un-premultiplied before encoding; pixels whose alpha rounds to 0 are
    (0, 0, 0, 0)."""
    p = np.ascontiguousarray(premultiplied, dtype=np.float32)
    out = np.empty(p.shape[:2] + (4,), dtype=np.uint8)
    _encode(p, _srgb8_table(), float(2 ** _SRGB8_LUT_BITS - 1), out)
    return out


# --------------------------------------------------------------------------- black body
def _lobe(lam, mu, s1, s2):
    s = np.where(lam < mu, s1, s2)
    return np.exp(-0.5 * ((lam - mu) / s) ** 2)


def _cie_xyz(lam: np.ndarray) -> np.ndarray:
    """CIE 1931 2-degree colour-matching functions, the multi-lobe fit of Wyman, Sloan and
    Shirley, "Simple analytic approximations to the CIE XYZ colour matching functions" (2013)."""
    x = 1.056 * _lobe(lam, 599.8, 37.9, 31.0) + 0.362 * _lobe(lam, 442.0, 16.0, 26.7) \
        - 0.065 * _lobe(lam, 501.1, 20.4, 26.2)
    y = 0.821 * _lobe(lam, 568.8, 46.9, 40.5) + 0.286 * _lobe(lam, 530.9, 16.3, 31.1)
    z = 1.217 * _lobe(lam, 437.0, 11.8, 36.0) + 0.681 * _lobe(lam, 459.0, 26.0, 13.8)
    return np.stack([x, y, z], axis=-1)


_XYZ_TO_LINEAR_SRGB = np.array([
    [3.2406, -1.5372, -0.4986],
    [-0.9689, 1.8758, 0.0415],
    [0.0557, -0.2040, 1.0570],
])


def blackbody_rgb(kelvin: np.ndarray) -> np.ndarray:
    """Linear sRGB chromaticity of a black body (Planck's law through the CIE 1931
    observer), out-of-gamut components clipped, normalised to a largest channel of 1."""
    kelvin = np.atleast_1d(np.asarray(kelvin, dtype=np.float64))
    lam = np.arange(380.0, 781.0, 1.0)  # nm
    lam_m = lam * 1e-9
    c2 = 6.62607015e-34 * 2.99792458e8 / 1.380649e-23  # hc / k, m K
    planck = 1.0 / (lam_m[None, :] ** 5 * np.expm1(c2 / (lam_m[None, :] * kelvin[:, None])))
    xyz = planck @ _cie_xyz(lam)
    rgb = np.clip(xyz @ _XYZ_TO_LINEAR_SRGB.T, 0.0, None)
    return rgb / rgb.max(axis=1, keepdims=True)


# --------------------------------------------------------------------------- ramps
@dataclass(frozen=True)
class Ramp:
    """A colour ramp as a lookup table: ``lut[i]`` is (linear r, g, b, opacity multiplier)
    at ``t = i / (LUT_SIZE - 1)``; ``t`` = 0 is the cool end, 1 the hot end."""

    name: str
    lut: np.ndarray = field(repr=False)
    source: dict = field(default_factory=dict)

    def _thin_luminance(self) -> np.ndarray:
        """Each LUT entry's light from thin gas: opacity multiplier times luminance."""
        return self.lut[:, 3] * (self.lut[:, :3] @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32))

    def visible_fraction(self, threshold: float = 0.1) -> float:
        """The lowest ``t`` at which thin gas glows with at least ``threshold`` of the
        brightest luminance along the ramp (opacity multiplier times luminance): the
        temperature the picture makes visible, for the look meter's particle silhouette."""
        y = self._thin_luminance()
        if not y.max() > 0:
            return 0.0
        return float(np.argmax(y >= threshold * y.max()) / (len(self.lut) - 1))

    def glow(self, t) -> np.ndarray:
        """Thin gas's light at ``t`` relative to the brightest along the ramp (the quantity
        :meth:`visible_fraction` thresholds), interpolated between LUT entries."""
        y = self._thin_luminance().astype(np.float64)
        if not y.max() > 0:
            return np.zeros(np.shape(t))
        return np.interp(np.clip(np.asarray(t, np.float64), 0.0, 1.0), np.linspace(0.0, 1.0, len(y)), y / y.max())

    def at(self, t) -> np.ndarray:
        """The ramp at ``t`` (linear RGBA), interpolated as both renderers do."""
        u = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0) * (len(self.lut) - 1)
        i0 = np.minimum(u.astype(int), len(self.lut) - 2)
        f = (u - i0)[..., None]
        return self.lut[i0] * (1 - f) + self.lut[i0 + 1] * f

    def srgb8(self, t) -> np.ndarray:
        return np.rint(linear_to_srgb(self.at(t)[..., :3]) * 255).astype(np.uint8)

    def describe(self) -> dict:
        return {"name": self.name, **self.source}


def blackbody_ramp() -> Ramp:
    t = np.linspace(0.0, 1.0, LUT_SIZE)
    k_lo, k_hi = BLACKBODY_RANGE_K
    kelvin = k_lo + t * (k_hi - k_lo)
    rgb = blackbody_rgb(kelvin)
    gas = GAS_RANGE_K[0] + t * (GAS_RANGE_K[1] - GAS_RANGE_K[0])
    radiance = (gas ** 4 - GAS_RANGE_K[0] ** 4) / (GAS_RANGE_K[1] ** 4 - GAS_RANGE_K[0] ** 4)
    lut = np.concatenate([rgb, radiance[:, None]], axis=1).astype(np.float32)
    return Ramp("blackbody", lut, {"kind": "builtin", "kelvin": list(BLACKBODY_RANGE_K),
                                   "opacity": "gas radiance above burnout (T^4 - T_min^4) / (T_hot^4 - T_min^4)",
                                   "gas_kelvin": list(GAS_RANGE_K)})


def ramp_from_stops(stops: Sequence[Sequence[float]], name: str = "stops") -> Ramp:
    """A ramp from colour stops ``[t, r, g, b]`` or ``[t, r, g, b, a]``: sRGB colour components
    and t in [0, 1], t strictly increasing; interpolated in linear space; ``a`` (default 1)
    multiplies the opacity.  Before the first stop and after the last, the end colour holds."""
    try:
        rows = [[float(v) for v in s] for s in stops]
    except (TypeError, ValueError):
        raise BadInput(f"ramp stops must be lists of numbers [t, r, g, b] (or [t, r, g, b, a]); "
                       f"got {stops!r}") from None
    if len(rows) < 2:
        raise BadInput(f"a colour ramp needs at least 2 stops [t, r, g, b]; got {len(rows)}")
    for i, row in enumerate(rows):
        if len(row) not in (4, 5):
            raise BadInput(f"ramp stop {i} = {row} must have 4 numbers [t, r, g, b] or 5 [t, r, g, b, a]")
        if not all(np.isfinite(row)) or min(row) < 0.0 or max(row) > 1.0:
            raise BadInput(f"ramp stop {i} = {row}: t and colour components must be in [0, 1] "
                           f"(sRGB, not 0-255)")
    ts = [r[0] for r in rows]
    if any(b <= a for a, b in zip(ts, ts[1:])):
        raise BadInput(f"ramp stops must have strictly increasing t; got t = {ts}")
    arr = np.array([r + [1.0] * (5 - len(r)) for r in rows])
    t = np.linspace(0.0, 1.0, LUT_SIZE)
    lin = srgb_to_linear(arr[:, 1:4])
    lut = np.empty((LUT_SIZE, 4))
    for c in range(3):
        lut[:, c] = np.interp(t, arr[:, 0], lin[:, c])
    lut[:, 3] = np.interp(t, arr[:, 0], arr[:, 4])
    return Ramp(name, lut.astype(np.float32), {"kind": "stops", "stops": [list(r) for r in rows]})


def thesis_ramp() -> Ramp:
    ramp = ramp_from_stops(THESIS_STOPS, name="thesis")
    return Ramp("thesis", ramp.lut, {"kind": "builtin", "stops": [list(s) for s in THESIS_STOPS]})


def ramp_from_png(path: str | Path) -> Ramp:
    """A ramp from a PNG strip: a horizontal strip (width >= height) reads cool at the left
    to hot at the right, a vertical one cool at the bottom to hot at the top; the strip is
    averaged across its short side; sRGB colour, alpha (if any) multiplies the opacity."""
    from PIL import Image

    path = Path(path)
    try:
        with Image.open(path) as im:
            rgba = np.asarray(im.convert("RGBA"), dtype=np.float64) / 255.0
    except FileNotFoundError:
        raise BadInput(f"ramp image {str(path)!r} does not exist") from None
    except OSError as exc:
        raise BadInput(f"ramp image {str(path)!r} cannot be read as an image: {exc}") from None
    h, w = rgba.shape[:2]
    line = rgba.mean(axis=0) if w >= h else rgba.mean(axis=1)[::-1]
    if len(line) < 2:
        raise BadInput(f"ramp image {str(path)!r} is {w}x{h}: a strip needs at least 2 pixels along it")
    # average in linear light, then resample to the table
    lin = srgb_to_linear(line[:, :3])
    x = (np.arange(len(line)) + 0.5) / len(line)
    t = np.linspace(0.0, 1.0, LUT_SIZE)
    lut = np.stack([np.interp(t, x, lin[:, c]) for c in range(3)] + [np.interp(t, x, line[:, 3])], axis=1)
    return Ramp(path.stem, lut.astype(np.float32), {"kind": "png", "path": str(path), "pixels": [w, h]})


def parse_ramp(value: Any, base_dir: str | Path | None = None) -> Ramp:
    """A ramp from what a user gives: a :class:`Ramp`, a built-in name (``blackbody``,
    ``thesis``), a path to a PNG strip, or a list of stops ``[[t, r, g, b], ...]``."""
    if isinstance(value, Ramp):
        return value
    if value is None or value == "":
        return blackbody_ramp()
    if isinstance(value, (list, tuple)):
        return ramp_from_stops(value)
    text = str(value)
    if text == "blackbody":
        return blackbody_ramp()
    if text == "thesis":
        return thesis_ramp()
    path = Path(text)
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    if path.suffix.lower() == ".png" or path.exists():
        return ramp_from_png(path)
    raise BadInput(f"unknown colour ramp {text!r}: expected one of {', '.join(BUILTIN_RAMPS)}, "
                   f"a .png strip, or a list of [t, r, g, b] stops")


@dataclass(frozen=True)
class Transfer:
    """Ramp, opacity scale and exposure: the whole transfer function (see the module
    docstring).  ``exposure`` multiplies the emitted light (the ramp's colour, not its
    opacity): a flame is a light source, and where its light is brighter than the picture's
    white a channel saturates, red and green first, so the hot core looks yellow-white
    and the cooler rim orange and red, as a photograph of a flame does (FIRE.md, colour)."""

    ramp: Ramp
    opacity: float  # extinction per metre at rest density, 1/m
    exposure: float = 1.0

    @property
    def lut(self) -> np.ndarray:
        if self.exposure == 1.0:
            return self.ramp.lut
        lut = self.ramp.lut.copy()
        lut[:, :3] *= np.float32(self.exposure)
        return lut

    def visible_fraction(self, threshold: float = 0.1) -> float:
        """The ramp's t where the exposed gas's light reaches ``threshold`` of its peak at
        exposure 1: more light, more of the cooler gas visible (:meth:`Ramp.visible_fraction`)."""
        return self.ramp.visible_fraction(threshold / max(self.exposure, 1e-12))

    def glow(self, t) -> np.ndarray:
        """Thin gas's light at ``t``, exposed, relative to the brightest along the ramp at
        exposure 1 (:meth:`visible_fraction` is where it reaches a threshold)."""
        return self.exposure * self.ramp.glow(t)

    def describe(self) -> dict:
        return {"ramp": self.ramp.describe(), "opacity_per_m": self.opacity, "exposure": self.exposure}
