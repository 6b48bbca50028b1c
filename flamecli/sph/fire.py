"""Stages beyond the thesis that make the flame look like fire (FIRE.md; issue "The flame
looks like fire").  Each is off, and costs nothing, when its parameter is zero; the
`thesis` preset switches every one off.

The thesis models the flame gas only: no ambient air.  What the air does to a real flame
is modelled here from the gas particles' own state:

* **the luminous core** (:func:`core_temperature`): the gas is born hottest at the centre of
  the emitter and cooler towards its rim; the rim's gas rises more slowly and burns out
  lower, so the flame's silhouette narrows to a tip at any particle resolution (decision:
  at the default resolution the flame is only 4-5 particles across, too few for the
  surface-based stages below to shape it);
* **exposure** ``e_i = clip(1 - rho_i / rho_ref,i, 0, 1)``: how much of a particle's
  support is empty (ambient air), from its SPH density (eq. 2.2) against the densest gas
  around it (see :func:`exposure`; decision: the flame's own densities, not rho0, because the
  thesis-literal PBF holds no particular density); 0 in the bulk, about 0.5 on a flat
  surface, near 1 for an isolated particle;
* **surface cooling**: heat loss to the air at the flame's surface,
  ``dT/dt = -k_s e'_i (T - T_amb)``, integrated exactly over a step
  (``T_amb + (T - T_amb) exp(-k_s e'_i dt)``: never below T_amb, stable for any dt), with the
  exposure above an onset ``e' = clip((e - onset) / (1 - onset), 0, 1)``.  At onset 0 the
  edges and the thinning top burn out first, so the flame narrows (and shortens); at 0.5, the
  default, a flat surface keeps its heat and the loose pockets and thin tongues of a
  turbulent flame burn out (the mapper switches it on from turbulence 0.5, decision 21);
* **entrainment**: the rising plume draws air in at ``alpha`` times its rise speed (Morton,
  Taylor & Turner 1956, alpha about 0.1): exposed gas is carried horizontally at
  ``alpha max(v_y, 0) e_i``, partly towards the flame's axis (:func:`axial_normals`), partly
  towards the bulk (the local inward normal ``sum_j (x_j - x_i) W_ij``,
  :func:`inward_normals`), in the shares of ``entrainment_axial``;
* **puffing**: the toroidal vortices that buoyancy rolls up at a flame's edge and that pinch
  it periodically.  They do not emerge here (no ambient air to roll up), so this stage ties
  them to the measured law (Cetegen & Ahmed 1993): rings of radius R are shed at the emitter
  at ``f = St sqrt(g / D)`` (St = 0.48, i.e. 1.5 / sqrt(D) Hz) with a random 15% jitter of
  each period, rise at ``sqrt(g D)`` and carry a circulation ``Gamma = puffing sqrt(g D) D``
  that decays over ``RING_LIFE_PERIODS`` periods.  Each induces the flow of a pair of
  Lamb-Oseen vortices in its meridian plane (at r = +-0.75 R): up inside the ring, down
  outside, in below it (the neck) and out above it (the bulge).  Each ring is irregular, as a
  real flame's are: tilted, moved off the axis and lobed (:class:`Puffing`);
* **curl noise** (Bridson, Hourihan & Nordenstam 2007): art-directed detail from the curl
  of a sum of random Fourier modes, ``u = sum_m (k_m x a_m) cos(k_m . (x - U t y) + w_m t +
  phi_m)``, divergence-free exactly (``k . (k x a) = 0``), scrolled upwards at the rise speed.

The three flows are kinematic: they displace the gas (``x += u dt``) without changing its
momentum, as an ambient flow carries it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from .jit import kernel
from .kernels import poly6_c, poly6_coef

#: The percentile of the flame's SPH densities that counts as "fully surrounded" ...
SURFACE_PERCENTILE = 90.0
#: ... and the fraction of it below which no gas counts as surrounding a particle.
ISOLATED_FLOOR = 0.5
#: Strouhal number of puffing, f sqrt(D / g) (Cetegen & Ahmed 1993: f = 1.5 / sqrt(D)).
PUFFING_STROUHAL = 0.48
#: A ring's circulation decays as exp(-age / (RING_LIFE_PERIODS / f)).
RING_LIFE_PERIODS = 1.5
#: Lamb-Oseen core radius of a ring, as a fraction of its radius.
RING_CORE = 0.5
#: A ring's radius, as a fraction of the emitter's (decision 18: at the full radius the rings
#: blew the top of a wide flame out into a mushroom's cap).
RING_RADIUS = 0.75
#: The largest tilt of a ring's plane (radians), ...
RING_TILT = math.radians(20.0)
#: ... the largest offset of its centre from the emitter's axis (a fraction of the emitter's
#: radius), ...
RING_OFFSET = 0.3
#: ... the relative amplitude of its circulation's azimuthal lobes, and their numbers.
RING_LOBES = 0.5
RING_MODES = (2, 3, 4)
#: Relative jitter of each puffing period (real puffing is periodic, not a metronome).
PERIOD_JITTER = 0.15
#: Fourier modes of the curl noise.
NOISE_MODES = 12


@kernel
def local_max_density(rho, n, offsets, indices, out):
    """The largest SPH density among each particle's fluid neighbours and itself."""
    for i in nb.prange(n):
        m = rho[i]
        for e in range(offsets[i], offsets[i + 1]):
            j = indices[e]
            if j < n and rho[j] > m:
                m = rho[j]
        out[i] = m


