"""The particle silhouette of the look meter (``flame look --particles``): the simulation's
particles behind each frame, drawn with the render's camera as their projected kernels and
thresholded as the frames are (:mod:`flamecli.render.look` has the definitions), so that the
look can be traced to the simulation rather than to the renderer.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numba as nb
import numpy as np

from ..config.params import BadInput
from .look import PARTICLES_FILE, emitter_radius_of, metrics_from_luminance, read_manifest


# --------------------------------------------------------------------------- particles
def particle_images(snapshots: Sequence[np.ndarray], view, radius: float,
                    weights: Sequence[np.ndarray] | None = None,
                    radii: Sequence[np.ndarray] | None = None) -> list[np.ndarray]:
    """Particle clouds drawn as their SPH kernels seen from the camera: each point ``(x, y, z)``
    a disc of the projected ``radius`` (metres at the point's depth) through ``view`` (a
    :class:`flamecli.render.camera.View`), shaded as the poly6 kernel's column density
    (1 - q^2)^(7/2) (q the distance from the centre over the radius; 1 at the centre), times
    its ``weights`` (1 each by default), summed over the particles (decision: the
    simulation's own continuous field, as thin gas shows it; flat discs made a flame's
    sparse top as wide as its dense base).  Thresholded like the frames' luminance
    (:func:`metrics_from_luminance`), a lone particle at the tip of a dense flame falls under
    10% of the sequence's 99.5th percentile, as its faint glow does in the picture.

    ``radii`` (one array a snapshot, a radius a point) override ``radius`` where the render's
    kernel adapts (:func:`flamecli.render.volume.adaptive_radii`): a disc ``s`` times wider
    weighs ``1 / s^2`` at its centre, as the same gas spread wider does."""
    W, H = view.width, view.height
    images = []
    for k, x in enumerate(snapshots):
        image = np.zeros((H, W), dtype=np.float64)
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        w = np.ones(len(x)) if weights is None else np.asarray(weights[k], dtype=np.float64).reshape(-1)
        if len(x):
            rel = x - view.eye
            z = rel @ view.forward
            keep = z > 1e-9
            r = np.full(len(x), float(radius)) if radii is None else np.asarray(radii[k], np.float64).reshape(-1)
            rel, z, w, r = rel[keep], z[keep], w[keep], r[keep]
            w = w * (radius / r) ** 2  # the projected kernel's central column density
            col = ((rel @ view.right) / (z * view.tan_x) + 1.0) * 0.5 * W - 0.5
            row = (1.0 - (rel @ view.up) / (z * view.tan_y)) * 0.5 * H - 0.5
            rad = r / (z * view.tan_y) * 0.5 * H
            _draw_discs(image, row, col, rad, w)
        images.append(image)
    return images


def net_radiance(T: np.ndarray, ambient: float, hot: float) -> np.ndarray:
    """A gas particle's glow relative to the hottest gas's: (T^4 - T_c^4) / (T0^4 - T_c^4)
    (Stefan-Boltzmann), clipped to [0, 1]; ``flame render`` passes the ramp's cool end (the
    burnout temperature) as ``ambient``, as the blackbody ramp's opacity does."""
    T = np.asarray(T, dtype=np.float64)
    return np.clip((T ** 4 - ambient ** 4) / (hot ** 4 - ambient ** 4), 0.0, 1.0)


def look_of_particle_snapshots(positions: Sequence[np.ndarray], temperatures: Sequence[np.ndarray],
                               visible_temperature: float, view, support_radius: float,
                               times: Sequence[float], emitter_radius: float | None = None,
                               radiance: tuple[float, float] | None = None,
                               radii: Sequence[np.ndarray] | None = None,
                               shares: Sequence[np.ndarray] | None = None) -> dict[str, Any]:
    """The look metrics of the particles behind each frame: those hotter than
    ``visible_temperature``, drawn as discs (:func:`particle_images`) and thresholded as frames
    are (what ``flame render`` reports as ``look.particles`` and ``flame look --particles``).
    With ``radiance = (T_amb, T0)`` each disc weighs its gas's net radiance
    (:func:`net_radiance`; decision: the simulation's own glow, so the cooling top of a flame
    counts as little as it shines, whatever the renderer does with it); without, 1.  ``radii``:
    each particle's kernel radius, as the render splatted it (default ``support_radius``);
    ``shares``: each point's share of its particle's gas where the render drew a particle as
    several motion-blur samples (:func:`flamecli.render.volume.motion_samples`; default 1)."""
    masks = [np.asarray(t) > visible_temperature for t in temperatures]
    visible = [np.asarray(x)[m] for x, m in zip(positions, masks)]
    weights = None if radiance is None else [net_radiance(np.asarray(t)[m], *radiance)
                                             for t, m in zip(temperatures, masks)]
    if shares is not None:
        cut = [np.asarray(w, np.float64)[m] for w, m in zip(shares, masks)]
        weights = cut if weights is None else [w * c for w, c in zip(weights, cut)]
    visible_radii = None if radii is None else [np.asarray(r)[m] for r, m in zip(radii, masks)]
    images = particle_images(visible, view, support_radius, weights, visible_radii)
    out = metrics_from_luminance(images, list(times)[:len(images)], emitter_radius)
    out["visible_temperature"] = float(visible_temperature)
    return out


