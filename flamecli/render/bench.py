"""``flame bench render``: milliseconds per frame for each renderer and image size.

Measured on a flame-like synthetic cloud (:func:`flamecli.render.synthetic.flame_cloud`,
1,250 particles, like the default flame) so the numbers do not depend on the solver.
Each renderer is timed at its given quality and at matched quality: the GL slice spacing
equal to the ray marcher's step, so both sample the flame equally densely.  Quality is
reported as the mean absolute difference of premultiplied RGBA (percent of full scale,
over pixels lit in either image) from a fine reference (ray marcher, step 0.125 voxels).
Frames: median (and best) over ``repeats`` rounds, the cases interleaved within each round
so that a busy machine slows all alike, after one warm-up render each (which includes
compilation and context creation, reported as ``first_frame_ms``).

:func:`bench_default_render` times the whole of ``flame render --preset default`` with its
default options (duration, fps, frame size, renderer ``auto``), run as the command in this
process after a short warm-up render of the same preset (which compiles or loads every
kernel and probes OpenGL, so compilation is excluded).  Its ``realtime_factor`` is that
render's wall seconds over the simulated seconds it covers (pre-roll plus duration): at most
1 means the user never waits longer than the flame lasts.
"""
from __future__ import annotations

import io
import math
import statistics
import time
from typing import Any, Mapping, Sequence

import numpy as np

from .camera import Camera, fit_camera
from .colour import Transfer, parse_ramp, to_srgb8
from ..config.render import resolve_settings
from .synthetic import FLAME_PARAMS, FLAME_SUPPORT_RADIUS, flame_cloud
from .volume import VolumeGrid, adaptive_radii, splat_particles

REFERENCE_STEP = 0.125


def lit_mad(a: np.ndarray, b: np.ndarray, threshold: float = 1.0 / 255.0) -> float:
    """Mean absolute difference of premultiplied RGBA over pixels lit (alpha > threshold)
    in either image, as a fraction of full scale (0 if neither has a lit pixel)."""
    lit = (a[..., 3] > threshold) | (b[..., 3] > threshold)
    return float(np.abs(a.astype(np.float64) - b)[lit].mean()) if lit.any() else 0.0


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def bench_render(sizes: Sequence[tuple[int, int]] = ((256, 256), (512, 512)),
                 renderers: Sequence[str] = ("raymarch", "gl"), *, particles: int = 1250,
                 repeats: int = 10, seed: int = 0, ramp: Any = "blackbody",
                 settings: Mapping[str, Any] | None = None) -> dict:
    """Time splatting, rendering and PNG encoding; returns a JSON-able dict::

        {"particles", "grid", "splat_ms", "reference_step",
         "cases": [{"renderer", "size", "quality": "given"|"matched", "settings",
                    "ms_per_frame", "best_ms", "first_frame_ms", "error_percent"}
                   | {"renderer", "size", "skipped"}],
         "encode_ms": {"256x256": ...}, "frame_ms": {"raymarch 256x256": splat+render+encode}}
    """
    from ..plugins import registry
    from .select import probe_gl

    settings = dict(settings or {})
    x, T = flame_cloud(particles, seed=seed)
    rs = resolve_settings(settings, FLAME_PARAMS, FLAME_SUPPORT_RADIUS)
    radius = FLAME_SUPPORT_RADIUS * rs.kernel_scale  # as `flame render` splats
    grid = VolumeGrid.fit(x, radius, rs.voxel_size, rs.margin)
    splat_kw = dict(support_radius=radius, particle_mass=FLAME_PARAMS["particle_mass"],
                    rest_density=FLAME_PARAMS["rest_density"], t_cool=rs.t_cool, t_hot=rs.t_hot)
    splat_kw["radii"] = adaptive_radii(x, radius, rs.kernel_neighbours, rs.kernel_max_scale)
    volume = splat_particles(grid, x, T, **splat_kw)  # compiles
    # the splat's time includes finding the adaptive radii, as `flame render` does each frame
    splat_ms = _median_ms(lambda: splat_particles(
        grid, x, T, **{**splat_kw, "radii": adaptive_radii(x, radius, rs.kernel_neighbours, rs.kernel_max_scale)}),
        repeats)
    transfer = Transfer(parse_ramp(ramp), rs.opacity, rs.exposure)
    reg = registry()
    result: dict[str, Any] = {
        "particles": particles, "grid": grid.as_dict(), "voxels": int(np.prod(grid.shape)),
        "splat_ms": splat_ms, "reference_step": REFERENCE_STEP, "cases": [], "encode_ms": {},
        "frame_ms": {},
    }
    from ..config.params import ParamSpace

    def own(name: str) -> dict:
        cls = reg.get("renderer", name).cls
        space = ParamSpace.of(cls.params, prefix=name)
        given = {k: v for k, v in settings.items() if k.startswith(name + ".")}
        vals = {**space.defaults(), **space.validate(given)}
        return {k[len(name) + 1:]: v for k, v in vals.items()}

    step = own("raymarch")["step"]
    for size in sizes:
        size = (int(size[0]), int(size[1]))
        label = f"{size[0]}x{size[1]}"
        cam = fit_camera(Camera(), grid.content_lo, grid.content_hi, size)
        reference = reg.create("renderer", "raymarch", {"step": REFERENCE_STEP}).render(volume, cam, transfer, size)
        rgba8 = to_srgb8(reference)

        def encode():
            from PIL import Image

            from .output import PNG_COMPRESS_LEVEL

            Image.fromarray(rgba8, "RGBA").save(io.BytesIO(), format="PNG", compress_level=PNG_COMPRESS_LEVEL)

        result["encode_ms"][label] = _median_ms(encode, repeats)
        view = cam.view(size)
        z0, z1 = view.depth_range(volume.occupied_lo, volume.occupied_hi)
        matched_slices = max(2, math.ceil((z1 - z0) / (step * grid.voxel)))
        variants = []
        for name in renderers:
            if name == "gl":
                probe = probe_gl()
                if not probe.ok:
                    result["cases"].append({"renderer": "gl", "size": label,
                                            "skipped": f"no OpenGL context: {probe.reason}"})
                    continue
                given = {**own("gl"), "platform": probe.platform}
                variants.append(("gl", "given", given))
                if given["slices"] != matched_slices:
                    variants.append(("gl", "matched", {**given, "slices": matched_slices}))
            else:
                variants.append((name, "given", own(name)))
        engines = [reg.get("renderer", name).cls(**kw) for name, _, kw in variants]
        try:
            cases = []
            for (name, quality, kw), engine in zip(variants, engines):
                t0 = time.perf_counter()
                image = engine.render(volume, cam, transfer, size)  # compiles / creates the context
                first = 1e3 * (time.perf_counter() - t0)
                case = {"renderer": name, "size": label, "quality": quality, "settings": kw,
                        "first_frame_ms": first, "error_percent": 100.0 * lit_mad(image, reference),
                        "_times": []}
                info = getattr(engine, "info", None)
                if info:
                    case["info"] = info
                cases.append(case)
            # interleaved rounds, so that a busy machine slows every case alike
            for _ in range(repeats):
                for case, engine in zip(cases, engines):
                    t0 = time.perf_counter()
                    engine.render(volume, cam, transfer, size)
                    case["_times"].append(time.perf_counter() - t0)
            for case in cases:
                times = case.pop("_times")
                case["ms_per_frame"] = 1e3 * statistics.median(times)
                case["best_ms"] = 1e3 * min(times)
                result["cases"].append(case)
                if case["quality"] == "given":
                    result["frame_ms"][f"{case['renderer']} {label}"] = (
                        splat_ms + case["ms_per_frame"] + result["encode_ms"][label])
        finally:
            for engine in engines:
                close = getattr(engine, "close", None)
                if close:
                    close()
    return result


