"""Outputs artists open in their own tools: EXR frames, OpenVDB volumes, PLY particles and
flipbook motion vectors (``flame render --format png,exr --export vdb,ply --motion-vectors``).

A frame exporter is a small object (:class:`FrameExporter`) with four hooks, matching the two
passes of a render (simulate every frame, then render every frame on one fitted grid):
``particles(...)`` right after each frame is simulated, ``begin(context)`` once the grid and
camera are fixed, ``frame(...)`` after each frame is rendered (each returning the manifest
entries of the files it wrote: ``{"file", "format", "channels", ...}``), and ``end()``,
returning what the manifest says about the exporter as a whole.  Every file is written
atomically (temporary name, then rename) through :func:`flamecli.render.output.atomic_write`.

The exporters are declared once, in :data:`EXPORTERS`: the option that asks for one, the
module and class that implement it, the Python packages it needs and the extra that
installs them.  :func:`check_available` runs before the simulation starts, so a missing
library is a clear error (``BadInput``, exit 2) naming the extra, never a traceback after a
long run.  Nothing optional is imported until an exporter is made.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Sequence, runtime_checkable

from ..config.params import BadInput

#: ``--format``: how frames are written; png is the default and always available.
FRAME_FORMATS = ("png", "exr")
#: ``--export``: per-frame files beside the frames.
EXPORTS = ("vdb", "ply")


@dataclass(frozen=True)
class ExporterInfo:
    """One exporter's declaration."""

    name: str
    option: str  # the command-line option that asks for it
    module: str
    cls: str
    requires: tuple[str, ...]  # import names of the packages it needs
    extra: str | None  # the flamecli extra that installs them
    description: str


EXPORTERS: dict[str, ExporterInfo] = {
    "exr": ExporterInfo("exr", "--format", "flamecli.export.exr", "ExrExporter", ("OpenEXR",), "exr",
                        "frame_NNNNN.exr: linear light, premultiplied RGBA, half float (the PNG's picture)"),
    "vdb": ExporterInfo("vdb", "--export", "flamecli.export.vdb", "VdbExporter", (), "vdb",
                        "volume_NNNNN.vdb: OpenVDB fog volume, grids density, temperature, flame (+ velocity)"),
    "ply": ExporterInfo("ply", "--export", "flamecli.export.ply", "PlyExporter", ("plyfile",), "ply",
                        "particles_NNNNN.ply: x y z vx vy vz temperature density per particle"),
    "motion": ExporterInfo("motion", "--motion-vectors", "flamecli.export.motion", "MotionVectorExporter",
                           (), None, "flipbook_motion.png: screen-space motion to the next frame, "
                                     "the flipbook's layout"),
}


@dataclass
class ExportContext:
    """What the exporters of one render are told, filled in as the run learns it: the folder,
    the frame count and the sheet layout before the simulation; the grid, camera, size,
    settings, transfer function, renderer and the frames' entries before the render pass."""

    out: Path
    n_frames: int
    flipbook: tuple[int, int] | None = None  # (cols, rows)
    grid: Any = None  # flamecli.render.volume.VolumeGrid
    camera: Any = None  # flamecli.render.camera.Camera, resolved (distance and target fitted)
    size: tuple[int, int] | None = None  # (width, height) pixels
    settings: Any = None  # flamecli.config.render.RenderSettings
    transfer: Any = None  # flamecli.render.colour.Transfer
    engine: Any = None  # the renderer plugin instance (render(volume, camera, transfer, size))
    frames: list[dict] | None = None  # the manifest's frame entries (step, time, sim_time, ...)

    def frame_interval(self, index: int) -> float:
        """Simulated seconds from frame ``index`` to the next (the last: from the one before;
        a single frame: 0, no motion)."""
        times = [float(f.get("sim_time", f["time"])) for f in self.frames or []]
        if len(times) < 2:
            return 0.0
        i = min(index, len(times) - 2)
        return times[i + 1] - times[i]


