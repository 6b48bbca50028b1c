"""What a render writes, and how: the output folder, atomic frame files, the manifest, the
animated preview and the sprite sheet ("flipbook").

Names in the output folder (documented in the README; nothing else is ever written or
deleted there):

* ``frame_00000.png`` ...: 8-bit sRGB RGBA, straight alpha, transparent background;
* ``manifest.json``: written last, so a folder with a manifest holds a finished render;
* ``particles.npz``: each frame's particles (positions, temperatures), for ``flame look --particles``;
* ``preview.gif`` (composited over black: GIF has no partial transparency) or
  ``preview.apng`` (an animated PNG that keeps the alpha channel);
* ``flipbook.png`` and ``flipbook.json``: frames tiled left to right, top to bottom;
* exports (``--format exr``, ``--export vdb,ply``, ``--motion-vectors``; docs/exports.md):
  ``frame_00000.exr``, ``volume_00000.vdb``, ``particles_00000.ply``, ``flipbook_motion.png``;
* ``.flamecli-render``: marks a folder this command made, so a later run may reuse it.

Every file is written under a temporary name in the same folder and renamed into place
(``os.replace``) only when complete: an interrupted write leaves no partial file under a
final name.
"""
from __future__ import annotations

import io
import json
import os
import re
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..io import clean_json
from ..config.params import BadInput

MARKER = ".flamecli-render"
FRAME_PATTERN = "frame_{:05d}.png"
MANIFEST = "manifest.json"
PREVIEWS = {"gif": "preview.gif", "apng": "preview.apng"}
FLIPBOOK_IMAGE = "flipbook.png"
FLIPBOOK_JSON = "flipbook.json"
#: The preview is downscaled so that its longer side is at most this many pixels.
PREVIEW_MAX_SIDE = 512
#: zlib level for frames: 1 encodes several times faster than the default 6 and the
#: files are about 10-20% larger on these smooth images.
PNG_COMPRESS_LEVEL = 1

#: exports (flamecli.export): frame_NNNNN.exr, volume_NNNNN.vdb, particles_NNNNN.ply, flipbook_motion.png
_EXPORTS = r"frame_\d{5,}\.exr|volume_\d{5,}\.vdb|particles_\d{5,}\.ply|flipbook_motion\.png"
_OUR_FILES = re.compile(r"^(frame_\d{5,}\.png|manifest\.json|particles\.npz|preview\.(gif|apng)|flipbook\.(png|json)|"
                        + _EXPORTS + r")$")
#: temporary files of an interrupted write that could not clean up (killed process)
_OUR_TEMPS = re.compile(r"^\.(frame_\d{5,}\.png|manifest\.json|particles\.npz|preview\.(gif|apng)|flipbook\.(png|json)|"
                        + _EXPORTS + r"|\.flamecli-render)\.\d+\.part$")


def prepare_out_dir(path: str | os.PathLike, overwrite: bool) -> Path:
    """Create (or claim) the output folder; refuse a non-empty folder this command did not
    make unless ``overwrite``.  Our own earlier outputs in it are removed (and only those:
    other files are left alone).  Every failure is a :class:`BadInput` naming the folder."""
    out = Path(path)
    try:
        if out.exists() and not out.is_dir():
            raise BadInput(f"output folder {str(out)!r} exists and is not a folder")
        out.mkdir(parents=True, exist_ok=True)
        entries = list(out.iterdir())
        ours = (out / MARKER).exists()
        if entries and not ours and not overwrite:
            raise BadInput(f"output folder {str(out)!r} is not empty and was not made by "
                           f"`flame render` ({len(entries)} entries); choose another folder or "
                           f"pass --overwrite")
        _atomic_write_bytes(out / MARKER, b"made by flame render; its outputs here may be replaced\n")
        for entry in entries:
            if (_OUR_FILES.match(entry.name) or _OUR_TEMPS.match(entry.name)) and entry.is_file():
                entry.unlink()
    except BadInput:
        raise
    except OSError as exc:
        raise BadInput(f"cannot write to output folder {str(out)!r}: {exc.strerror or exc}") from None
    return out


def _tmp_name(final: Path) -> Path:
    return final.with_name(f".{final.name}.{os.getpid()}.part")


def atomic_write(final: str | os.PathLike, write: Callable[[io.BufferedWriter], None]) -> Path:
    """Write ``final`` through ``write(file)`` under a temporary name in the same folder,
    then rename; on any error (or interrupt) the temporary file is removed."""
    final = Path(final)
    tmp = _tmp_name(final)
    try:
        with open(tmp, "wb") as fh:
            write(fh)
        os.replace(tmp, final)
    except BaseException as exc:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError) and exc.filename in (None, str(tmp)):
            exc.filename = str(final)  # a full disk names the file the user asked for
        raise
    return final


