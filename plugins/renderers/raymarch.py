"""``raymarch`` renderer: emission-absorption ray marching on the CPU with numba.

The same picture as the ``gl`` slicer (thesis section 2.6's texture-based volume rendering,
Cabral 1994) computed per ray: same camera, same trilinear field, same transfer function,
same linear-space compositing (:mod:`flamecli.render.raymarch` has the details).  Needs no
OpenGL, is deterministic, and parallel over pixel rows.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from flamecli.config.params import Param


class RaymarchRenderer:
    """CPU ray marcher (numba); the reference renderer and the fallback where GL is absent."""

    name = "raymarch"
    version = "1"
    params = (
        # 2 voxels (was 1): on the default preset's standard render every look metric moved by
        # under 2% (flicker 1.1%, the most) for 1.2x less marching (docs/speed.md)
        Param("step", 2.0, "sample spacing along each ray, in voxels (smaller: closer to the "
              "exact integral, slower)", "voxels", 0.01, 16.0, group="raymarch"),
    )

    def __init__(self, step: float = 2.0, **_ignored: Any) -> None:
        self.step = float(step)

    def check(self) -> dict:
        """Nothing to set up beyond numba (always available): :attr:`info`, ``software`` true
        (it runs on the CPU)."""
        return {**self.info, "software": True}

    @property
    def info(self) -> dict:
        import numba

        return {"numba": numba.__version__, "threads": numba.get_num_threads()}

    def render(self, volume, camera, transfer, size: tuple[int, int]) -> np.ndarray:
        """Premultiplied linear RGBA float32 (height, width, 4), row 0 at the top."""
        from flamecli.render.raymarch import raymarch

        return raymarch(volume, camera.view((int(size[0]), int(size[1]))), transfer, self.step)

    def close(self) -> None:
        pass
