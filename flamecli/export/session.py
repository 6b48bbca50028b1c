"""The exporters of one render, as :func:`flamecli.render.run.run_render` drives them.

``ExportSession.from_options`` parses ``--format``, ``--export`` and ``--motion-vectors`` and
checks every library before the simulation starts; ``begin`` once the grid and camera are
fitted; ``frame`` after each rendered frame (the float image, before the 8-bit conversion);
``end`` after the last, returning the manifest's ``exports`` section.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..config.params import BadInput
from . import EXPORTERS, ExportContext, FrameExporter, frame_name, make_exporters, parse_exports, parse_formats


def _channels(value: Any) -> tuple[str, ...]:
    if value is None or value == "":
        return ()
    items = value.split(",") if isinstance(value, str) else value
    return tuple(str(v).strip() for v in items if str(v).strip())


@dataclass
class ExportSession:
    formats: list[str]
    exports: list[str]
    motion_vectors: bool
    exporters: list[FrameExporter] = field(default_factory=list)

    @classmethod
    def from_options(cls, formats: Any = None, exports: Any = None, motion_vectors: bool = False, *,
                     flipbook: Any = None, preview: Any = None, vdb_compression: str = "zip",
                     vdb_velocity: bool = True, exr_channels: Any = ()) -> "ExportSession":
        fmts = parse_formats(formats)
        exps = parse_exports(exports)
        if motion_vectors and not flipbook:
            raise BadInput("--motion-vectors needs --flipbook COLSxROWS: the vectors are a second sheet "
                           "of the flipbook's layout")
        if "png" not in fmts and (flipbook or preview):
            what = " and ".join(o for o, v in (("--flipbook", flipbook), ("--preview", preview)) if v)
            raise BadInput(f"{what} are made from the PNG frames: add png to --format "
                           f"(e.g. --format png,exr)")
        if _channels(exr_channels) and "exr" not in fmts:
            raise BadInput(f"EXR channels {', '.join(_channels(exr_channels))} need exr frames: "
                           f"--format exr (or png,exr)")
        names = [n for n in fmts if n != "png"] + exps + (["motion"] if motion_vectors else [])
        return cls(fmts, exps, bool(motion_vectors),
                   make_exporters(names, vdb_compression=vdb_compression, vdb_velocity=vdb_velocity,
                                  exr_channels=_channels(exr_channels)))

    @property
    def png(self) -> bool:
        return "png" in self.formats

    @property
    def active(self) -> bool:
        return bool(self.exporters)

    def start(self, out, n_frames: int, flipbook: tuple[int, int] | None) -> ExportContext:
        """Before the simulation pass: the folder, frame count and sheet layout."""
        self.context = ExportContext(out=out, n_frames=int(n_frames), flipbook=flipbook)
        return self.context

    def particles(self, index: int, frame_meta: dict, sim) -> list[dict]:
        """Right after frame ``index`` was simulated (``sim`` holds its particles).  Gives the
        frame's manifest entry its ``files`` list (the PNG first, where there is one) and, when
        no PNG is written, makes ``file`` the frame's EXR."""
        entries: list[dict] = []
        if self.png:
            entries.append({"file": frame_meta["file"], "format": "png", "channels": ["R", "G", "B", "A"],
                            "colour": "8-bit sRGB, straight alpha"})
        else:
            frame_meta["file"] = frame_name("frame", index, "exr")
        for exporter in self.exporters:
            entries += exporter.particles(index, frame_meta, sim, self.context)
        frame_meta["files"] = entries
        return entries

    def begin(self, *, grid, camera, size, settings, transfer, engine, frames: list[dict]) -> None:
        """Once the grid and camera are fitted, before the render pass."""
        ctx = self.context
        ctx.grid, ctx.camera, ctx.size = grid, camera, tuple(size)
        ctx.settings, ctx.transfer, ctx.engine, ctx.frames = settings, transfer, engine, frames
        for exporter in self.exporters:
            exporter.begin(ctx)

    def frame(self, index: int, frame_meta: dict, image, volume) -> list[dict]:
        """After frame ``index`` was rendered: ``image`` is the renderer's float RGBA.  The
        entries are added to the frame's ``files``."""
        entries: list[dict] = []
        for exporter in self.exporters:
            entries += exporter.frame(index, frame_meta, image, volume, self.context)
        frame_meta.setdefault("files", []).extend(entries)
        return entries

    def end(self) -> dict:
        """The manifest's ``exports`` section (the motion vectors' part also goes to
        flipbook.json)."""
        return {"formats": self.formats, "exports": self.exports, "motion_vectors": self.motion_vectors,
                **{e.name: e.end(self.context) for e in self.exporters},
                "descriptions": {e.name: EXPORTERS[e.name].description for e in self.exporters}}
