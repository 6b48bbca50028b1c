"""From particles to a voxel volume (thesis section 2.6: "bin particles into a voxel grid").

Each voxel centre ``x_v`` gets the SPH density estimate of the flame gas (eq. 2.2 with the
Poly6 kernel of eq. 2.14), normalised by the rest density, and the density-weighted
temperature::

    rho_v   = sum_i m W(x_v - x_i, h) / rho0
    rhot_v  = sum_i m W(x_v - x_i, h) t_i / rho0,   t_i = (T_i - T_cool) / (T_hot - T_cool) in [0, 1]

so ``rhot_v / rho_v`` is the density-weighted mean normalised temperature.  Both channels
are stored (not their ratio) so that trilinear interpolation of the ratio stays a
density-weighted mean between voxels too.

The grid is fitted once per sequence (:meth:`VolumeGrid.fit`, from the particles after the
pre-roll) and never refitted per frame: a flame that later leaves it is clipped, and the
caller is told how many particles fell outside.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np

from ..config.params import BadInput

#: How far beyond the outermost particles (in support radii) the default camera frames.
VISIBLE_REACH = 0.5
#: Voxels per side of an empty-space-skipping block (see :func:`block_occupancy`).
BLOCK_SHIFT = 2
BLOCK = 1 << BLOCK_SHIFT
#: The most samples a particle's motion blur is drawn with (:func:`motion_samples`).
MAX_MOTION_SAMPLES = 8


@dataclass(frozen=True)
class VolumeGrid:
    """A fixed voxel grid: ``shape = (nx, ny, nz)`` voxels of edge ``voxel`` metres, the
    first voxel's min corner at ``origin``.  ``content_lo/hi`` is the box the visible flame
    filled when the grid was fitted (what the default camera frames)."""

    origin: tuple[float, float, float]
    voxel: float
    shape: tuple[int, int, int]
    content_lo: tuple[float, float, float]
    content_hi: tuple[float, float, float]

    @property
    def lo(self) -> np.ndarray:
        return np.asarray(self.origin, dtype=float)

    @property
    def hi(self) -> np.ndarray:
        return self.lo + self.voxel * np.asarray(self.shape, dtype=float)

    @classmethod
    def fit(cls, positions: np.ndarray, support_radius: float, voxel: float,
            margin: float = 0.1, max_voxels: int = 16_000_000, reach: float = VISIBLE_REACH) -> "VolumeGrid":
        """Cover the particles' box grown by the support radius (where the splat is non-zero)
        and by ``margin`` times its size on every side; the content box (what the default
        camera frames) is the particles' box grown by ``reach`` support radii."""
        x = np.asarray(positions, dtype=float)
        if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
            raise BadInput("cannot fit a render grid: there are no particles (run a longer pre-roll)")
        if not (voxel > 0 and math.isfinite(voxel)):
            raise BadInput(f"render voxel size = {voxel!r} must be a positive number of metres")
        support_lo = x.min(axis=0) - support_radius  # where the splat is non-zero
        support_hi = x.max(axis=0) + support_radius
        pad = margin * (support_hi - support_lo)
        lo, hi = support_lo - pad, support_hi + pad
        # what the camera frames: the gas fades out well inside the support (the Poly6
        # kernel is down to 42% of its peak at h/2 and 2% at 0.85 h)
        content_lo = x.min(axis=0) - reach * support_radius
        content_hi = x.max(axis=0) + reach * support_radius
        shape = np.maximum(np.ceil((hi - lo) / voxel).astype(int), 2)
        n = int(np.prod(shape))
        if n > max_voxels:
            raise BadInput(
                f"render grid of {shape[0]}x{shape[1]}x{shape[2]} = {n:,} voxels at voxel size "
                f"{voxel:g} m exceeds the limit of {max_voxels:,}: raise render.voxel_size")
        centre = (lo + hi) / 2
        origin = centre - shape * voxel / 2  # centre the whole voxels on the padded box
        return cls(tuple(map(float, origin)), float(voxel), tuple(map(int, shape)),
                   tuple(map(float, content_lo)), tuple(map(float, content_hi)))

    def as_dict(self) -> dict:
        return {"origin_m": list(self.origin), "voxel_m": self.voxel, "shape_xyz": list(self.shape),
                "content_lo_m": list(self.content_lo), "content_hi_m": list(self.content_hi)}


