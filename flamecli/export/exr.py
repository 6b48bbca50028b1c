"""EXR frames: the renderer's own float image, before the 8-bit sRGB conversion.

``frame_NNNNN.exr`` holds channels ``R``, ``G``, ``B``, ``A``: linear light (Rec. 709 / sRGB
primaries, no transfer curve), colour premultiplied by alpha (the compositing convention,
what Nuke, Natron and Blender's compositor expect), half float, ZIP compression, one
scanline image with a transparent background.  It is the same picture as the PNG of the
frame: wherever the PNG is not clipped, the PNG's straight sRGB colour, decoded to linear
and multiplied by its alpha, is the EXR's colour (within 8-bit rounding); the EXR keeps
what the PNG clips (colour above 1).

Optional extra channels (``exr_channels``), 32-bit float, each the opacity-weighted mean
along the pixel's ray of what the picture shows (rendered like the motion vectors, see
:mod:`flamecli.export.motion`; one extra render each):

* ``temperature``: the gas's temperature, kelvin (0 where the frame is transparent);
* ``Z``: its distance along the camera's view axis, metres (``1e10`` where transparent, as
  Blender's Z pass has it), for depth-of-field and depth compositing.
"""
from __future__ import annotations

import numpy as np

from . import ExportContext, Exporter, frame_name

#: half float's largest finite value; the renderer's values are far below it
HALF_MAX = 65504.0
CHANNELS = ("R", "G", "B", "A")
EXTRA_CHANNELS = ("temperature", "Z")
#: depth where nothing is shown (Blender's Z pass uses the same)
FAR = 1e10


def exr_file(image: np.ndarray, attributes: dict | None = None, extra: dict | None = None):
    """An ``OpenEXR.File`` holding ``image`` (H, W, 4) premultiplied linear RGBA as half float,
    and ``extra`` channels ``{name: (H, W) array}`` as 32-bit float."""
    import OpenEXR

    img = np.nan_to_num(np.asarray(image, dtype=np.float32), nan=0.0, posinf=HALF_MAX, neginf=0.0)
    img = np.clip(img, -HALF_MAX, HALF_MAX).astype(np.float16)
    # one C-contiguous 2-D array per channel (openexr#1929: strided views are misread)
    channels = {name: np.ascontiguousarray(img[..., c]) for c, name in enumerate(CHANNELS)}
    for name, values in (extra or {}).items():
        channels[name] = np.ascontiguousarray(values, dtype=np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              **(attributes or {})}
    return OpenEXR.File(header, channels)


def write_exr(path, image: np.ndarray, attributes: dict | None = None, extra: dict | None = None):
    """Write ``image`` (and ``extra`` channels) to ``path`` atomically (temporary name, then
    rename)."""
    from ..render.output import atomic_write

    exr = exr_file(image, attributes, extra)

    def write(fh):
        try:
            exr.write(fh)  # OpenEXR >= 3.4 writes to a binary stream
        except TypeError:
            fh.flush()
            exr.write(fh.name)  # older bindings take a path: the temporary file's own

    return atomic_write(path, write)


def extra_channels(names, volume, context: ExportContext) -> dict:
    """The ``temperature`` and ``Z`` channels of a frame (see the module docstring)."""
    from .motion import render_weighted_mean

    out = {}
    size, cam = context.size, context.camera
    rho = volume.data[..., 0].astype(np.float64)
    for name in names:
        if name == "temperature":
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(rho > 0, volume.data[..., 1] / np.where(rho > 0, rho, 1.0), 0.0)
            s = context.settings
            field, empty = s.t_cool + np.clip(t, 0, 1) * (s.t_hot - s.t_cool), 0.0
        else:  # Z: voxel centres' distance along the view axis
            view = cam.view(size)
            g = context.grid
            axes = [g.origin[a] + (np.arange(n) + 0.5) * g.voxel for a, n in enumerate(g.shape)]
            z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
            field = (x - view.eye[0]) * view.forward[0] + (y - view.eye[1]) * view.forward[1] \
                + (z - view.eye[2]) * view.forward[2]
            empty = FAR
        out[name], _ = render_weighted_mean(context.engine, volume, cam, context.transfer, size, field, empty)
    return out


class ExrExporter(Exporter):
    """``--format exr``: one ``frame_NNNNN.exr`` per frame (``channels``: extra channels)."""

    name = "exr"

    def __init__(self, channels=()) -> None:
        from ..config.params import BadInput

        self.extra = tuple(channels or ())
        unknown = [c for c in self.extra if c not in EXTRA_CHANNELS]
        if unknown:
            raise BadInput(f"EXR channels {', '.join(map(str, unknown))}: the extra channels are "
                           f"{', '.join(EXTRA_CHANNELS)}")

    @classmethod
    def from_settings(cls, settings: dict) -> "ExrExporter":
        return cls(settings.get("exr_channels") or ())

    def frame(self, index: int, frame_meta: dict, image, volume, context: ExportContext) -> list[dict]:
        name = frame_name("frame", index, "exr")
        extra = extra_channels(self.extra, volume, context) if self.extra else {}
        write_exr(context.out / name, image, {"comment": "flamecli: linear light, premultiplied alpha"}, extra)
        entry = {"file": name, "format": "exr", "channels": list(CHANNELS) + list(self.extra),
                 "pixel_type": "half" if not self.extra else {**{c: "half" for c in CHANNELS},
                                                              **{c: "float" for c in self.extra}},
                 "colour": "linear (sRGB/Rec.709 primaries), premultiplied alpha"}
        if self.extra:
            entry["units"] = {c: {"temperature": "K (0: transparent)", "Z": f"m along the view axis "
                                  f"({FAR:g}: transparent)"}[c] for c in self.extra}
        return [entry]
