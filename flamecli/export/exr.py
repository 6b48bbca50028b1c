"""EXR frames: the renderer's own float image, before the 8-bit sRGB conversion.

``frame_NNNNN.exr`` holds channels ``R``, ``G``, ``B``, ``A``: linear light (Rec. 709 / sRGB
primaries, no transfer curve), colour premultiplied by alpha (the compositing convention,
what Nuke, Natron and Blender's compositor expect), half float, ZIP compression, one
scanline image with a transparent background.  It is the same picture as the PNG of the
frame: wherever the PNG is not clipped, the PNG's straight sRGB colour, decoded to linear
and multiplied by its alpha, is the EXR's colour (within 8-bit rounding); the EXR keeps
what the PNG clips (colour above 1).
"""
from __future__ import annotations

import numpy as np

from . import ExportContext, Exporter, frame_name

#: half float's largest finite value; the renderer's values are far below it
HALF_MAX = 65504.0
CHANNELS = ("R", "G", "B", "A")


def exr_file(image: np.ndarray, attributes: dict | None = None):
    """An ``OpenEXR.File`` holding ``image`` (H, W, 4) premultiplied linear RGBA as half float."""
    import OpenEXR

    img = np.nan_to_num(np.asarray(image, dtype=np.float32), nan=0.0, posinf=HALF_MAX, neginf=0.0)
    img = np.clip(img, -HALF_MAX, HALF_MAX).astype(np.float16)
    # one C-contiguous 2-D array per channel (openexr#1929: strided views are misread)
    channels = {name: np.ascontiguousarray(img[..., c]) for c, name in enumerate(CHANNELS)}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              **(attributes or {})}
    return OpenEXR.File(header, channels)


def write_exr(path, image: np.ndarray, attributes: dict | None = None):
    """Write ``image`` to ``path`` atomically (temporary name, then rename)."""
    from ..render.output import atomic_write

    exr = exr_file(image, attributes)

    def write(fh):
        try:
            exr.write(fh)  # OpenEXR >= 3.4 writes to a binary stream
        except TypeError:
            fh.flush()
            exr.write(fh.name)  # older bindings take a path: the temporary file's own

    return atomic_write(path, write)


class ExrExporter(Exporter):
    """``--format exr``: one ``frame_NNNNN.exr`` per frame."""

    name = "exr"

    def frame(self, index: int, frame_meta: dict, image, volume, context: ExportContext) -> list[dict]:
        name = frame_name("frame", index, "exr")
        write_exr(context.out / name, image, {"comment": "flamecli: linear light, premultiplied alpha"})
        return [{"file": name, "format": "exr", "channels": list(CHANNELS),
                 "pixel_type": "half", "colour": "linear (sRGB/Rec.709 primaries), premultiplied alpha"}]