@dataclass
class Volume:
    """A frame's voxel data: ``data[z, y, x] = (rho, rho t)`` float32, C-ordered so x is
    fastest (the layout ``glTexImage3D`` reads).  ``occupied_lo/hi`` bound the region where
    the trilinear field is non-zero (empty space outside it is skipped by both renderers).
    Renderers may cache derived data on the volume: do not modify ``data`` afterwards."""

    grid: VolumeGrid
    data: np.ndarray
    occupied_lo: np.ndarray = field(init=False)
    occupied_hi: np.ndarray = field(init=False)
    clipped: int = 0  # particles outside the grid (their gas is cut off)

    def __post_init__(self) -> None:
        nx, ny, nz = self.grid.shape
        if self.data.shape != (nz, ny, nx, 2):
            raise ValueError(f"volume data shape {self.data.shape} does not match grid {(nz, ny, nx, 2)}")
        self.data = np.ascontiguousarray(self.data, dtype=np.float32)
        filled = self.data[..., 0] > 0
        if not filled.any():
            self.occupied_lo = self.occupied_hi = self.grid.lo.copy()
            return
        lo_idx, hi_idx = [], []
        for axis in (2, 1, 0):  # x, y, z
            other = tuple(a for a in (0, 1, 2) if a != axis)
            idx = np.flatnonzero(filled.any(axis=other))
            lo_idx.append(idx[0])
            hi_idx.append(idx[-1])
        v = self.grid.voxel
        # the trilinear field is non-zero up to the centres of the next voxels out
        lo = self.grid.lo + (np.array(lo_idx) - 0.5) * v
        hi = self.grid.lo + (np.array(hi_idx) + 1.5) * v
        self.occupied_lo = np.maximum(lo, self.grid.lo)
        self.occupied_hi = np.minimum(hi, self.grid.hi)

    @property
    def empty(self) -> bool:
        return bool(np.all(self.occupied_hi <= self.occupied_lo))


def corner_occupancy(filled: np.ndarray) -> np.ndarray:
    """``corners[z, y, x]`` is 1 where a sample whose lower interpolation corner is voxel
    ``(x, y, z)`` can touch a filled voxel: that voxel or the next one along any axes (its
    2 x 2 x 2 interpolation corners), as uint8."""
    return _corners(np.ascontiguousarray(filled, dtype=np.bool_).view(np.uint8))


def block_occupancy(filled: np.ndarray, block: int = BLOCK) -> np.ndarray:
    """``blocks[bz, by, bx]`` is 1 where a sample whose lower interpolation corner lies in the
    block can touch a filled voxel: the block's voxels and the next one along each axis."""
    return occupancy_maps(filled, block)[0]


def occupancy_maps(filled: np.ndarray, block: int = BLOCK) -> tuple[np.ndarray, np.ndarray]:
    """:func:`block_occupancy` and :func:`corner_occupancy` of ``filled``, the corner map built
    once for both."""
    corners = corner_occupancy(filled)
    return _blocks(corners, int(block)), corners


# Speed (docs/speed.md): the two maps in compiled passes along x, y and z over contiguous rows,
# not NumPy's shifted copies and its reduction over a six-axis reshape.
@nb.njit(cache=True, nogil=True)
def _corners(m):  # pragma: no cover - compiled
    nz, ny, nx = m.shape
    out = np.empty((nz, ny, nx), dtype=np.uint8)
    if out.size == 0:
        return out
    for z in range(nz):  # along x: the voxel or the next one
        for y in range(ny):
            for x in range(nx - 1):
                out[z, y, x] = m[z, y, x] | m[z, y, x + 1]
            out[z, y, nx - 1] = m[z, y, nx - 1]
    for z in range(nz):  # along y
        for y in range(ny - 1):
            for x in range(nx):
                out[z, y, x] |= out[z, y + 1, x]
    for z in range(nz - 1):  # along z
        for y in range(ny):
            for x in range(nx):
                out[z, y, x] |= out[z + 1, y, x]
    return out