def exposure(rho: np.ndarray, offsets: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """``e_i = clip(1 - rho_i / rho_ref,i, 0, 1)``: the density deficit against the densest
    gas around the particle, ``rho_ref,i = max(max_j rho_j, ISOLATED_FLOOR x P)`` with ``P``
    the flame's ``SURFACE_PERCENTILE``-th density percentile (decision: a local reference
    makes the edge of every cross-section exposed, at any height, so that the flame narrows
    as it rises; the floor makes a particle with no gas around it exposed too)."""
    n = len(rho)
    if n == 0:
        return np.zeros(0)
    local = np.empty(n)
    local_max_density(rho, n, offsets, indices, local)
    ref = np.maximum(local, ISOLATED_FLOOR * float(np.percentile(rho, SURFACE_PERCENTILE)))
    return np.clip(1.0 - rho / np.where(ref > 0, ref, 1.0), 0.0, 1.0)


def core_temperature(r_over_R: np.ndarray, T0: float, T_min: float, c: float,
                     exponent: float = 2.0) -> np.ndarray:
    """The luminous core: emission at ``T0 - c (T0 - T_min) (r/R)^p`` (``c < 1``: every
    particle is born above the burnout temperature, the rim's closest to it).  A particle
    lives about (T - T_min) / cooling and rises in proportion, so the flame's top follows
    1 - c (r/R)^p: p = 2 a dome (the width at 80% of the height is 2 sqrt(0.2 / c) R), p = 1
    a cone (2 (0.2 / c) R)."""
    return T0 - c * (T0 - T_min) * np.asarray(r_over_R) ** exponent


def surface_cooling(T: np.ndarray, e: np.ndarray, rate: float, T_amb: float, dt: float,
                    onset: float = 0.0) -> None:
    """``dT/dt = -rate e' (T - T_amb)``, exactly over one step, in place, with the exposure
    above its ``onset`` ``e' = clip((e - onset) / (1 - onset), 0, 1)`` (``e`` itself at onset
    0): at onset 0.5 a flat surface (e about 0.5) keeps its heat and a loose pocket or a thin
    tongue loses it (decision 21 in docs/look.md)."""
    if onset > 0.0:
        e = np.clip((e - onset) / (1.0 - onset), 0.0, 1.0)
    T[:] = T_amb + (T - T_amb) * np.exp(-rate * e * dt)


def axial_normals(x: np.ndarray, reach: float) -> np.ndarray:
    """Horizontal directions towards the flame's axis (the emitter's, x = z = 0): unit length
    beyond ``reach`` of it, ``-(x, 0, z) / max(r, reach)``, so that near the axis the inflow is
    the converging flow ``u_r ~ -r`` and a step shorter than ``reach / speed`` never carries
    gas across the axis.

    Decision (docs/look.md, 16): MTT's entrained air flows in radially, towards the plume's
    axis; :func:`entrainment_directions` mixes this with the local surface normal."""
    out = np.zeros((len(x), 3))
    if len(x):
        r = np.hypot(x[:, 0], x[:, 2])
        scale = 1.0 / np.maximum(r, reach)
        out[:, 0] = -x[:, 0] * scale
        out[:, 2] = -x[:, 2] * scale
    return out


@kernel
def inward_normals(x, n, offsets, indices, h, out):
    """Unit horizontal direction towards the gas around each particle: the (x, z) part of
    ``sum_j (x_j - x_i) W(x_i - x_j, h)`` over fluid neighbours, normalised (0 where none)."""
    coef = poly6_coef(h)
    h2 = h * h
    for i in nb.prange(n):
        sx = 0.0
        sz = 0.0
        for e in range(offsets[i], offsets[i + 1]):
            j = indices[e]
            if j >= n:
                continue
            dx = x[j, 0] - x[i, 0]
            dy = x[j, 1] - x[i, 1]
            dz = x[j, 2] - x[i, 2]
            w = poly6_c(dx * dx + dy * dy + dz * dz, h2, coef)
            sx += dx * w
            sz += dz * w
        norm = math.sqrt(sx * sx + sz * sz)
        if norm > 0.0:
            out[i, 0] = sx / norm
            out[i, 1] = 0.0
            out[i, 2] = sz / norm
        else:
            out[i, 0] = 0.0
            out[i, 1] = 0.0
            out[i, 2] = 0.0


def entrainment_directions(local: np.ndarray, axial: np.ndarray, axial_share: float) -> np.ndarray:
    """The inflow's direction: ``w n_local + (1 - w) n_axis`` with ``w = 1 - axial_share``.

    Decision (docs/look.md, 16): towards the nearest gas alone (:func:`inward_normals`),
    the inflow thins the tip into a point but pulls its sparse gas into clumps that form and
    break (the calm default flickered 5.4%, 1.26 pieces, standard set-up, seed 3); towards
    the axis alone (:func:`axial_normals`, MTT's radial inflow) the flame is calm (3.2%, 1.03)
    but its tip blunt (tip width 0.152, candle taper 0.37).  Half of each (the default):
    4.0%, 1.07 pieces, taper 0.336, tip 0.114; candle 0.339 / 0.124, 3.4%."""
    if axial_share <= 0.0:
        return local
    if axial_share >= 1.0:
        return axial
    return (1.0 - axial_share) * local + axial_share * axial


def entrainment_velocity(v: np.ndarray, e: np.ndarray, normals: np.ndarray, alpha: float) -> np.ndarray:
    """``alpha max(v_y, 0) e_i`` along the inward normal: the inflow of entrained air."""
    return (alpha * np.maximum(v[:, 1], 0.0) * e)[:, None] * normals


# --------------------------------------------------------------------------- puffing
@dataclass(frozen=True)
class Ring:
    """One shed ring: its birth time and the irregularity drawn for it at birth."""

    birth: float
    axis: tuple[float, float]  # the horizontal axis (x, z) it is tilted about, a unit vector
    tilt: float  # radians
    offset: tuple[float, float]  # its centre's horizontal offset from the emitter's axis (x, z), m
    modes: int  # azimuthal lobes of its circulation
    phase: float  # their azimuth

    def frame(self) -> np.ndarray:
        """The rotation from the ring's frame (its axis along y) to the world's (Rodrigues)."""
        kx, kz = self.axis  # the cross-product matrix of (kx, 0, kz)
        k = np.array([[0.0, -kz, 0.0], [kz, 0.0, -kx], [0.0, kx, 0.0]])
        return np.eye(3) + math.sin(self.tilt) * k + (1.0 - math.cos(self.tilt)) * (k @ k)


class Puffing:
    """The shed vortex rings (see the module docstring); ``velocity(x, t)`` is their flow.

    Each ring is irregular, as a real flame's are (decision 18 in docs/look.md): its plane
    is tilted by up to ``tilt`` about a random horizontal axis, its centre moved by up to
    ``offset`` R towards the side it tilts to, and its circulation varies around it as
    ``Gamma (1 + lobes cos(m phi - psi))``, m drawn from :data:`RING_MODES` (the mean over the
    ring is Gamma).  Its radius is ``ring_radius`` R.  With tilt, offset and lobes 0 the
    rings are the axisymmetric ones of decision 6."""

    def __init__(self, strength: float, radius: float, gravity: float, base_height: float,
                 rng: np.random.Generator, strouhal: float = PUFFING_STROUHAL, *,
                 ring_radius: float = RING_RADIUS, tilt: float = RING_TILT, offset: float = RING_OFFSET,
                 lobes: float = RING_LOBES):
        D = 2.0 * radius
        self.radius = radius
        self.frequency = strouhal * math.sqrt(gravity / D)
        self.speed = math.sqrt(gravity * D)
        self.circulation = strength * self.speed * D
        self.base = base_height
        self.rng = rng
        self.ring_radius, self.tilt, self.offset, self.lobes = ring_radius * radius, tilt, offset * radius, lobes
        self.live: list[Ring] = []
        self._next = 0.0

    @property
    def births(self) -> list[float]:
        return [ring.birth for ring in self.live]

    def _shed(self, birth: float) -> Ring:
        g = self.rng
        axis = g.normal(size=2)
        axis /= np.linalg.norm(axis)
        reach = self.offset * math.sqrt(g.random())  # uniform over the disc of radius offset
        return Ring(birth, (float(axis[0]), float(axis[1])), self.tilt * g.random(),
                    (-reach * float(axis[1]), reach * float(axis[0])),
                    int(g.choice(RING_MODES)), float(g.uniform(0.0, 2.0 * math.pi)))

    def _update(self, t: float) -> None:
        period = 1.0 / self.frequency
        while self._next <= t:
            self.live.append(self._shed(self._next))
            self._next += period * (1.0 + PERIOD_JITTER * (2.0 * self.rng.random() - 1.0))
        life = RING_LIFE_PERIODS * period
        self.live = [ring for ring in self.live if t - ring.birth < 6.0 * life]

    def _state(self, t: float) -> list[tuple[float, float, Ring]]:
        self._update(t)
        life = RING_LIFE_PERIODS / self.frequency
        return [(self.base + self.speed * (t - ring.birth), self.circulation * math.exp(-(t - ring.birth) / life),
                 ring) for ring in self.live if t >= ring.birth]

    def rings(self, t: float) -> list[tuple[float, float]]:
        """(height, circulation) of every live ring at time ``t``."""
        return [(height, gamma) for height, gamma, _ in self._state(t)]

    def velocity(self, x: np.ndarray, t: float) -> np.ndarray:
        u = np.zeros_like(x)
        if len(x) == 0:
            return u
        a, core2 = self.ring_radius, (RING_CORE * self.ring_radius) ** 2
        for height, gamma, ring in self._state(t):
            frame = ring.frame()
            local = (x - np.array([ring.offset[0], height, ring.offset[1]])) @ frame  # world -> ring
            r = np.hypot(local[:, 0], local[:, 2])
            safe = np.where(r > 1e-12, r, 1.0)
            cos, sin = np.where(r > 1e-12, local[:, 0] / safe, 0.0), np.where(r > 1e-12, local[:, 2] / safe, 0.0)
            phi = np.arctan2(local[:, 2], local[:, 0])
            dy = local[:, 1]
            ur = np.zeros(len(x))
            uy = np.zeros(len(x))
            for centre, sign, side in ((a, 1.0, 0.0), (-a, -1.0, math.pi)):
                # each side of the meridian plane is the ring at its own azimuth
                g = gamma * (1.0 + self.lobes * np.cos(ring.modes * (phi + side) - ring.phase)) if self.lobes else gamma
                dr = r - centre
                d2 = dr * dr + dy * dy + 1e-12
                # a Lamb-Oseen vortex; the rotation (dy, -dr) is up inside the ring (r < a)
                s = sign * g / (2.0 * math.pi * d2) * (1.0 - np.exp(-d2 / core2))
                ur += s * dy
                uy += s * -dr
            u += np.stack([ur * cos, uy, ur * sin], axis=1) @ frame.T  # ring -> world
        return u


# --------------------------------------------------------------------------- curl noise
class CurlNoise:
    """``u(x, t) = sum_m (k_m x a_m) cos(k_m . (x - U t y) + w_m t + phi_m)``: divergence-free,
    RMS speed ``amplitude`` (each mode's ``|k x a|`` is ``amplitude sqrt(2 / M)``)."""

    def __init__(self, amplitude: float, wavelength: float, rise_speed: float, rng: np.random.Generator,
                 modes: int = NOISE_MODES):
        k_dir = rng.normal(size=(modes, 3))
        k_dir /= np.linalg.norm(k_dir, axis=1, keepdims=True)
        # wavelengths spread over an octave around the given one
        k_mag = 2.0 * math.pi / wavelength * 2.0 ** rng.uniform(-0.5, 0.5, modes)
        self.k = k_dir * k_mag[:, None]
        a = rng.normal(size=(modes, 3))
        a -= (a * k_dir).sum(axis=1, keepdims=True) * k_dir  # perpendicular to k: |k x a| = |k||a|
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        self.ka = np.cross(self.k, a)
        self.ka *= (amplitude * math.sqrt(2.0 / modes)) / np.linalg.norm(self.ka, axis=1, keepdims=True)
        self.omega = 2.0 * math.pi * rise_speed / wavelength * rng.uniform(0.5, 1.0, modes)
        self.phase = rng.uniform(0.0, 2.0 * math.pi, modes)
        self.rise_speed = rise_speed

    def velocity(self, x: np.ndarray, t: float) -> np.ndarray:
        shifted = x - np.array([0.0, self.rise_speed * t, 0.0])
        arg = shifted @ self.k.T + self.omega * t + self.phase  # (n, modes)
        return np.cos(arg) @ self.ka
