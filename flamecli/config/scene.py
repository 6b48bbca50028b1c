"""The scene: every core parameter declared once, the four visual knobs, plugin choices,
and resolution (defaults <- mapper(knobs) <- explicit overrides) into physical values.

Decisions where the thesis is silent (METHOD.md section 9) are made here, each next to
its declaration, and repeated in the README's "Decisions" table.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Mapping

from . import thesis
from .params import BadInput, Param, ParamSpace
from ..plugins import Registry, registry as default_registry
from .thesis import THESIS_DT

#: The four visual parameters: the one list of the knobs' names (everything else imports KNOBS).
KNOB_PARAMS: tuple[Param, ...] = tuple(
    Param(k, d, desc, "", 0.0, 1.0, group="visual")
    for k, d, desc in (
        ("volume", 0.0, "flame size at the base (emitter radius and emission)"),
        ("height", 0.5, "flame height"),
        ("spread", 0.0, "how far the flame's body spreads sideways"),
        ("turbulence", 0.0, "visible disorder (vorticity confinement)"),
    )
)
KNOB_SPACE = ParamSpace.of(KNOB_PARAMS)
KNOBS = tuple(p.name for p in KNOB_PARAMS)

#: the mapped parameters' defaults: the thesis's mapping (eqs. 2.47-2.53) at the knobs' defaults
_THESIS_AT_DEFAULTS = thesis.physical(KNOB_SPACE.defaults())

_g = "geometry"
_f = "fixed"
_m = "mapped"
_s = "solver"
_x = "fire"

CORE_PARAMS: tuple[Param, ...] = (
    # ---- geometry and emission (section 9 item 1: a 10 m domain, as table 3.6 implies)
    Param("domain_size", 10.0, "edge of the cubic domain [-L/2, L/2] x [0, L] x [-L/2, L/2]; "
          "sizes are reported normalised by it", "m", 0.5, 1000.0, group=_g),
    Param("emit_speed", 10.0, "upward speed at the emitter centre; v_y = v0 (1 - 0.5 (r/R)^2) "
          "(decision: the thesis only says faster at the centre)", "m/s", 0.0, 200.0, group=_g),
    Param("emit_height", 0.05, "height above the floor at which particles are emitted "
          "(decision: half the rest spacing)", "m", 0.0, 10.0, group=_g),
    Param("floor", True, "fixed floor boundary particles with Akinci volume (eq. 2.17); off: "
          "the floor is only a non-penetration clamp", kind=bool, group=_g),
    # ---- fixed physical parameters (thesis table 3.2)
    Param("gravity", 9.8, "gravitational acceleration |g|", "m/s^2", 0.0, 100.0, group=_f),
    Param("particle_mass", 0.001, "mass of every particle", "kg", 1e-6, 1.0, group=_f),
    Param("particle_radius", 0.01, "particle radius, used for drawing", "m", 1e-4, 1.0, group=_f),
    Param("heat_capacity", 1.0, "specific heat capacity c", "J/(kg K)", 1e-3, 1e4, group=_f),
    Param("n_max", 30, "neighbours in the support sphere at rest density (sets h)", "", 4, 200,
          kind=int, group=_f),
    Param("rest_density", 1.0, "rest density rho0", "kg/m^3", 1e-3, 1e3, group=_f),
    Param("emit_temperature", 1000.0, "emission temperature T0", "K", 1.0, 1e5, group=_f),
    Param("ambient_temperature", 300.0, "ambient temperature T_amb (buoyancy reference)", "K",
          0.0, 1e5, group=_f),
    Param("burnout_temperature", 650.0, "particles cooler than T_min are deleted (decision: "
          "650 K gives the thesis's flame size; T_amb makes it four times taller)", "K",
          0.0, 1e5, group=_f),
    Param("dt", THESIS_DT, "time step", "s", 1e-5, 0.05, group=_f),
    Param("conductivity", 0.1, "thermal conductivity k of every particle (eq. 2.39), in the "
          "thesis's time (0.01 W/(m K) at time_scale 10); 0 switches heat diffusion off. "
          "Decision: 0.1, not table 3.2's 0.5: at 0.5 the implicit diffusion (dt lambda_max about "
          "0.76 a step) mixes the luminous core into the rim within a few steps and the flame "
          "loses its tip; the `thesis` preset sets 0.5", "W/(m K)", 0.0, 1000.0, group=_f),
    Param("gravity_scale", 1.0, "alpha of eq. 2.12, scales gravity (not given by the thesis; "
          "negligible beside buoyancy)", "", 0.0, 100.0, group=_f),
    Param("time_scale", 10.0, "similarity scale of time (decision): the thesis's flame, whose "
          "eq. 2.12 buoyancy accelerates the gas at about 2,460 m/s^2, runs this many times "
          "slower, so that it rises, lives and flickers at the speed of a real flame of its "
          "size; the defaults and what the mapper derives are converted (rates and speeds "
          "divided by it, accelerations by its square, dt multiplied), so the trajectories and "
          "sizes stay those of the thesis's equations. At 10 the buoyancy 0.33 becomes "
          "0.0033 = 1/T_amb: the Boussinesq g (T - T_amb) / T_amb. Values set explicitly "
          "(--dt, --set, a preset's [params]) are taken as they are, in seconds. 1: the "
          "thesis's time (the `thesis` preset)", "", 0.01, 1000.0, group=_f),
    # ---- mapped from the visual parameters (the mapper sets them; --set overrides win)
    Param("emitter_radius", _THESIS_AT_DEFAULTS["emitter_radius"], "emitter disc radius R (eq. 2.47)", "m",
          0.001, 100.0, group=_m),
    Param("emission_rate", _THESIS_AT_DEFAULTS["emission_rate"], "particles emitted per second (eq. 2.48's n_gene per "
          "0.001 s step)", "1/s", 0.0, 1e8, group=_m),
    Param("buoyancy", _THESIS_AT_DEFAULTS["buoyancy"], "beta of eq. 2.12, scales buoyancy", "", 0.0, 100.0, group=_m),
    Param("cooling_rate", _THESIS_AT_DEFAULTS["cooling_rate"], "cooling per second (eq. 2.53's Delta_T per 0.001 s step)",
          "K/s", 0.0, 1e8, group=_m),
    Param("vorticity", 0.0, "eps_vort of eq. 2.38 (confinement strength; 0 switches it off)",
          "", 0.0, 10.0, group=_m),
    # ---- beyond the thesis: what the ambient air does to a real flame (flamecli/sph/fire.py);
    # each stage is off at 0, and the `thesis` preset switches every one off
    Param("emission_pattern", "stratified", "where in the disc each step's particles are born: "
          "'random' (uniform, the thesis) or 'stratified' (one particle on the middle circle of "
          "each of the step's equal-area rings of the disc, at a random angle: the same uniform "
          "density, without the gaps and clumps of independent draws that make a small flame's "
          "tip jitter; decision)", choices=("random", "stratified"), group=_x),
    Param("core_profile", 0.9, "luminous-core profile of the emission temperature: T = T0 - c "
          "(T0 - T_min) (r/R)^2, hottest at the centre of the emitter and cooler towards its rim, "
          "so the rim's gas burns out lower and the flame narrows to a tip (decision, FIRE.md: a "
          "flame's soot core; the thesis emits at T0 everywhere); 0: off", "", 0.0, 0.99, group=_x),
    Param("core_exponent", 2.0, "p of the luminous core's profile T0 - c (T0 - T_min) (r/R)^p: "
          "2 a dome-shaped top, 1 a cone", "", 0.25, 8.0, group=_x),
    Param("surface_cooling", 0.0, "heat loss to the air at the flame's surface: dT/dt = -k_s e' "
          "(T - T_amb), e' the particle's exposure (its density deficit against the flame's "
          "90th percentile) above surface_cooling_onset; a turbulent flame's loose pockets burn "
          "out (at onset 0 the edges and the top too, so the flame narrows); the mapper sets it from "
          "turbulence (surface_cooling_gain); 0: off", "1/s", 0.0, 1e4, group=_x),
    Param("surface_cooling_onset", 0.5, "the exposure below which the surface loses no heat "
          "(the loss follows clip((e - onset) / (1 - onset), 0, 1)): a flat surface is about 0.5 "
          "exposed, a loose pocket or a thin tongue more, so at 0.5 the pockets burn out and the "
          "body keeps its size; 0: every exposed particle (docs/look.md, decision 21)", "", 0.0, 0.95,
          group=_x),
    Param("surface_cooling_gain", 300.0, "surface cooling at turbulence 1, in the thesis's time "
          "(30 per second at time_scale 10): turbulent mixing at the surface, which sets in "
          "with the flame's transition to turbulence (the mapper sets surface_cooling = "
          "clip(2 turbulence - 1, 0, 1) x this: none up to turbulence 0.5; docs/look.md, "
          "decision 21)", "1/s", 0.0, 1e5, group=_x),
    Param("entrainment", 0.1, "alpha of the air the rising plume entrains (Morton, Taylor & "
          "Turner 1956: about 0.1): exposed gas is carried inwards at alpha v_y e; "
          "0: off", "", 0.0, 2.0, group=_x),
    Param("entrainment_axial", 0.5, "share of the entrained inflow directed at the flame's axis "
          "(MTT's radial inflow: a calm flame), the rest towards the nearest gas (a thinner, "
          "pointed tip, but its sparse gas clumps and flickers); docs/look.md, decision 16; "
          "the calibrated mapper keeps it up to turbulence 0.5 and moves it to "
          "entrainment_axial_turbulent at 1", "", 0.0, 1.0, group=_x),
    Param("entrainment_axial_turbulent", 1.0, "the entrained inflow's share towards the axis at "
          "turbulence 1: a turbulent plume engulfs the air in large eddies that flow in "
          "radially, and the pull towards the nearest gas gathers its loose pockets into round "
          "clumps (the calibrated mapper sets entrainment_axial from its own value at turbulence "
          "0.5 to this at 1, linearly, as surface_cooling; an explicit entrainment_axial wins; "
          "docs/look.md, decision 23)", "", 0.0, 1.0, group=_x),
    Param("puffing", 0.0, "circulation of the vortex rings shed at f = 0.48 sqrt(g / D) "
          "(Cetegen & Ahmed 1993), in units of sqrt(g D) D; the mapper sets it from turbulence "
          "(puffing_gain); 0: off", "", 0.0, 10.0, group=_x),
    Param("puffing_gain", 3.5, "puffing at turbulence 1 (the mapper sets puffing = turbulence^2 "
          "x this)", "", 0.0, 10.0, group=_x),
    Param("curl_noise", 0.0, "RMS speed of the divergence-free curl noise (Bridson et al. "
          "2007), in units of sqrt(g D); the mapper sets it from turbulence (curl_noise_gain); "
          "0: off", "", 0.0, 10.0, group=_x),
    Param("curl_noise_gain", 0.4, "curl noise at turbulence 1 (the mapper sets curl_noise = "
          "turbulence x this)", "", 0.0, 10.0, group=_x),
    Param("curl_noise_scale", 0.5, "wavelength of the curl noise, as a fraction of the emitter "
          "diameter D", "", 0.01, 100.0, group=_x),
    # ---- solver settings
    Param("pbf_iterations", 3, "density-constraint iterations per step (decision: 3)", "", 0, 100,
          kind=int, group=_s),
    Param("pbf_relaxation", 0.001, "relaxation factor on the mass-consistent PBF correction "
          "(eqs. 2.33-2.36). 0.001 (= m in kg) is the thesis-literal unit-mass form; 1 is "
          "mass-consistent PBF (holds rho0: a liquid-like blob; Jacobi iterations decrease the "
          "density error monotonically up to 0.5 and overshoot at free surfaces above)", "", 0.0, 1.0, group=_s),
    Param("pbf_max_correction", 0.1, "largest position correction of one constraint iteration, "
          "as a fraction of the support radius h (beyond the thesis: eq. 2.35's step diverges "
          "where a particle's neighbours lie at the edge of its support; docs/look.md, "
          "decision 19); 0: off", "", 0.0, 10.0, group=_s),
    Param("pbf_epsilon", 1e-6, "eps of eq. 2.35 (constraint force mixing)", "", 0.0, 1e6,
          group=_s),
    Param("s_corr", 0.0, "Macklin's tensile-instability correction k (not in the thesis; "
          "decision: off; 1e-4 is harmless, 0.1 throws particles out)", "", 0.0, 1.0, group=_s),
    Param("xsph", 1e-4, "eps_visc of eq. 2.13, XSPH velocity smoothing (thesis-literal form "
          "without m/rho); 0 switches it off", "", 0.0, 0.01, group=_s),
    Param("buoyancy_density", "rest", "density that divides the buoyancy force of eq. 2.12: "
          "'rest' (rho0, decision) or 'sph' (the particle's SPH density)", choices=("rest", "sph"),
          group=_s),
    Param("resolution", 1.0, "particle-count multiplier F for the speed/quality trade: the "
          "particle mass / F, the emission rate x F, the spacing, support radius, particle "
          "radius and emission height x F^(-1/3) (n_max neighbours are kept), so the flame keeps "
          "its physical size and look, only finer. Every other parameter is given at F = 1 and "
          "means the same flame at any F: the mass-dependent thesis-literal forms (XSPH and "
          "vorticity without m/rho, whose sums over neighbours grow as 1/m) are divided by F, "
          "the time step follows h (F^(-1/3), the same CFL number), and what acts once a step "
          "(XSPH, the PBF relaxation) follows dt, so every rate stays per second (docs/look.md). "
          "Values set explicitly are at F = 1 too, and converted", "", 0.125,
          64.0, group=_s),
    Param("reorder_every", 1, "every this many steps the particles are stored in the neighbour "
          "search's cell order so that neighbours sit close in memory (speed only, results move "
          "by rounding; 0: never)", "steps", 0, 100000,
          kind=int, group=_s),
    Param("temperature_tolerance", 0.5, "a heat step that leaves [T_amb, T0] by more than this "
          "stops the run as unstable", "K", 0.0, 1e4, group=_s),
)


#: How each time-dependent parameter converts under ``time_scale`` s (value x s^power):
#: a pure change of the time unit, under which the equations of chapter 2 give the same
#: trajectories (PBF, XSPH and the heat solve act per step; a step is s times longer).
TIME_POWERS = {
    "dt": 1,
    "emit_speed": -1,
    "emission_rate": -1,
    "cooling_rate": -1,
    "conductivity": -1,  # eq. 2.39: dT/dt ~ k, so the same diffusion per step
    "vorticity": -1,  # eq. 2.38: eps_vort (N x omega), omega ~ 1/s, applied as an acceleration
    "buoyancy": -2,  # eq. 2.12: an acceleration
    "gravity_scale": -2,
    "surface_cooling": -1,  # a rate (1/s), as cooling_rate
    "surface_cooling_gain": -1,
}


def _scaled(values: Mapping[str, Any], powers: Mapping[str, float], factor: float,
            inverse: bool) -> dict[str, Any]:
    """``values`` with every key of ``powers`` multiplied by ``factor ** power`` (or divided,
    ``inverse``); the others as they are."""
    out = dict(values)
    if factor == 1.0:
        return out
    for key, power in powers.items():
        if key in out and not isinstance(out[key], bool):
            out[key] = out[key] * factor ** (-power if inverse else power)
    return out


def to_time_scale(values: Mapping[str, Any], scale: float, inverse: bool = False) -> dict[str, Any]:
    """``values`` with every key of :data:`TIME_POWERS` converted from the thesis's time to
    ``scale`` (or back, ``inverse``)."""
    return _scaled(values, TIME_POWERS, scale, inverse)


#: How each per-particle parameter converts under ``resolution`` F (value x F^power): with
#: the mass m / F and n_max neighbours kept, h ~ m^(1/3) follows, and the time step follows
#: h (dt ~ F^(-1/3)) so that the gas moves the same fraction of h a step (the CFL number;
#: at resolution 1, 4 and 8 the steady flame's max |v| dt / h is 0.39, 0.38 and 0.39).
#: What acts once a step then keeps its rate per second: the thesis-literal sums over
#: neighbours without m/rho (XSPH, eq. 2.13; vorticity, eq. 2.37) approximate rho/m times
#: their continuum value, so their coefficients take m's power, and XSPH and the PBF
#: relaxation (a fraction of the density error a step) take dt's as well (the vorticity
#: is applied as an acceleration, times dt already).
RESOLUTION_POWERS = {
    "particle_mass": -1.0,
    "emission_rate": 1.0,
    "particle_radius": -1.0 / 3.0,
    "emit_height": -1.0 / 3.0,
    "dt": -1.0 / 3.0,
    "xsph": -4.0 / 3.0,  # eq. 2.13: sum_j (v_j - v_i) W ~ (rho / m) (mean - v_i), once a step
    "vorticity": -1.0,  # eq. 2.37: omega ~ (rho / m) curl v
    "pbf_relaxation": -1.0 / 3.0,  # eqs. 2.33-2.36: once a step (times the iterations)
}


#: The parameters that act once a step, and the power of dt that keeps their effect per
#: second under an explicit dt (docs/look.md, decision 20): the PBF correction (eqs.
#: 2.33-2.36) is a displacement a step that eq. 2.26 keeps as a velocity, an acceleration
#: ``relaxation x step / dt^2``; XSPH (eq. 2.13) removes a fraction of the velocity
#: differences a step, a rate ``xsph / dt``.
PER_STEP_POWERS = {"pbf_relaxation": 2.0, "xsph": 1.0}


def to_resolution(values: Mapping[str, Any], factor: float, inverse: bool = False) -> dict[str, Any]:
    """``values`` with every key of :data:`RESOLUTION_POWERS` converted from resolution 1 to
    ``factor`` (or back, ``inverse``)."""
    return _scaled(values, RESOLUTION_POWERS, factor, inverse)


def to_scene_units(values: Mapping[str, Any], params: Mapping[str, Any], inverse: bool = False) -> dict[str, Any]:
    """``values`` from the thesis's time at resolution 1 (the units of the mapper, the
    calibration and the controller) to those of the scene ``params`` (or back, ``inverse``)."""
    scale = float(params.get("time_scale", 1.0))
    factor = float(params.get("resolution", 1.0))
    if inverse:
        return to_time_scale(to_resolution(values, factor, inverse=True), scale, inverse=True)
    return to_resolution(to_time_scale(values, scale), factor)


def core_space() -> ParamSpace:
    return ParamSpace.of(CORE_PARAMS)


PLUGIN_DEFAULTS = {"mapper": "calibrated", "thermal": "cg", "neighbours": "grid", "renderer": "auto"}


@dataclass(frozen=True)
class Scene:
    """What a user asks for: knobs, explicit parameter overrides, plugin choices, seed.

    ``overrides`` hold any declared key (core or ``PLUGIN.KEY``); they win over values the
    mapper derives from the knobs.
    """

    name: str = "custom"
    description: str = ""
    knobs: Mapping[str, float] = field(default_factory=lambda: KNOB_SPACE.defaults())
    overrides: Mapping[str, Any] = field(default_factory=dict)
    plugins: Mapping[str, str] = field(default_factory=lambda: dict(PLUGIN_DEFAULTS))
    seed: int = 0
    control: bool = False  # closed-loop control of the shape towards the knobs' targets
    ramp: Any = None  # colour ramp for rendering: a name, a PNG path or [t, r, g, b] stops

    def with_changes(self, *, knobs=None, overrides=None, plugins=None, seed=None, name=None,
                     control=None, ramp=None) -> "Scene":
        return replace(
            self,
            name=self.name if name is None else name,
            control=self.control if control is None else bool(control),
            ramp=self.ramp if ramp is None else ramp,
            knobs={**self.knobs, **KNOB_SPACE.validate(knobs or {})},
            overrides={**self.overrides, **(overrides or {})},
            plugins={**self.plugins, **{k: v for k, v in (plugins or {}).items() if v}},
            seed=self.seed if seed is None else int(seed),
        )

    def resolve(self, reg: Registry | None = None) -> "Resolved":
        return resolve(self, reg)

    def to_preset(self) -> dict[str, Any]:
        """A dict that :func:`flamecli.config.presets.preset_from_dict` loads back to this scene."""
        return {
            "name": self.name,
            "description": self.description,
            "seed": self.seed,
            "control": self.control,
            **({"ramp": self.ramp} if self.ramp is not None else {}),
            "knobs": dict(self.knobs),
            "plugins": dict(self.plugins),
            "params": dict(self.overrides),
        }


@dataclass(frozen=True)
class Resolved:
    """Every parameter's value for a run (core and plugin keys), and where each came from."""

    scene: Scene
    params: Mapping[str, Any]
    source: Mapping[str, str]  # "default" | "mapper" | "override"
    warnings: tuple[str, ...] = ()  # e.g. a calibration fitted for other solver settings

    def __getitem__(self, key: str) -> Any:
        return self.params[key]

    def plugin_settings(self, plugin: str) -> dict[str, Any]:
        prefix = plugin + "."
        return {k[len(prefix):]: v for k, v in self.params.items() if k.startswith(prefix)}