@nb.njit(cache=True, nogil=True)
def _blocks(corners, block):  # pragma: no cover - compiled
    nz, ny, nx = corners.shape
    bz, by, bx = -(-nz // block), -(-ny // block), -(-nx // block)
    out = np.zeros((bz, by, bx), dtype=np.uint8)
    for z in range(nz):
        for y in range(ny):
            row = out[z // block, y // block]
            for b in range(bx):
                v = np.uint8(0)
                for x in range(b * block, min(b * block + block, nx)):
                    v |= corners[z, y, x]
                row[b] |= v
    return out


@nb.njit(fastmath=True, error_model="numpy", cache=True, nogil=True)
def _splat(x, t, origin, voxel, nx, ny, nz, radii, weights, rho, rhot):  # pragma: no cover - compiled
    # One z-plane of voxels at a time, particles in order.  Single-threaded on purpose (and
    # without the GIL, so that flame render's helper thread runs beside it): it
    # takes about 2 ms for the default flame, and a parallel region this short cost 4-8 ms
    # whenever the other core was busy (the simulation, or any other process).  The
    # innermost loop is branch-free (the kernel is clamped at zero outside the support)
    # so that it vectorises.  ``radii[p]`` is particle p's kernel radius (see
    # :func:`adaptive_radii`); the kernel stays normalised, so a wider splat spreads the same gas.
    # ``weights[p]`` is its m / rho0 (a motion sample's share of it, :func:`motion_samples`).
    n = x.shape[0]
    poly6 = np.empty(n)  # each particle's normalisation, once (not once a z-plane)
    for p in range(n):
        poly6[p] = weights[p] * 315.0 / (64.0 * math.pi * radii[p] ** 9)  # eq. 2.14, times m / rho0
    for k in range(nz):
        zc = origin[2] + (k + 0.5) * voxel
        for p in range(n):
            h = radii[p]
            h2 = h * h
            dz = zc - x[p, 2]
            if dz * dz >= h2:
                continue
            i0 = max(int(math.floor((x[p, 0] - h - origin[0]) / voxel - 0.5)), 0)
            i1 = min(int(math.ceil((x[p, 0] + h - origin[0]) / voxel - 0.5)), nx - 1)
            j0 = max(int(math.floor((x[p, 1] - h - origin[1]) / voxel - 0.5)), 0)
            j1 = min(int(math.ceil((x[p, 1] + h - origin[1]) / voxel - 0.5)), ny - 1)
            xp = x[p, 0] - origin[0] - 0.5 * voxel
            tp = t[p]
            c = poly6[p]
            for j in range(j0, j1 + 1):
                dy = origin[1] + (j + 0.5) * voxel - x[p, 1]
                rest = h2 - dy * dy - dz * dz
                if rest <= 0.0:
                    continue
                for i in range(i0, i1 + 1):
                    dx = i * voxel - xp
                    d = max(rest - dx * dx, 0.0)
                    w = c * d * d * d
                    rho[k, j, i] += w
                    rhot[k, j, i] += w * tp


def adaptive_radii(positions: np.ndarray, radius: float, neighbours: int = 0,
                   max_scale: float = 1.0) -> np.ndarray:
    """Each particle's reconstruction-kernel radius: ``radius``, widened where fewer than
    ``neighbours`` particles (itself included) lie within it to the distance of its
    ``neighbours``-th nearest particle, at most ``max_scale`` times ``radius``.

    Decision (docs/look.md): the buoyant gas accelerates as it rises, so the column stretches
    and the upper flame holds half the particles per support radius of its base; drawn with one
    kernel radius it is a spray of separate dots.  Adaptive smoothing lengths (SPH's constant
    neighbour number, as in SPH visualisation) keep the field continuous there, and the kernel
    stays normalised, so a widened splat spreads the same gas thinner: the light in an
    optically thin region is conserved, only smoothed.  The dense base, with more neighbours
    than ``neighbours``, keeps ``radius``.  ``neighbours`` 0 (or 1): every radius ``radius``."""
    x = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    radii = np.full(len(x), float(radius))
    if neighbours <= 1 or max_scale <= 1.0 or len(x) < 2:
        return radii
    from scipy.spatial import cKDTree

    k = min(int(neighbours), len(x))
    # Speed (docs/speed.md): most particles (95% of the default flame's) have their k-th
    # nearest within ``radius``, where the clip gives ``radius`` whatever the distance; a
    # compiled cell search finds those by counting, and the tree is asked only for the rest.
    # The count only undercounts (strictly inside a radius shrunk by 1e-12), so a particle
    # it calls crowded has its k-th nearest within ``radius`` by any rounding: bit-identical.
    sparse = np.ones(len(x), dtype=bool)
    if radius > 0 and np.isfinite(x).all():
        sparse = ~_crowded(x, float(radius), k)
    if sparse.any():
        d, _ = cKDTree(x).query(x[sparse], k=[k])  # the k-th nearest, the particle itself the first
        radii[sparse] = np.clip(d[:, 0], radius, radius * max_scale)
    return radii


def _crowded(x: np.ndarray, radius: float, k: int) -> np.ndarray:
    """``crowded[p]``: at least k points (p itself included) strictly within
    ``radius * (1 - 1e-12)`` of p, counted over the 3 x 3 x 3 cells around p's in the grid
    neighbour search's cells (:mod:`flamecli.sph.cells`, cells a little wider than the
    radius, so they hold every such point).  Where that grid would be too large (far-flung
    points) no particle counts as crowded and every one takes the exact path."""
    from ..sph import cells

    lo, cell, dims, n_cells = cells.geometry(x, radius)
    if n_cells > cells.dense_table_limit(len(x)):
        return np.zeros(len(x), dtype=bool)
    ids = cells.cell_ids(x, lo, cell, dims)
    order, start = cells.counting_sort(ids, n_cells)
    return _count_crowded(x, radius * radius * (1.0 - 1e-12), k, ids, order, start, dims)


@nb.njit(cache=True, nogil=True)
def _count_crowded(x, r2, k, ids, order, start, dims):  # pragma: no cover - compiled
    # squared distance ``(dx^2 + dy^2) + dz^2``; a point missed by rounding only leaves p to
    # the exact path
    n = x.shape[0]
    crowded = np.zeros(n, dtype=np.bool_)
    nx, ny, nz = dims[0], dims[1], dims[2]
    for p in range(n):
        c = ids[p]
        cx, cy, cz = c % nx, (c // nx) % ny, c // (nx * ny)
        count = 0
        for z in range(max(cz - 1, 0), min(cz + 2, nz)):
            for y in range(max(cy - 1, 0), min(cy + 2, ny)):
                row = (z * ny + y) * nx
                for e in range(start[row + max(cx - 1, 0)], start[row + min(cx + 1, nx - 1) + 1]):
                    q = order[e]
                    dx = x[q, 0] - x[p, 0]
                    dy = x[q, 1] - x[p, 1]
                    dz = x[q, 2] - x[p, 2]
                    if (dx * dx + dy * dy) + dz * dz < r2:
                        count += 1
                if count >= k:
                    break
            if count >= k:
                break
        crowded[p] = count >= k
    return crowded


def motion_samples(positions: np.ndarray, velocities: np.ndarray, radii: np.ndarray, shutter_time: float,
                   max_samples: int = MAX_MOTION_SAMPLES) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Motion blur: each particle as ``K`` samples spread evenly along the path it travels while
    the shutter is open, ``x + v (s - 1/2) shutter_time`` for ``s`` the samples' midpoints in
    [0, 1] (the shutter centred on the frame's time), each carrying ``1/K`` of its gas.
    ``K = ceil(|v| shutter_time / (r / 2))`` (at least 1, at most ``max_samples``): the fewest
    samples no two of which are farther apart than half the particle's kernel radius ``r``, so
    the path is drawn as one smooth streak (a path under ``r / 2`` stays one splat).  Returns
    the samples' positions, the index of the particle each belongs to (to take its temperature
    and radius) and its weight ``1/K``.

    Decision (docs/look.md): a camera's shutter is open for part of each frame (180 degrees,
    half the frame interval, is the cinema's default, and what `render.shutter` 0.5 means), and
    in that time the gas of a flame's upper half rises farther than the spacing of its stretched
    particles: drawn as instants they are a column of dots; blurred as the camera sees them,
    streaks that merge into tongues.  The light is conserved (the weights sum to 1 a particle)."""
    x = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(velocities, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    if shutter_time <= 0.0 or len(x) == 0:
        return x, np.arange(len(x)), np.ones(len(x))
    path = v * shutter_time
    k = np.clip(np.ceil(np.linalg.norm(path, axis=1) / (0.5 * r)), 1, max(int(max_samples), 1)).astype(np.int64)
    owner = np.repeat(np.arange(len(x)), k)
    first = np.concatenate([[0], np.cumsum(k)[:-1]])
    s = (np.arange(len(owner)) - first[owner] + 0.5) / k[owner] - 0.5  # midpoints of K equal parts, centred
    return x[owner] + s[:, None] * path[owner], owner, 1.0 / k[owner]


def splat_particles(grid: VolumeGrid, positions: np.ndarray, temperatures: np.ndarray, *,
                    support_radius: float, particle_mass: float, rest_density: float,
                    t_cool: float, t_hot: float, radii: np.ndarray | None = None,
                    weights: np.ndarray | None = None) -> Volume:
    """Splat particles into ``grid`` (see the module docstring for the formulas); ``radii``
    (one a particle, from :func:`adaptive_radii`) override ``support_radius``; ``weights``
    (one a particle, default 1) scale each one's gas (a motion sample's share,
    :func:`motion_samples`)."""
    x = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(temperatures, dtype=np.float64).reshape(-1)
    if len(T) != len(x):
        raise ValueError(f"{len(x)} positions but {len(T)} temperatures")
    if not t_hot > t_cool:
        raise BadInput(f"render temperature range [{t_cool:g}, {t_hot:g}] K is empty: the hot end "
                       f"must be above the cool end")
    t = np.clip((T - t_cool) / (t_hot - t_cool), 0.0, 1.0)
    nx, ny, nz = grid.shape
    out = np.zeros((nz, ny, nx, 2), dtype=np.float32)  # the Volume's layout, filled in place
    if radii is None:
        radii = np.full(len(x), float(support_radius))
    radii = np.ascontiguousarray(radii, dtype=np.float64).reshape(-1)
    if len(radii) != len(x):
        raise ValueError(f"{len(x)} positions but {len(radii)} kernel radii")
    share = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if len(share) != len(x):
        raise ValueError(f"{len(x)} positions but {len(share)} weights")
    if len(x):
        # the two channels as views: as np.stack of two arrays, without the copy
        _splat(x, t, grid.lo, grid.voxel, nx, ny, nz, radii, share * float(particle_mass / rest_density),
               out[..., 0], out[..., 1])
    # clipped gas, in particles (a motion sample counts as its share; any part of one counts)
    outside = share[np.any((x < grid.lo) | (x > grid.hi), axis=1)].sum() if len(x) else 0.0
    return Volume(grid, out, clipped=int(math.ceil(outside - 1e-9)))


def volume_from_fields(density: np.ndarray, t: np.ndarray, origin, voxel: float) -> Volume:
    """A volume from fields sampled at voxel centres, indexed ``[z, y, x]``: ``density``
    (relative to rest density) and normalised temperature ``t`` in [0, 1]."""
    density = np.asarray(density, dtype=np.float64)
    nz, ny, nx = density.shape
    data = np.empty((nz, ny, nx, 2), dtype=np.float32)
    data[..., 0] = density
    data[..., 1] = density * np.clip(t, 0.0, 1.0)
    o = tuple(float(v) for v in origin)
    hi = tuple(float(a + voxel * n) for a, n in zip(o, (nx, ny, nz)))
    grid = VolumeGrid(o, float(voxel), (nx, ny, nz), o, hi)
    return Volume(grid, data)