@nb.njit(cache=True, nogil=True)
def _draw_discs(image, row, col, rad, weight):  # pragma: no cover - compiled
    H, W = image.shape
    for p in range(len(row)):
        r0, c0, rp = row[p], col[p], rad[p]
        i0, i1 = max(int(math.floor(r0 - rp)), 0), min(int(math.ceil(r0 + rp)), H - 1)
        inv = 1.0 / (rp * rp)
        for i in range(i0, i1 + 1):
            di2 = (i - r0) ** 2
            rest = rp * rp - di2
            if rest < 0.0:
                continue
            half = math.sqrt(rest)  # the disc's columns on this row
            j0, j1 = max(int(math.floor(c0 - half)), 0), min(int(math.ceil(c0 + half)), W - 1)
            if j1 < j0:  # the chord lies left or right of the image
                continue
            line = image[i]
            wp = weight[p]
            # branch-free and unsigned-indexed, so that the row vectorises (speed, docs/speed.md):
            # a pixel outside the disc (q^2 > 1) gets t = 0 and adds wp * 0 = 0, which changes
            # no bit of a sum of non-negative terms
            for j in range(np.uint64(j0), np.uint64(j1 + 1)):
                dc = j - c0
                q2 = (di2 + dc * dc) * inv
                # the projected poly6 kernel: int (h^2 - r^2 - z^2)^3 dz ~ (1 - q^2)^(7/2)
                t = max(1.0 - q2, 0.0)
                line[j] += wp * (t * t * t * math.sqrt(t))


def particles_npz(snapshots: Sequence[np.ndarray], temperatures: Sequence[np.ndarray],
                  visible_temperature: float, support_radius: float,
                  radiance: tuple[float, float] | None = None,
                  radii: Sequence[np.ndarray] | None = None,
                  shares: Sequence[np.ndarray] | None = None) -> bytes:
    """The bytes of ``particles.npz``, the particles behind each frame for ``flame look
    --particles`` (positions and temperatures, float32; with their kernel radii and motion-blur
    shares where given): ``flame render`` builds them beside the rendering and writes them
    atomically once every frame is written."""
    import io

    counts = np.array([len(x) for x in snapshots], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    x = np.concatenate([np.asarray(s, dtype=np.float32).reshape(-1, 3) for s in snapshots]) \
        if snapshots else np.zeros((0, 3), np.float32)
    T = np.concatenate([np.asarray(t, dtype=np.float32).reshape(-1) for t in temperatures]) \
        if temperatures else np.zeros(0, np.float32)
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer, x=x, T=T, offsets=offsets, visible_temperature=np.float64(visible_temperature),
        support_radius=np.float64(support_radius),
        **({"radiance": np.array(radiance, dtype=np.float64)} if radiance is not None else {}),
        **({"radius": np.concatenate([np.asarray(r, np.float32).reshape(-1) for r in radii])}
           if radii else {}),
        **({"share": np.concatenate([np.asarray(w, np.float32).reshape(-1) for w in shares])}
           if shares else {}))
    return buffer.getvalue()


def look_of_particles(folder: str | Path) -> dict[str, Any]:
    """The look metrics from the simulation's particles behind a render folder's frames: the
    particles hotter than the renderer's visible temperature, projected with the render's
    camera as discs of the support radius."""
    from .camera import Camera

    folder = Path(folder)
    manifest = read_manifest(folder)
    path = folder / PARTICLES_FILE
    try:
        data = np.load(path)
    except FileNotFoundError:
        raise BadInput(f"{str(folder)!r} holds no {PARTICLES_FILE}: render it with `flame render` "
                       f"to measure the particles") from None
    except (OSError, ValueError) as exc:
        raise BadInput(f"cannot read {str(path)!r}: {exc}") from None
    try:
        cam = dict(manifest["render"]["camera"])
        size = tuple(manifest["render"]["size"])
        cam["target"] = tuple(cam["target"])
        view = Camera(**cam).view(size)
    except (KeyError, TypeError) as exc:
        raise BadInput(f"{str(folder / 'manifest.json')!r} has no render camera and size: {exc}") from None
    x, T, off = data["x"], data["T"], data["offsets"]
    frames = range(len(off) - 1)
    radii = [data["radius"][off[i]:off[i + 1]] for i in frames] if "radius" in data else None
    shares = [data["share"][off[i]:off[i + 1]] for i in frames] if "share" in data else None
    return look_of_particle_snapshots([x[off[i]:off[i + 1]] for i in frames], [T[off[i]:off[i + 1]] for i in frames],
                                      float(data["visible_temperature"]), view, float(data["support_radius"]),
                                      [float(f["time"]) for f in manifest["frames"]], emitter_radius_of(manifest),
                                      tuple(map(float, data["radiance"])) if "radiance" in data else None, radii,
                                      shares)


def agreement(pixels: Mapping[str, Any], particles: Mapping[str, Any]) -> dict[str, Any]:
    """How far the particle silhouette is from the pixel one: taper difference and the
    flicker ratio (the larger over the smaller)."""
    def diff(key):
        a, b = pixels.get(key), particles.get(key)
        return None if a is None or b is None else abs(float(a) - float(b))

    a, b = pixels.get("flicker_cv"), particles.get("flicker_cv")
    ratio = None
    if a is not None and b is not None and min(a, b) > 0:
        ratio = max(a, b) / min(a, b)
    return {"taper_difference": diff("taper"), "flicker_ratio": ratio}