def full_space(reg: Registry) -> ParamSpace:
    from .render import render_space

    return core_space().merge(reg.param_space()).merge(render_space())


def resolve(scene: Scene, reg: Registry | None = None) -> Resolved:
    reg = reg or default_registry()
    for kind in ("mapper", "thermal", "neighbours"):
        reg.get(kind, scene.plugins.get(kind, PLUGIN_DEFAULTS[kind]))  # unknown names fail here
    space = full_space(reg)
    knobs = KNOB_SPACE.validate({**KNOB_SPACE.defaults(), **scene.knobs})
    overrides = space.validate(scene.overrides)
    values = space.defaults()
    source = {k: "default" for k in values}
    mapper_name = scene.plugins.get("mapper", PLUGIN_DEFAULTS["mapper"])
    mapper_cls = reg.get("mapper", mapper_name).cls
    mapper = mapper_cls(**{p.name: overrides.get(f"{mapper_name}.{p.name}", p.default)
                           for p in mapper_cls.params})
    # the mapper works in the thesis's time (its calibration was measured there); explicit
    # values are in seconds, so they are converted to the thesis's time for it, and the
    # defaults and the mapper's results are converted to the scene's time scale after it
    scale = float(overrides.get("time_scale", values["time_scale"]))
    fixed = {**values, **to_time_scale(overrides, scale, inverse=True)}
    for key, value in mapper.physical(knobs, fixed).items():
        values[key] = space[key].coerce(value)
        source[key] = "mapper"
    for key, value in to_time_scale({k: values[k] for k in TIME_POWERS}, scale).items():
        values[key] = space[key].coerce(value)
    nominal_dt = values["dt"]
    for key, value in overrides.items():
        values[key] = value
        source[key] = "override"
    # the stages that act once a step keep their effect per second under an explicit dt
    # (docs/look.md, decision 20), as they do under the resolution's dt (RESOLUTION_POWERS)
    for key, power in PER_STEP_POWERS.items():
        if key not in overrides:
            values[key] = values[key] * (values["dt"] / nominal_dt) ** power
    # every value so far is at resolution 1 (explicit ones too): the particles' scale last
    # (the declared ranges hold for the values as given, at resolution 1: a rate at its
    # maximum times F is still that flame; limits.py bounds what a run may cost)
    for key, value in to_resolution({k: values[k] for k in RESOLUTION_POWERS}, float(values["resolution"])).items():
        values[key] = value
    _check_consistency(values)
    return Resolved(replace(scene, knobs=knobs), values, source, tuple(getattr(mapper, "warnings", ())))


def _check_consistency(p: Mapping[str, Any]) -> None:
    if not p["ambient_temperature"] < p["emit_temperature"]:
        raise BadInput(
            f"parameter 'ambient_temperature' = {p['ambient_temperature']} must be below "
            f"'emit_temperature' = {p['emit_temperature']}"
        )
    if not p["burnout_temperature"] < p["emit_temperature"]:
        raise BadInput(
            f"parameter 'burnout_temperature' = {p['burnout_temperature']} must be below "
            f"'emit_temperature' = {p['emit_temperature']} (particles would burn out at birth)"
        )
    if p["emitter_radius"] >= p["domain_size"] / 2:
        raise BadInput(
            f"parameter 'emitter_radius' = {p['emitter_radius']:g} m must be smaller than half "
            f"the domain ('domain_size' = {p['domain_size']:g} m)"
        )