@runtime_checkable
class FrameExporter(Protocol):
    """``particles`` runs in the simulation pass, right after frame ``index`` was simulated
    (``sim`` holds that frame's particles); ``begin`` once the grid and camera are fitted;
    ``frame`` after frame ``index`` was rendered (``image``: the renderer's premultiplied
    linear float RGBA; ``volume``: its voxels); each returns the manifest entries of the files
    it wrote.  ``end`` returns what the manifest says about the exporter as a whole."""

    name: str

    def particles(self, index: int, frame_meta: dict, sim, context: ExportContext) -> list[dict]: ...

    def begin(self, context: ExportContext) -> None: ...

    def frame(self, index: int, frame_meta: dict, image, volume, context: ExportContext) -> list[dict]: ...

    def end(self, context: ExportContext) -> dict: ...


class Exporter:
    """Do-nothing defaults for :class:`FrameExporter`'s hooks."""

    name = "exporter"

    def particles(self, index: int, frame_meta: dict, sim, context: ExportContext) -> list[dict]:
        return []

    def begin(self, context: ExportContext) -> None:
        pass

    def frame(self, index: int, frame_meta: dict, image, volume, context: ExportContext) -> list[dict]:
        return []

    def end(self, context: ExportContext) -> dict:
        return {}


def _split(option: str, value: Any) -> list[str]:
    if value is None or value == "":
        return []
    items = value if isinstance(value, (list, tuple)) else str(value).split(",")
    names = [str(v).strip().lower() for v in items if str(v).strip()]
    seen = set()
    for name in names:
        if name in seen:
            raise BadInput(f"{option} {value!r}: {name!r} is given twice")
        seen.add(name)
    return names


def parse_formats(value: Any) -> list[str]:
    """``--format png|exr|png,exr`` -> the frame formats, in the order given (default png)."""
    names = _split("--format", value) or ["png"]
    unknown = [n for n in names if n not in FRAME_FORMATS]
    if unknown:
        raise BadInput(f"--format {value!r}: unknown format(s) {', '.join(unknown)}; "
                       f"allowed: {', '.join(FRAME_FORMATS)} (comma-separated, e.g. png,exr)")
    return names


def parse_exports(value: Any) -> list[str]:
    """``--export vdb,ply`` -> the per-frame exports (default none)."""
    names = _split("--export", value)
    if names == ["none"]:
        return []
    unknown = [n for n in names if n not in EXPORTS]
    if unknown:
        raise BadInput(f"--export {value!r}: unknown export(s) {', '.join(unknown)}; "
                       f"allowed: {', '.join(EXPORTS)} (comma-separated, e.g. vdb,ply)")
    return names


def check_available(name: str) -> None:
    """Raise :class:`BadInput` naming the extra to install when ``name``'s library is missing."""
    info = EXPORTERS[name]
    for module in info.requires:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise BadInput(f"{info.option} {name} needs the Python package {module!r}, which is not "
                           f"installed ({exc}); install it with: pip install 'flamecli[{info.extra}]'"
                           ) from None


def make_exporters(names: Sequence[str], **settings: Any) -> list[FrameExporter]:
    """Exporters for ``names`` (keys of :data:`EXPORTERS`), each checked first; ``settings``
    are passed to the exporters that accept them (e.g. ``vdb_compression``)."""
    for name in names:
        if name not in EXPORTERS:
            raise BadInput(f"unknown exporter {name!r}: expected one of {', '.join(EXPORTERS)}")
        check_available(name)
    out = []
    for name in names:
        info = EXPORTERS[name]
        cls = getattr(importlib.import_module(info.module), info.cls)
        exporter = cls.from_settings(settings) if hasattr(cls, "from_settings") else cls()
        if not isinstance(exporter, FrameExporter) or exporter.name != name:
            raise TypeError(f"{info.module}.{info.cls} does not implement FrameExporter as {name!r}")
        out.append(exporter)
    return out


def frame_name(prefix: str, index: int, ext: str) -> str:
    """``frame_00012.exr``-style names: the PNG frames' numbering, another prefix/suffix."""
    return f"{prefix}_{index:05d}.{ext}"
