"""Render settings shared by every renderer, declared once as ``render.*`` parameters.

They belong to the picture (what is rendered), not to a renderer (how): the grid, the
opacity scale and the temperature range the ramp spans.  Renderer plugins declare their
own quality knobs (``gl.slices``, ``raymarch.step``).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Mapping

from .params import BadInput, Param, ParamSpace

#: Default voxel edge, as a fraction of the SPH support radius h: the splat (eq. 2.14) is
#: smooth on the scale of h, and h/4 keeps the trilinear field within about 0.3% of a
#: grid twice as fine (measured on the default flame).
VOXELS_PER_SUPPORT_RADIUS = 4

RENDER_PARAMS: tuple[Param, ...] = (
    Param("voxel_size", 0.0, "edge of a render voxel; 0: the SPH support radius / 4 (about "
          "0.048 m for the default flame)", "m", 0.0, 100.0, group="render"),
    Param("margin", 0.1, "empty border added on every side of the render grid, as a fraction "
          "of the flame's extent after the pre-roll (the grid is fixed for the whole sequence)",
          "", 0.0, 4.0, group="render"),
    Param("opacity", 8.0, "extinction per metre of flame gas at rest density: a path of length L "
          "through gas at density rho has alpha 1 - exp(-opacity (rho/rho0) L)", "1/m", 0.0, 1e4,
          group="render"),
    Param("exposure", 2.5, "light multiplier of the emitted colour (not of the opacity): above 1 "
          "the hot core saturates to yellow-white as in a photograph of a flame; 1: the ramp's "
          "colours as they are", "", 0.0, 100.0, group="render"),
    Param("kernel_scale", 1.15, "radius of the kernel that splats each particle into the render "
          "grid, in SPH support radii: above 1 the glow of neighbouring particles merges into one "
          "field (no visible particle lumps), at the price of a softer tip; 1: the SPH kernel "
          "itself (eq. 2.14)", "", 0.25, 4.0, group="render"),
    Param("kernel_neighbours", 12, "adaptive reconstruction kernel: where a particle's splat "
          "(render.kernel_scale support radii) holds fewer than this many particles, it widens "
          "until it holds them (the gas it carries spread thinner, as in SPH visualisation with "
          "adaptive smoothing lengths), so the stretched, sparse gas of a flame's upper half "
          "glows as one faint field instead of a spray of dots; 0: every splat the same size",
          "", 0, 256, kind=int, group="render"),
    Param("kernel_max_scale", 1.5, "the adaptive kernel widens by at most this factor (a lone "
          "particle far from the flame stays a small, faint splat)", "", 1.0, 10.0, group="render"),
    Param("shutter", 0.5, "motion blur: the fraction of each frame's interval the camera's shutter "
          "is open (0.5, a 180-degree shutter, the cinema's default), over which every particle is "
          "drawn along its path, so the fast, stretched gas of the flame's upper half is streaks "
          "and tongues, not dots; 0: instants (no blur)", "", 0.0, 1.0, group="render"),
    Param("t_cool", 0.0, "temperature at the ramp's cool end; 0: the burnout temperature T_min",
          "K", 0.0, 1e5, group="render"),
    Param("visible_temperature", 0.0, "particles hotter than this are what the picture shows "
          "(the particle silhouette of `flame look` draws them); 0: derived from the transfer "
          "function", "K", 0.0, 1e5, group="render"),
    Param("t_hot", 0.0, "temperature at the ramp's hot end; 0: the emission temperature T0",
          "K", 0.0, 1e5, group="render"),
)


def render_space() -> ParamSpace:
    """The ``render.*`` declarations, for merging into the command line's parameter space."""
    return ParamSpace.of(RENDER_PARAMS, prefix="render")


@dataclass(frozen=True)
class RenderSettings:
    voxel_size: float
    margin: float
    opacity: float
    t_cool: float
    t_hot: float
    visible_temperature: float
    exposure: float
    kernel_scale: float
    kernel_neighbours: int
    kernel_max_scale: float
    shutter: float

    def as_dict(self) -> dict:
        return asdict(self)


def resolve_settings(values: Mapping[str, Any], sim_params: Mapping[str, Any],
                     support_radius: float) -> RenderSettings:
    """Resolve ``render.*`` values (prefixed keys; unknown ``render.*`` keys fail) against the
    simulation's parameters: 0 means "derive from the scene" where documented."""
    space = render_space()
    given = {k: v for k, v in values.items() if k.startswith("render.")}
    merged = {**space.defaults(), **space.validate(given)}
    # the field is smooth on the scale of the splat's radius (the support radius times
    # render.kernel_scale): h / 4 of that radius keeps the trilinear field as accurate
    voxel = merged["render.voxel_size"] or support_radius * merged["render.kernel_scale"] / VOXELS_PER_SUPPORT_RADIUS
    t_cool = merged["render.t_cool"] or float(sim_params.get("burnout_temperature", 650.0))
    t_hot = merged["render.t_hot"] or float(sim_params.get("emit_temperature", 1000.0))
    if not t_hot > t_cool:
        raise BadInput(f"render temperature range is empty: render.t_hot = {t_hot:g} K must be above "
                       f"render.t_cool = {t_cool:g} K")
    t_vis = merged["render.visible_temperature"]  # 0: the render derives it from the ramp
    return RenderSettings(float(voxel), float(merged["render.margin"]), float(merged["render.opacity"]),
                          float(t_cool), float(t_hot), float(t_vis),
                          float(merged["render.exposure"]), float(merged["render.kernel_scale"]),
                          int(merged["render.kernel_neighbours"]), float(merged["render.kernel_max_scale"]),
                          float(merged["render.shutter"]))
