"""Flipbook motion vectors: per pixel, the screen-space motion of the gas to the next frame,
tiled exactly like ``flipbook.png`` into ``flipbook_motion.png`` (``--motion-vectors``).

Game engines blend two flipbook frames by moving each one's pixels along these vectors
(EmberGen exports the same kind of sheet), so a 16-frame sheet plays smoothly at 60 fps.

How a frame's vectors are made, with the renderer itself so that they weigh the gas exactly
as the picture does:

1. the particles' velocities are splatted into the render grid with the picture's own
   kernel (:func:`~flamecli.render.volume.splat_particles`, one component at a time), giving
   each voxel the density-weighted mean velocity ``v``;
2. each voxel's motion to the next frame is the screen-space difference, in pixels, between
   the projections of its centre ``p`` and of ``p + v dt`` (``dt``: simulated seconds between
   frames; the exact perspective projection of the camera, not a linearisation);
3. a motion component ``m`` is mapped onto ``u`` in [0, 1] (its range over the gas) and
   rendered as if it were the temperature, through a ramp whose colour is ``u`` itself, with
   the picture's density and opacity.  The renderer then returns
   ``R = sum_i w_i u_i`` and ``A = sum_i w_i`` with ``w_i`` the compositing weight of every
   sample along the ray, so ``R / A`` is the opacity-weighted mean ``u`` and so the
   opacity-weighted mean motion of what the pixel shows.

The encoding (written to the sidecar, ``flipbook.json``'s ``motion_vectors``): 8-bit RGBA,
linear (not sRGB); ``R = 128 + 127 dx / scale_px`` and ``G = 128 + 127 dy / scale_px``,
rounded and clipped to [1, 255], with ``dx`` to the right and ``dy`` down the image (rows),
in pixels of one frame; 128 is no motion (and every pixel without gas); ``B = 0``,
``A = 255``.  Decoding: ``d = (value - 128) / 127 * scale_px`` pixels, or in a frame's UV
units ``d / frame_width`` and ``d / frame_height`` (``scale_uv``).
"""
from __future__ import annotations

import numpy as np

from ..config.params import BadInput
from . import Exporter

MOTION_IMAGE = "flipbook_motion.png"
#: a pixel whose alpha rounds to 0 in the 8-bit frame (transparent there) gets no motion
MIN_ALPHA = 0.5 / 255
ENCODING = ("8-bit RGBA, linear (not sRGB): R = 128 + 127 * dx / scale_px, G = 128 + 127 * dy / "
            "scale_px (rounded, clipped to [1, 255]); dx to the right, dy down the image, in pixels "
            "of one frame, the motion of the gas from this frame to the next; 128 is no motion; "
            "B = 0, A = 255. Decode: d = (value - 128) / 127 * scale_px pixels; in UV units of a "
            "frame divide by frame_width (x) and frame_height (y): scale_uv")


def project(view, points: np.ndarray) -> np.ndarray:
    """Continuous pixel coordinates ``(col, row)`` of world ``points`` (n, 3) seen by ``view``:
    the centre of pixel ``(row r, col c)`` is at ``(c, r)`` (the rays of
    :mod:`flamecli.render.camera`)."""
    rel = np.asarray(points, dtype=np.float64) - view.eye
    z = rel @ view.forward
    z = np.where(z > 1e-9, z, np.nan)
    ndc_x = (rel @ view.right) / (z * view.tan_x)
    ndc_y = (rel @ view.up) / (z * view.tan_y)
    col = (ndc_x + 1.0) * 0.5 * view.width - 0.5
    row = (1.0 - ndc_y) * 0.5 * view.height - 0.5
    return np.stack([col, row], axis=-1)


def voxel_velocity(grid, positions: np.ndarray, velocities: np.ndarray, splat_args: dict) -> np.ndarray:
    """Density-weighted mean velocity per voxel, ``[z, y, x, 3]`` (0 where there is no gas),
    splatted with the picture's own kernel, one component at a time."""
    from ..render.volume import splat_particles

    x = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(velocities, dtype=np.float64).reshape(-1, 3)
    nx, ny, nz = grid.shape
    out = np.zeros((nz, ny, nx, 3), dtype=np.float64)
    if len(x) == 0:
        return out
    args = {k: splat_args[k] for k in ("support_radius", "particle_mass", "rest_density")}
    for a in range(3):
        lo, hi = float(v[:, a].min()), float(v[:, a].max())
        if not hi > lo:  # a uniform component: any non-empty range gives it back exactly
            lo, hi = lo - 1.0, hi + 1.0
        vol = splat_particles(grid, x, v[:, a], t_cool=lo, t_hot=hi, **args)
        rho, rhot = vol.data[..., 0].astype(np.float64), vol.data[..., 1].astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            out[..., a] = np.where(rho > 0, lo + (rhot / np.where(rho > 0, rho, 1.0)) * (hi - lo), 0.0)
    return out


