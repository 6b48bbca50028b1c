"""Rendering (thesis section 2.6): particles -> voxel volume -> colour ramp -> picture.

Texture-based volume rendering after Cabral, Cam and Foran (1994), as the thesis does it:
particles are splatted into a fixed voxel grid (:mod:`.volume`), coloured through a flame
colour ramp with an opacity that follows density (:mod:`.colour`), and composited with the
emission-absorption model by one of two interchangeable renderer plugins that draw the same
picture: ``gl`` (view-aligned slices through a 3D texture, headless OpenGL) and
``raymarch`` (numba ray marcher).  ``auto`` picks gl where a context can be created.

Nothing here imports OpenGL or compiles a kernel at import time.
"""
from .camera import Camera, View, fit_camera
from .colour import Ramp, Transfer, blackbody_ramp, parse_ramp, ramp_from_png, ramp_from_stops, thesis_ramp, to_srgb8
from ..config.render import RENDER_PARAMS, RenderSettings, render_space, resolve_settings
from .volume import Volume, VolumeGrid, splat_particles, volume_from_fields

__all__ = [
    "Camera", "View", "fit_camera",
    "Ramp", "Transfer", "blackbody_ramp", "thesis_ramp", "ramp_from_stops", "ramp_from_png", "parse_ramp", "to_srgb8",
    "RENDER_PARAMS", "RenderSettings", "render_space", "resolve_settings",
    "Volume", "VolumeGrid", "splat_particles", "volume_from_fields",
]
