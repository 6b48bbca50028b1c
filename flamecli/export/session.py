"""The exporters of one render, as :func:`flamecli.render.cli.run_render` drives them.

``ExportSession.from_options`` parses ``--format``, ``--export`` and ``--motion-vectors`` and
checks every library before the simulation starts; ``begin`` once the grid and camera are
fitted; ``frame`` after each rendered frame (the float image, before the 8-bit conversion);
``end`` after the last, returning the manifest's ``exports`` section.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..params import BadInput
from . import EXPORTERS, ExportContext, FrameExporter, make_exporters, parse_exports, parse_formats


@dataclass
class ExportSession:
    formats: list[str]
    exports: list[str]
    motion_vectors: bool
    exporters: list[FrameExporter] = field(default_factory=list)

    @classmethod
    def from_options(cls, formats: Any = None, exports: Any = None, motion_vectors: bool = False, *,
                     flipbook: Any = None, preview: Any = None, vdb_compression: str = "zip") -> "ExportSession":
        fmts = parse_formats(formats)
        exps = parse_exports(exports)
        if motion_vectors and not flipbook:
            raise BadInput("--motion-vectors needs --flipbook COLSxROWS: the vectors are a second sheet "
                           "of the flipbook's layout")
        if "png" not in fmts and (flipbook or preview):
            what = " and ".join(o for o, v in (("--flipbook", flipbook), ("--preview", preview)) if v)
            raise BadInput(f"{what} are made from the PNG frames: add png to --format "
                           f"(e.g. --format png,exr)")
        names = [n for n in fmts if n != "png"] + exps + (["motion"] if motion_vectors else [])
        return cls(fmts, exps, bool(motion_vectors), make_exporters(names, vdb_compression=vdb_compression))

    @property
    def png(self) -> bool:
        return "png" in self.formats

    @property
    def active(self) -> bool:
        return bool(self.exporters)

    def begin(self, context: ExportContext) -> None:
        for exporter in self.exporters:
            exporter.begin(context)

    def frame(self, index: int, frame_meta: dict, image, volume, sim) -> list[dict]:
        entries: list[dict] = []
        for exporter in self.exporters:
            entries += exporter.frame(index, frame_meta, image, volume, sim)
        return entries

    def end(self) -> dict:
        return {"formats": self.formats, "exports": self.exports, "motion_vectors": self.motion_vectors,
                **{e.name: e.end() for e in self.exporters},
                "descriptions": {e.name: EXPORTERS[e.name].description for e in self.exporters}}