def voxel_motion(grid, view, velocity: np.ndarray, dt: float) -> np.ndarray:
    """Screen-space motion in pixels ``[z, y, x, 2]`` (dx right, dy down) of every voxel
    centre moving by ``velocity * dt``."""
    nx, ny, nz = grid.shape
    axes = [grid.origin[a] + (np.arange(n) + 0.5) * grid.voxel for a, n in enumerate((nx, ny, nz))]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    p = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    moved = p + velocity.reshape(-1, 3) * dt
    m = project(view, moved) - project(view, p)
    return np.nan_to_num(m, nan=0.0).reshape(nz, ny, nx, 2)


def _identity_transfer(transfer):
    """The picture's transfer function with the colour ramp replaced by ``colour = t``."""
    from ..render.colour import LUT_SIZE, Ramp, Transfer

    ramp = np.linspace(0.0, 1.0, LUT_SIZE, dtype=np.float32)
    lut = np.stack([ramp, ramp, ramp, np.ones(LUT_SIZE, np.float32)], axis=1)
    return Transfer(Ramp("motion-identity", lut), transfer.opacity)


def picture_weight(volume, transfer) -> np.ndarray:
    """The density the picture's extinction follows, ``[z, y, x]``: the volume's density,
    times the ramp's opacity multiplier at each voxel's ``t`` where the ramp has one."""
    rho = volume.data[..., 0].astype(np.float64)
    if not np.all(transfer.lut[:, 3] == 1.0):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(rho > 0, volume.data[..., 1] / np.where(rho > 0, rho, 1.0), 0.0)
        rho = rho * transfer.ramp.at(t)[..., 3]
    return rho