def _atomic_write_bytes(final: Path, data: bytes) -> Path:
    return atomic_write(final, lambda fh: fh.write(data))


def write_png(final: str | os.PathLike, rgba: np.ndarray) -> Path:
    from PIL import Image

    image = Image.fromarray(np.ascontiguousarray(rgba, dtype=np.uint8), "RGBA")
    return atomic_write(final, lambda fh: image.save(fh, format="PNG", compress_level=PNG_COMPRESS_LEVEL))


def write_json(final: str | os.PathLike, obj: Any) -> Path:
    text = json.dumps(clean_json(obj), indent=2, allow_nan=False) + "\n"
    return _atomic_write_bytes(Path(final), text.encode())


def _read_rgba(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGBA"))


def write_preview(out: Path, frame_files: Sequence[str], kind: str, fps: float) -> Path:
    """An animated preview of the frames: ``gif`` (over black) or ``apng`` (with alpha)."""
    from PIL import Image

    if kind not in PREVIEWS:
        raise BadInput(f"preview {kind!r}: expected one of {', '.join(PREVIEWS)}")
    images = []
    for name in frame_files:
        im = Image.fromarray(_read_rgba(out / name), "RGBA")
        scale = PREVIEW_MAX_SIDE / max(im.size)
        if scale < 1:
            im = im.resize((max(1, round(im.width * scale)), max(1, round(im.height * scale))), Image.LANCZOS)
        if kind == "gif":
            black = Image.new("RGBA", im.size, (0, 0, 0, 255))
            im = Image.alpha_composite(black, im).convert("RGB")
        images.append(im)
    duration = max(1, round(1000.0 / fps))
    fmt = "GIF" if kind == "gif" else "PNG"
    extra = {} if kind == "gif" else {"default_image": False}
    return atomic_write(out / PREVIEWS[kind], lambda fh: images[0].save(
        fh, format=fmt, save_all=True, append_images=images[1:], duration=duration, loop=0, **extra))


def flipbook_frames(n_frames: int, cols: int, rows: int) -> tuple[int, int]:
    """``(first, count)``: which frames the sheet holds; the last ``cols * rows`` of them."""
    need = cols * rows
    if n_frames < need:
        raise BadInput(f"--flipbook {cols}x{rows} needs {need} frames but the render makes "
                       f"{n_frames}; render more frames (--steps / --every) or choose a smaller sheet")
    return n_frames - need, need


def write_flipbook(out: Path, frames: Sequence[dict], cols: int, rows: int, *, fps: float,
                   simulated_seconds_per_frame: float, warn: Callable[[str], None],
                   motion_vectors: dict | None = None) -> dict:
    """Tile the last ``cols * rows`` frames into ``flipbook.png`` (row-major, top-left first)
    and describe it in ``flipbook.json``."""
    from PIL import Image

    first, count = flipbook_frames(len(frames), cols, rows)
    if first:
        warn(f"flame render: flipbook {cols}x{rows} holds {count} of {len(frames)} frames: "
             f"using the last {count} (frames {first}..{len(frames) - 1})")
    chosen = frames[first:]
    tiles = [_read_rgba(out / f["file"]) for f in chosen]
    h, w = tiles[0].shape[:2]
    sheet = np.zeros((rows * h, cols * w, 4), dtype=np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = tile
    image = Image.fromarray(sheet, "RGBA")
    atomic_write(out / FLIPBOOK_IMAGE, lambda fh: image.save(fh, format="PNG", compress_level=6))
    meta = {
        "image": FLIPBOOK_IMAGE,
        "cols": cols,
        "rows": rows,
        "frame_width": w,
        "frame_height": h,
        "frame_count": count,
        "order": "row-major: left to right, then top to bottom; frame 0 at the top left",
        "fps": fps,
        "simulated_seconds_per_frame": simulated_seconds_per_frame,
        "first_frame_index": first,
        "frames": [{"file": f["file"], "step": f["step"], "time": f["time"]} for f in chosen],
    }
    if motion_vectors is not None:  # the second sheet and its encoding (flamecli.export.motion)
        meta["motion_vectors"] = motion_vectors
    write_json(out / FLIPBOOK_JSON, meta)
    return meta


def stderr_say(quiet: bool) -> Callable[[str], None]:
    def say(message: str) -> None:
        if not quiet:
            print(message, file=sys.stderr, flush=True)

    return say


def stderr_warn(message: str) -> None:
    print(message, file=sys.stderr, flush=True)
