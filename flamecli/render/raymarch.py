"""Emission-absorption ray marching on the CPU (numba), the reference the GL slicer matches.

Each pixel's ray (camera model of :mod:`flamecli.render.camera`) is clipped to the volume's
occupied box; a ray that misses it costs one slab test.  The clipped segment is cut into
``n = ceil(length / step)`` equal pieces, sampled at their midpoints (midpoint rule, so the
result converges as ``step -> 0``), with trilinear interpolation of ``(rho, rho t)`` and the
transfer function of :mod:`flamecli.render.colour` (thesis section 2.6's emission-absorption
compositing, after Cabral 1994).  Samples in empty ``BLOCK``-voxel blocks are skipped: the
march jumps to the first sample past the block, so skipping changes no result; inside an
occupied block, a sample whose 8 interpolation corners are all empty (a per-voxel map) is
skipped before its 16 reads (about 30% of the default flame's samples in occupied blocks),
which changes no result either (its density is exactly 0).
Front-to-back "over" compositing in linear space stops once the accumulated alpha exceeds
``1 - 1/1024`` (what is left could change a channel by less than half an 8-bit step).

The volume is padded by one voxel that repeats its faces, which is exactly
``GL_CLAMP_TO_EDGE`` (what the GL renderer's texture does) and spares a clamp per sample.

Rows of pixels are dealt out over threads; each pixel is computed by one thread with no
reductions, so images are bit-identical whatever the thread count.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .camera import View
from .colour import Transfer
from .volume import BLOCK, BLOCK_SHIFT, Volume, occupancy_maps

#: Array reads in the sample loop take unsigned indices: numba then drops the check for
#: negative (wrap-around) indices (every index there is >= 0; 6% of a frame).
_U = np.uint64
#: Early ray termination threshold (see the module docstring).
OPAQUE = 1.0 - 1.0 / 1024.0
#: Rows are dealt out in this many interleaved chunks (chunk c: rows c, c + 64, ...), since
#: the flame covers the image unevenly and contiguous halves would leave a thread idle.
ROW_CHUNKS = 64


@nb.njit(parallel=True, fastmath=True, error_model="numpy", cache=True)
def _march(flat, shape, blocks, corners, origin, voxel, lo, hi, eye, fwd, right, up, tan_x, tan_y,
           step, lut, opacity, out):  # pragma: no cover - compiled
    height, width = out.shape[0], out.shape[1]
    # ``flat``: padded (nz + 2, ny + 2, nx + 2, 2) float64, C order; voxel i sits at index i + 1
    px_ = shape[0] + 2
    py_ = shape[1] + 2
    sy2 = 2 * px_
    sz2 = 2 * px_ * py_
    nlut = lut.shape[0] // 4
    bnx = blocks.shape[2]
    bny = blocks.shape[1]
    bflat = blocks.ravel()
    inv_voxel = 1.0 / voxel
    # the eye in padded continuous index space: voxel i's centre at i + 1
    ox = (eye[0] - origin[0]) * inv_voxel + 0.5
    oy = (eye[1] - origin[1]) * inv_voxel + 0.5
    oz = (eye[2] - origin[2]) * inv_voxel + 0.5
    for chunk in nb.prange(ROW_CHUNKS):
        for row in range(chunk, height, ROW_CHUNKS):
            sy = (1.0 - 2.0 * (row + 0.5) / height) * tan_y
            for col in range(width):
                sx = (2.0 * (col + 0.5) / width - 1.0) * tan_x
                d0 = fwd[0] + sx * right[0] + sy * up[0]
                d1 = fwd[1] + sx * right[1] + sy * up[1]
                d2 = fwd[2] + sx * right[2] + sy * up[2]
                inv_len = 1.0 / math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
                d0 *= inv_len
                d1 *= inv_len
                d2 *= inv_len
                # slab test against the occupied box; a ray that misses it ends here
                i0 = 1.0 / d0 if abs(d0) > 1e-12 else 1e30
                i1 = 1.0 / d1 if abs(d1) > 1e-12 else 1e30
                i2 = 1.0 / d2 if abs(d2) > 1e-12 else 1e30
                ta = (lo[0] - eye[0]) * i0
                tb = (hi[0] - eye[0]) * i0
                t0 = max(0.0, min(ta, tb))
                t1 = max(ta, tb)
                ta = (lo[1] - eye[1]) * i1
                tb = (hi[1] - eye[1]) * i1
                t0 = max(t0, min(ta, tb))
                t1 = min(t1, max(ta, tb))
                ta = (lo[2] - eye[2]) * i2
                tb = (hi[2] - eye[2]) * i2
                t0 = max(t0, min(ta, tb))
                t1 = min(t1, max(ta, tb))
                cr = 0.0
                cg = 0.0
                cb = 0.0
                acc = 0.0
                if t1 > t0:
                    n = int(math.ceil((t1 - t0) / step))
                    ds = (t1 - t0) / n
                    ux_d = d0 * inv_voxel
                    uy_d = d1 * inv_voxel
                    uz_d = d2 * inv_voxel
                    k = 0
                    while k < n:
                        t = t0 + (k + 0.5) * ds
                        ux = ox + t * ux_d
                        uy = oy + t * uy_d
                        uz = oz + t * uz_d
                        ix = int(ux)
                        iy = int(uy)
                        iz = int(uz)
                        bx = ix >> BLOCK_SHIFT
                        by = iy >> BLOCK_SHIFT
                        bz = iz >> BLOCK_SHIFT
                        if bflat[_U((bz * bny + by) * bnx + bx)] == 0:
                            # jump to the first sample past the empty block's far side
                            t_exit = 1e30
                            if d0 > 1e-12:
                                t_exit = min(t_exit, ((bx + 1) * BLOCK - ox) * voxel * i0)
                            elif d0 < -1e-12:
                                t_exit = min(t_exit, (bx * BLOCK - ox) * voxel * i0)
                            if d1 > 1e-12:
                                t_exit = min(t_exit, ((by + 1) * BLOCK - oy) * voxel * i1)
                            elif d1 < -1e-12:
                                t_exit = min(t_exit, (by * BLOCK - oy) * voxel * i1)
                            if d2 > 1e-12:
                                t_exit = min(t_exit, ((bz + 1) * BLOCK - oz) * voxel * i2)
                            elif d2 < -1e-12:
                                t_exit = min(t_exit, (bz * BLOCK - oz) * voxel * i2)
                            k = max(k + 1, int(math.ceil((t_exit - t0) / ds - 0.5 - 1e-6)))
                            continue
                        k += 1
                        if corners[_U((iz * py_ + iy) * px_ + ix)] == 0:
                            continue  # all 8 interpolation corners empty: rho is exactly 0
                        fx = ux - ix
                        fy = uy - iy
                        fz = uz - iz
                        # trilinear interpolation of both channels (interleaved in memory)
                        b00 = ((iz * py_ + iy) * px_ + ix) * 2
                        b10 = b00 + sy2
                        c00 = flat[_U(b00)] + fx * (flat[_U(b00 + 2)] - flat[_U(b00)])
                        c01 = flat[_U(b10)] + fx * (flat[_U(b10 + 2)] - flat[_U(b10)])
                        b00 += sz2
                        b10 += sz2
                        c10 = flat[_U(b00)] + fx * (flat[_U(b00 + 2)] - flat[_U(b00)])
                        c11 = flat[_U(b10)] + fx * (flat[_U(b10 + 2)] - flat[_U(b10)])
                        c0 = c00 + fy * (c01 - c00)
                        c1 = c10 + fy * (c11 - c10)
                        rho = c0 + fz * (c1 - c0)
                        if rho <= 1e-12:
                            continue
                        e10 = flat[_U(b00 + 1)] + fx * (flat[_U(b00 + 3)] - flat[_U(b00 + 1)])
                        e11 = flat[_U(b10 + 1)] + fx * (flat[_U(b10 + 3)] - flat[_U(b10 + 1)])
                        b00 -= sz2
                        b10 -= sz2
                        e00 = flat[_U(b00 + 1)] + fx * (flat[_U(b00 + 3)] - flat[_U(b00 + 1)])
                        e01 = flat[_U(b10 + 1)] + fx * (flat[_U(b10 + 3)] - flat[_U(b10 + 1)])
                        e0 = e00 + fy * (e01 - e00)
                        e1 = e10 + fy * (e11 - e10)
                        rt = e0 + fz * (e1 - e0)
                        # transfer function (colour.py): ramp at the density-weighted temperature
                        u = min(max(rt / rho, 0.0), 1.0) * (nlut - 1)
                        l0 = min(int(u), nlut - 2)
                        fu = u - l0
                        l4 = 4 * l0
                        ca = lut[_U(l4 + 3)] + fu * (lut[_U(l4 + 7)] - lut[_U(l4 + 3)])
                        alpha = 1.0 - math.exp(-opacity * rho * ca * ds)
                        w = (1.0 - acc) * alpha
                        cr += w * (lut[_U(l4)] + fu * (lut[_U(l4 + 4)] - lut[_U(l4)]))
                        cg += w * (lut[_U(l4 + 1)] + fu * (lut[_U(l4 + 5)] - lut[_U(l4 + 1)]))
                        cb += w * (lut[_U(l4 + 2)] + fu * (lut[_U(l4 + 6)] - lut[_U(l4 + 2)]))
                        acc += w
                        if acc > OPAQUE:
                            break
                out[row, col, 0] = cr
                out[row, col, 1] = cg
                out[row, col, 2] = cb
                out[row, col, 3] = acc


def _padded(volume: Volume) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The volume as float64 with a one-voxel edge-repeating border, its block map and its
    corner map (all cached on the volume: a frame is usually drawn once, a benchmark many
    times)."""
    cached = getattr(volume, "_raymarch_cache", None)
    if cached is None:
        padded = np.pad(volume.data.astype(np.float64), ((1, 1), (1, 1), (1, 1), (0, 0)), mode="edge")
        filled = padded[..., 0] > 0
        blocks, corners = occupancy_maps(filled)
        cached = (padded.reshape(-1), blocks, corners.reshape(-1))
        volume._raymarch_cache = cached
    return cached


def raymarch(volume: Volume, view: View, transfer: Transfer, step_voxels: float) -> np.ndarray:
    """Premultiplied linear RGBA float32 ``(height, width, 4)``, row 0 at the top."""
    out = np.zeros((view.height, view.width, 4), dtype=np.float32)
    if volume.empty:
        return out
    if not step_voxels > 0:
        raise ValueError(f"ray-march step must be positive, got {step_voxels!r}")
    g = volume.grid
    flat, blocks, corners = _padded(volume)
    _march(flat, np.asarray(g.shape, dtype=np.int64), blocks, corners, g.lo, g.voxel,
           np.asarray(volume.occupied_lo, float), np.asarray(volume.occupied_hi, float),
           view.eye, view.forward, view.right, view.up, view.tan_x, view.tan_y,
           float(step_voxels) * g.voxel, np.ascontiguousarray(transfer.lut, dtype=np.float64).reshape(-1),
           float(transfer.opacity), out)
    return out