def render_weighted_mean(engine, volume, camera, transfer, size, field: np.ndarray, empty: float = 0.0,
                         weight: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, the opacity-weighted mean of a voxel ``field`` ``[z, y, x]`` along the ray,
    ``(H, W)`` (``empty`` where the 8-bit frame is transparent), and the alpha ``(H, W)``:
    ``field`` is mapped onto [0, 1] and rendered through ``engine`` as if it were the
    temperature, with the picture's density and opacity and a ramp whose colour is that value
    (see the module docstring)."""
    from ..render.volume import Volume

    rho = picture_weight(volume, transfer) if weight is None else weight
    gas = rho > 0
    lo = float(field[gas].min()) if gas.any() else 0.0
    hi = float(field[gas].max()) if gas.any() else 1.0
    span = hi - lo if hi > lo else 1.0
    u = np.clip((field - lo) / span, 0.0, 1.0)
    data = np.stack([rho, rho * u], axis=-1).astype(np.float32)
    image = np.asarray(engine.render(Volume(volume.grid, data), camera, _identity_transfer(transfer), size),
                       dtype=np.float64)
    a = image[..., 3]
    shown = a > MIN_ALPHA
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = np.where(shown, lo + image[..., 0] / np.where(shown, a, 1.0) * span, empty)
    return mean.astype(np.float32), a.astype(np.float32)


def render_motion(engine, volume, camera, transfer, size, motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel opacity-weighted mean motion ``(H, W, 2)`` pixels and the alpha ``(H, W)``,
    rendering each motion component through ``engine`` (see the module docstring)."""
    weight = picture_weight(volume, transfer)
    width, height = size
    result = np.zeros((height, width, 2), dtype=np.float32)
    alpha = np.zeros((height, width), dtype=np.float32)
    for c in range(2):
        result[..., c], alpha = render_weighted_mean(engine, volume, camera, transfer, size, motion[..., c],
                                                     empty=0.0, weight=weight)
    return result, alpha


def encode(motion: np.ndarray, scale_px: float) -> np.ndarray:
    """``(H, W, 2)`` pixels -> 8-bit RGBA (see :data:`ENCODING`)."""
    h, w = motion.shape[:2]
    out = np.zeros((h, w, 4), dtype=np.uint8)
    q = np.clip(np.rint(128.0 + 127.0 * motion / scale_px), 1, 255)
    out[..., :2] = q.astype(np.uint8)
    out[..., 3] = 255
    return out


def decode(rgba: np.ndarray, scale_px: float) -> np.ndarray:
    """8-bit RGBA -> ``(H, W, 2)`` pixels (dx right, dy down)."""
    return (np.asarray(rgba, dtype=np.float64)[..., :2] - 128.0) / 127.0 * scale_px


class MotionVectorExporter(Exporter):
    """``--motion-vectors`` (with ``--flipbook``): ``flipbook_motion.png``, whose encoding the
    flipbook's sidecar describes (:meth:`end`'s dictionary goes to ``flipbook.json``)."""

    name = "motion"

    def __init__(self) -> None:
        self.kept: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.tiles: list[np.ndarray] = []
        self.no_velocity_warned = False

    def _first(self, context) -> int:
        from ..render import output

        if context.flipbook is None:
            raise BadInput("--motion-vectors needs --flipbook COLSxROWS: the vectors are a second "
                           "sheet of the flipbook's layout")
        return output.flipbook_frames(context.n_frames, *context.flipbook)[0]

    def particles(self, index: int, frame_meta: dict, sim, context) -> list[dict]:
        """Keep the sheet's frames' positions and velocities for the render pass."""
        if index < self._first(context):
            return []
        state = sim.state
        x = np.asarray(state.x, dtype=np.float32).copy()
        v = getattr(state, "v", None)
        if v is None:
            if not self.no_velocity_warned:
                from ..render.output import stderr_warn

                stderr_warn("flame render: the simulation state has no velocities: motion vectors are zero")
                self.no_velocity_warned = True
            v = np.zeros_like(x)
        self.kept[index] = (x, np.asarray(v, dtype=np.float32).copy())
        if not hasattr(self, "splat_args"):
            params = sim.params
            self.splat_args = dict(support_radius=float(sim.h), particle_mass=float(params["particle_mass"]),
                                   rest_density=float(params["rest_density"]))
        return []

    def begin(self, context) -> None:
        self.view = context.camera.view(context.size)

    def frame(self, index: int, frame_meta: dict, image, volume, context) -> list[dict]:
        if index not in self.kept:
            return []
        x, v = self.kept.pop(index)
        velocity = voxel_velocity(context.grid, x, v, self.splat_args)
        motion = voxel_motion(context.grid, self.view, velocity, context.frame_interval(index))
        tile, _ = render_motion(context.engine, volume, context.camera, context.transfer, context.size, motion)
        self.tiles.append(tile)
        return []

    def end(self, context) -> dict:
        from PIL import Image

        from ..render.output import atomic_write

        cols, rows = context.flipbook
        if len(self.tiles) != cols * rows:
            raise RuntimeError(f"motion vectors: {len(self.tiles)} tiles for a {cols}x{rows} sheet")
        width, height = context.size
        peak = max(float(np.abs(t).max()) for t in self.tiles)
        scale = max(1.0, float(np.ceil(peak * 4.0) / 4.0))  # the peak, rounded up to 1/4 pixel; at least 1
        sheet = np.zeros((rows * height, cols * width, 4), dtype=np.uint8)
        for i, tile in enumerate(self.tiles):
            r, c = divmod(i, cols)
            sheet[r * height:(r + 1) * height, c * width:(c + 1) * width] = encode(tile, scale)
        image = Image.fromarray(sheet, "RGBA")
        atomic_write(context.out / MOTION_IMAGE, lambda fh: image.save(fh, format="PNG", compress_level=6))
        return {"image": MOTION_IMAGE, "format": "png", "channels": ["R", "G", "B", "A"],
                "encoding": ENCODING, "scale_px": scale, "scale_uv": [scale / width, scale / height],
                "x_axis": "right", "y_axis": "down (image rows)", "peak_px": peak,
                "source": "particle velocities splatted into the render grid, times the simulated "
                          "time to the next frame, projected by the camera and weighed along each "
                          "ray as the picture is"}