def format_bench(result: dict) -> str:
    """A short table of :func:`bench_render`'s result for the terminal."""
    lines = [f"render bench: {result['particles']} particles, grid {result['grid']['shape_xyz']} "
             f"({result['voxels']:,} voxels), splat {result['splat_ms']:.2f} ms/frame"]
    lines.append(f"{'renderer':<10} {'size':<9} {'quality':<8} {'settings':<28} "
                 f"{'ms/frame':>9} {'best':>7} {'error %':>8}")
    for c in result["cases"]:
        if "skipped" in c:
            lines.append(f"{c['renderer']:<10} {c['size']:<9} skipped: {c['skipped']}")
            continue
        s = ",".join(f"{k}={v}" for k, v in c["settings"].items())
        lines.append(f"{c['renderer']:<10} {c['size']:<9} {c['quality']:<8} {s:<28} "
                     f"{c['ms_per_frame']:>9.1f} {c['best_ms']:>7.1f} {c['error_percent']:>8.3f}")
    enc = ", ".join(f"{k} {v:.1f} ms" for k, v in result["encode_ms"].items())
    lines.append(f"PNG encode: {enc}")
    frame = ", ".join(f"{k} {v:.1f} ms" for k, v in result["frame_ms"].items())
    lines.append(f"whole frame (splat + render + encode, medians): {frame}")
    d = result.get("default")
    if d:
        st = d["stage_seconds"]
        lines.append(f"{d['command']}: {d['wall_seconds']:.1f} s for {d['simulated_seconds']:.2f} simulated s "
                     f"(pre-roll {d['preroll_seconds']:.2f} + {d['duration_seconds']:.2f}): realtime factor "
                     f"{d['realtime_factor']:.2f}; {d['frames']} frames {d['size'][0]}x{d['size'][1]} "
                     f"{d['renderer']}; pre-roll {st['preroll']:.1f} s, simulate {st['simulate']:.1f} s, "
                     f"render {st['render']:.1f} s, encode {st['encode']:.1f} s")
    return "\n".join(lines)
