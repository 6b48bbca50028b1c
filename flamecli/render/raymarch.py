"""Emission-absorption ray marching on the CPU (numba), the reference the GL slicer matches.

Each pixel's ray (camera model of :mod:`flamecli.render.camera`) is clipped to the volume's
occupied box; a ray that misses it costs one slab test.  The clipped segment is cut into
``n = ceil(length / step)`` equal pieces, sampled at their midpoints (midpoint rule, so the
result converges as ``step -> 0``), with trilinear interpolation of ``(rho, rho t)`` and the
transfer function of :mod:`flamecli.render.colour`; samples in empty ``BLOCK``-voxel blocks
are skipped without interpolation.  Front-to-back "over" compositing in linear space stops
once the accumulated alpha exceeds ``1 - 1/1024`` (a change below half an 8-bit level).

Rows of pixels are shared out over threads; each pixel is computed by one thread with no
reductions, so images are bit-identical whatever the thread count.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .camera import View
from .colour import Transfer
from .volume import BLOCK, BLOCK_SHIFT, Volume

OPAQUE = 1.0 - 1.0 / 1024.0
ROW_CHUNKS = 64


@nb.njit(parallel=True, fastmath=True, cache=True)
def _march(data, blocks, origin, voxel, lo, hi, eye, fwd, right, up, tan_x, tan_y,
           step, lut, opacity, out):  # pragma: no cover - compiled
    height, width = out.shape[0], out.shape[1]
    nz, ny, nx = data.shape[0], data.shape[1], data.shape[2]
    nlut = lut.shape[0]
    flat = data.reshape(-1)
    sy2 = 2 * nx
    sz2 = 2 * nx * ny
    inv_voxel = 1.0 / voxel
    # the eye in continuous voxel-index space (voxel centres at integers)
    ox = (eye[0] - origin[0]) * inv_voxel - 0.5
    oy = (eye[1] - origin[1]) * inv_voxel - 0.5
    oz = (eye[2] - origin[2]) * inv_voxel - 0.5
    # rows are dealt out interleaved (chunk c takes rows c, c + ROW_CHUNKS, ...): the flame
    # is not spread evenly over the image, and contiguous halves would leave a thread idle
    for chunk in nb.prange(ROW_CHUNKS):
        for row in range(chunk, height, ROW_CHUNKS):
            sy = (1.0 - 2.0 * (row + 0.5) / height) * tan_y
            for col in range(width):
                out[row, col, 0] = 0.0
                out[row, col, 1] = 0.0
                out[row, col, 2] = 0.0
                out[row, col, 3] = 0.0
                sx = (2.0 * (col + 0.5) / width - 1.0) * tan_x
                d0 = fwd[0] + sx * right[0] + sy * up[0]
                d1 = fwd[1] + sx * right[1] + sy * up[1]
                d2 = fwd[2] + sx * right[2] + sy * up[2]
                inv_len = 1.0 / math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
                d0 *= inv_len
                d1 *= inv_len
                d2 *= inv_len
                # slab test against the occupied box (world space); rays that miss cost no more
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
                if not t1 > t0:
                    continue
                n = int(math.ceil((t1 - t0) / step))
                ds = (t1 - t0) / n
                # per unit of t, in voxel-index space, and the inverse for block exits
                ux_d = d0 * inv_voxel
                uy_d = d1 * inv_voxel
                uz_d = d2 * inv_voxel
                cr = 0.0
                cg = 0.0
                cb = 0.0
                acc = 0.0
                k = 0
                while k < n:
                    t = t0 + (k + 0.5) * ds
                    ux = ox + t * ux_d
                    uy = oy + t * uy_d
                    uz = oz + t * uz_d
                    # clamped like GL_CLAMP_TO_EDGE
                    ux = min(max(ux, 0.0), nx - 1.0)
                    uy = min(max(uy, 0.0), ny - 1.0)
                    uz = min(max(uz, 0.0), nz - 1.0)
                    ix = min(int(ux), nx - 2)
                    iy = min(int(uy), ny - 2)
                    iz = min(int(uz), nz - 2)
                    bx = ix >> BLOCK_SHIFT
                    by = iy >> BLOCK_SHIFT
                    bz = iz >> BLOCK_SHIFT
                    if blocks[bz, by, bx] == 0:
                        # empty block: jump to the first sample past its far side (the samples
                        # skipped are exactly those that would read only zero voxels)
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
                        k_next = int(math.ceil((t_exit - t0) / ds - 0.5 - 1e-6))
                        k = max(k + 1, k_next)
                        continue
                    k += 1
                    fx = ux - ix
                    fy = uy - iy
                    fz = uz - iz
                    # trilinear interpolation of both channels (interleaved in memory)
                    b00 = ((iz * ny + iy) * nx + ix) * 2
                    b10 = b00 + sy2
                    c00 = flat[b00] + fx * (flat[b00 + 2] - flat[b00])
                    c01 = flat[b10] + fx * (flat[b10 + 2] - flat[b10])
                    e00 = flat[b00 + 1] + fx * (flat[b00 + 3] - flat[b00 + 1])
                    e01 = flat[b10 + 1] + fx * (flat[b10 + 3] - flat[b10 + 1])
                    b00 += sz2
                    b10 += sz2
                    c10 = flat[b00] + fx * (flat[b00 + 2] - flat[b00])
                    c11 = flat[b10] + fx * (flat[b10 + 2] - flat[b10])
                    e10 = flat[b00 + 1] + fx * (flat[b00 + 3] - flat[b00 + 1])
                    e11 = flat[b10 + 1] + fx * (flat[b10 + 3] - flat[b10 + 1])
                    c0 = c00 + fy * (c01 - c00)
                    c1 = c10 + fy * (c11 - c10)
                    rho = c0 + fz * (c1 - c0)
                    if rho <= 1e-12:
                        continue
                    e0 = e00 + fy * (e01 - e00)
                    e1 = e10 + fy * (e11 - e10)
                    rt = e0 + fz * (e1 - e0)
                    # transfer function (colour.py): ramp at the density-weighted temperature
                    u = min(max(rt / rho, 0.0), 1.0) * (nlut - 1)
                    l0 = min(int(u), nlut - 2)
                    fu = u - l0
                    ca = lut[l0, 3] + fu * (lut[l0 + 1, 3] - lut[l0, 3])
                    alpha = 1.0 - math.exp(-opacity * rho * ca * ds)
                    w = (1.0 - acc) * alpha
                    cr += w * (lut[l0, 0] + fu * (lut[l0 + 1, 0] - lut[l0, 0]))
                    cg += w * (lut[l0, 1] + fu * (lut[l0 + 1, 1] - lut[l0, 1]))
                    cb += w * (lut[l0, 2] + fu * (lut[l0 + 1, 2] - lut[l0, 2]))
                    acc += w
                    if acc > OPAQUE:
                        break
                out[row, col, 0] = cr
                out[row, col, 1] = cg
                out[row, col, 2] = cb
                out[row, col, 3] = acc


def raymarch(volume: Volume, view: View, transfer: Transfer, step_voxels: float) -> np.ndarray:
    """Premultiplied linear RGBA float32 ``(height, width, 4)``, row 0 at the top."""
    out = np.zeros((view.height, view.width, 4), dtype=np.float32)
    if volume.empty:
        return out
    g = volume.grid
    _march(volume.data, volume.blocks, g.lo, g.voxel,
           np.asarray(volume.occupied_lo, float), np.asarray(volume.occupied_hi, float),
           view.eye, view.forward, view.right, view.up, view.tan_x, view.tan_y,
           float(step_voxels) * g.voxel, np.ascontiguousarray(transfer.lut, dtype=np.float32),
           float(transfer.opacity), out)
    return out
