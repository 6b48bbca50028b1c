"""The flame solver: one step in the thesis's order (section 2, fig. 2.2), each stage a
function over the struct-of-arrays :class:`~flamecli.sph.state.ParticleState`.

A stage whose parameter switches it off (``vorticity = 0``, ``conductivity = 0``, no floor,
``xsph = 0``, ``pbf_iterations = 0``) is not run at all; ``stages_run`` says which ran.
"""
from __future__ import annotations

import math
import sys
import time
from typing import Any, Callable

import numpy as np

from .sph import cells, fire, jit, pairs, pbf
from .errors import SimulationError, Unstable
from .fire_stages import FireStages
from .sph.kernels import poly6, rest_spacing, support_radius
from .metrics import flame_size
from .plugins import HeatProblem, Registry, registry as default_registry
from .config.scene import Resolved, Scene
from .run_report import RunStats, report
from .sph.state import ParticleState
from .warmup import set_threads, warm_up

STAGES = (
    "emission",  # eqs. 2.1, 2.47-2.48
    "external_force",  # eq. 2.12
    "predict",  # PBF step 1
    "reorder",  # speed only: particles stored in the neighbour search's cell order
    "neighbours",  # plugin
    "density_constraint",  # eqs. 2.33-2.36, floor boundary particles eq. 2.17
    "velocity_update",  # eq. 2.26
    "density",  # eq. 2.2 at the new positions (read by heat, buoyancy and renderers)
    "xsph",  # eq. 2.13
    "vorticity",  # eqs. 2.37-2.38
    "heat",  # eqs. 2.39-2.46 via the thermal plugin
    "cooling",  # Delta_T as a rate
    "surface_cooling",  # beyond the thesis (fire.py): heat loss at the flame's surface
    "entrainment",  # beyond the thesis (fire.py): air drawn in by the plume
    "puffing",  # beyond the thesis (fire.py): vortex rings shed at 1.5 / sqrt(D) Hz
    "curl_noise",  # beyond the thesis (fire.py): divergence-free detail
    "deletion",  # below T_min, outside the side and top walls
)


class Simulation(FireStages):
    """A running flame.  ``Simulation(scene)`` resolves the scene, builds the floor and the
    plugins; ``step()`` advances one time step; ``run(n)`` many.  Read ``state`` (positions
    ``state.x``, velocities ``state.v``, temperatures ``state.T``, densities ``state.rho``),
    ``time``, ``step_index``, ``size()`` and ``report()``."""

    def __init__(self, scene: Scene | Resolved, *, threads: int | None = None,
                 registry: Registry | None = None, warmup: bool = True,
                 dispatch: jit.Dispatch = jit.DEFAULT):
        self.registry = registry or default_registry()
        self.resolved = scene if isinstance(scene, Resolved) else scene.resolve(self.registry)
        self.scene = self.resolved.scene
        self.params = dict(self.resolved.params)
        p = self.params
        self.threads = set_threads(threads)
        self.h = support_radius(p["particle_mass"], p["rest_density"], p["n_max"])
        self.spacing = rest_spacing(p["particle_mass"], p["rest_density"])
        self.dt = p["dt"]
        half = p["domain_size"] / 2
        self.domain_low = np.array([-half, 0.0, -half])
        self.domain_high = np.array([half, p["domain_size"], half])
        self.rng = np.random.Generator(np.random.PCG64(self.scene.seed))
        # observers of the run (--control: the feedback controller, the `control` plugin of
        # kind observer): set up before the floor and the particle store are sized, called
        # after every step, never a stage of it
        self.observers = []
        if self.scene.control:
            self.observers.append(self.registry.create("observer", "control", self.resolved.plugin_settings("control")))
        for observer in self.observers:
            observer.prepare(p, self.scene.knobs)
        self.state = ParticleState(capacity=max(1024, int(p["emission_rate"] * 0.1)))
        self.time = 0.0
        self.step_index = 0
        self._emit_carry = 0.0
        self.stats = RunStats(stage_seconds=dict.fromkeys(STAGES, 0.0))
        self._build_floor()
        names = self.scene.plugins
        self.neighbours = self.registry.create("neighbours", names["neighbours"],
                                               self.resolved.plugin_settings(names["neighbours"]))
        self.thermal = self.registry.create("thermal", names["thermal"],
                                            self.resolved.plugin_settings(names["thermal"]))
        self._use_dispatch(dispatch)
        self.enabled = self._enabled_stages()
        self._pipeline = [(name, getattr(self, f"_{name}")) for name in STAGES if self.enabled[name]]
        self._pts = np.zeros((0, 3))
        self._nbrs = None
        self._pairs = pairs.PairBuffers()  # per-pair kernel weights, reused within a step
        self._distances_step = -1  # the step whose positions the kept pair distances are of
        self._exposure_step, self._exposure_cache = -1, None
        self._rings = None
        self._noise = None
        self.compile_seconds = 0.0
        if warmup:
            self.compile_seconds = warm_up(self)

    # ------------------------------------------------------------------ set-up
    def _build_floor(self) -> None:
        """Floor boundary particles (section 2.2.3): one square lattice layer at the rest
        spacing, centres half a spacing below the floor surface y = 0, covering the emitter
        and a margin of 4 h (decision: the flame never touches the floor farther out, and
        particles there meet the clamp instead; modelling only what the scene needs)."""
        p = self.params
        if not p["floor"]:
            self.boundary = np.zeros((0, 3))
            self.psi = np.zeros(0)
            return
        extent = p["emitter_radius"] + 4.0 * self.h
        m = int(math.ceil(extent / self.spacing))
        ticks = (np.arange(-m, m + 1) * self.spacing)
        gx, gz = np.meshgrid(ticks, ticks, indexing="ij")
        self.boundary = np.stack([gx.ravel(), np.full(gx.size, -0.5 * self.spacing), gz.ravel()], axis=1)
        self.psi = p["rest_density"] * pbf.boundary_volumes(self.boundary, self.h)  # eq. 2.17

    def _use_dispatch(self, dispatch: jit.Dispatch) -> None:
        """Which compilation (serial or parallel) this run's kernels take, by size: the
        simulation's own policy, passed to every kernel call and handed to the plugins that
        take one (a ``dispatch`` attribute)."""
        self.dispatch = dispatch
        for plugin in (self.neighbours, self.thermal):
            if hasattr(plugin, "dispatch"):
                plugin.dispatch = dispatch

    def _enabled_stages(self) -> dict[str, bool]:
        p = self.params
        heat = p["conductivity"] > 0 and self.thermal.name != "none"
        pbf_on = p["pbf_iterations"] > 0 and p["pbf_relaxation"] > 0
        return {
            "emission": p["emission_rate"] > 0,
            "external_force": True,
            "predict": True,
            "reorder": p["reorder_every"] > 0,
            "neighbours": True,
            "density_constraint": pbf_on,
            "velocity_update": True,
            "density": True,
            "xsph": p["xsph"] > 0,
            "vorticity": p["vorticity"] > 0 or any("vorticity" in o.adjusts for o in self.observers),
            "heat": heat,
            "cooling": p["cooling_rate"] > 0,
            "surface_cooling": p["surface_cooling"] > 0,
            "entrainment": p["entrainment"] > 0,
            "puffing": p["puffing"] > 0,
            "curl_noise": p["curl_noise"] > 0,
            "deletion": True,
        }

    @property
    def stages_run(self) -> list[str]:
        return [s for s in STAGES if self.enabled[s]]

    # ------------------------------------------------------------------ the step
    def step(self) -> None:
        """One time step: the enabled stages of :data:`STAGES`, in the thesis's order."""
        st = self.stats
        secs = st.stage_seconds
        clock = time.perf_counter
        start = clock()
        for name, stage in self._pipeline:
            t0 = clock()
            try:
                stage()
            except Unstable as exc:
                raise SimulationError("unstable", str(exc), name, self.step_index + 1) from None
            secs[name] += clock() - t0
        st.wall_seconds += clock() - start
        self.step_index += 1
        self.time = self.step_index * self.dt
        st.steps += 1
        st.particle_steps += self.state.n
        if self.state.n:
            st.t_min = min(st.t_min, float(self.state.T.min()))
            st.t_max = max(st.t_max, float(self.state.T.max()))
            v = self.state.v
            st.cfl_max = max(st.cfl_max, float(np.sqrt(np.einsum("ij,ij->i", v, v).max())) * self.dt / self.h)
        for observer in self.observers:
            observer.observe(self)

    def run(self, steps: int, callback: Callable[["Simulation"], None] | None = None) -> "Simulation":
        for _ in range(int(steps)):
            self.step()
            if callback is not None:
                callback(self)
        return self

    # ------------------------------------------------------------------ stages
    def _emission(self) -> None:
        """eq. 2.1 and 2.47-2.48: particles uniformly at random in the disc of radius R on the
        floor, at T0, faster the closer to the centre: v_y = v0 (1 - 0.5 (r/R)^2) (decision).
        The emission rate is per second; fractional particles carry over between steps."""
        p = self.params
        self._emit_carry += p["emission_rate"] * self.dt
        count = int(self._emit_carry)
        self._emit_carry -= count
        if count == 0:
            return
        R = p["emitter_radius"]
        u = self.rng.random((count, 2))
        if p["emission_pattern"] == "stratified":  # beyond the thesis: one per equal-area ring
            u[:, 0] = (np.arange(count) + 0.5) / count
        r = R * np.sqrt(u[:, 0])
        phi = 2.0 * math.pi * u[:, 1]
        x = np.empty((count, 3))
        x[:, 0] = r * np.cos(phi)
        x[:, 1] = p["emit_height"]
        x[:, 2] = r * np.sin(phi)
        v = np.zeros((count, 3))
        v[:, 1] = p["emit_speed"] * (1.0 - 0.5 * (r / R) ** 2)
        T = p["emit_temperature"]
        if p["core_profile"] > 0:  # beyond the thesis: the luminous core (fire.py)
            T = fire.core_temperature(r / R, T, p["burnout_temperature"], p["core_profile"],
                                      p["core_exponent"])
        self.state.append(x, v, T, p["conductivity"])
        self.stats.emitted += count

    def _external_force(self) -> None:
        p = self.params
        s = self.state
        pbf.external_force(s.v, s.T, s.rho, self.dt, p["gravity"], p["gravity_scale"], p["buoyancy"],
                           p["ambient_temperature"], p["rest_density"], p["buoyancy_density"] == "sph",
                           dispatch=self.dispatch)

    def _predict(self) -> None:
        s = self.state
        n, nb_ = s.n, len(self.boundary)
        if self._pts.shape[0] < n + nb_:
            self._pts = np.zeros((max(n + nb_, 2 * self._pts.shape[0]), 3))
        pts = self._pts[: n + nb_]
        pts[n:] = self.boundary
        pbf.predict(s.x, s.v, self.dt, s.x_prev, pts, dispatch=self.dispatch)
        self._cur_pts = pts

    def _reorder(self) -> None:
        """Every ``reorder_every`` steps, the particles stored in the neighbour search's cell
        order at the predicted positions it is about to search (:func:`~flamecli.sph.cells.cell_order`,
        the grid search's; stable, so the order is deterministic): every pair
        loop then reads its neighbours from a few contiguous runs, and the grid's rows come
        out sorted without sorting.  Only the speed changes, not the method; sums over
        neighbours run in the new index order, so results move by rounding
        (tests/solver/test_cell_order.py bounds it)."""
        s = self.state
        n = s.n
        if self.step_index % self.params["reorder_every"] or n < 2:
            return
        pts = self._cur_pts
        order = cells.cell_order(pts, self.h, n, self.dispatch)  # the same for every neighbour plugin
        s.permute(order, dispatch=self.dispatch, skip=("x_prev",))
        # x_prev and the predicted positions are functions of x and v alone (_predict, just
        # before): predicting again from the permuted x and v gives them permuted, bit for bit,
        # for less than gathering them (docs/speed.md, eighth round)
        pbf.predict(s.x, s.v, self.dt, s.x_prev, pts, dispatch=self.dispatch)

    def _neighbours(self) -> None:
        self._nbrs = self.neighbours.find(self._cur_pts, self.h, self.state.n)

    def _density_constraint(self) -> None:
        """eqs. 2.33-2.36: ``pbf_iterations`` Jacobi iterations on the predicted positions."""
        p = self.params
        n = self.state.n
        pts, nb = self._cur_pts, self._nbrs
        mass, rho0 = p["particle_mass"], p["rest_density"]
        lam, c, dp = np.empty(n), np.empty(n), np.empty((n, 3))
        scorr_w = poly6((0.2 * self.h) ** 2, self.h)  # Macklin's dq = 0.2 h
        w, gs = self._pairs.take(len(nb.indices))  # the lambda pass's weights, reused by the delta pass
        errors = []
        cap = p["pbf_max_correction"] * self.h
        for _ in range(p["pbf_iterations"]):
            pairs.constraint_lambda_pairs(pts, n, nb.offsets, nb.indices, mass, self.psi, self.h, rho0,
                                        p["pbf_epsilon"], self.state.rho, lam, c, p["s_corr"] > 0, w, gs,
                                        dispatch=self.dispatch)
            errors.append(float(np.abs(c).mean()) if n else 0.0)
            pairs.constraint_delta_pairs(pts, n, nb.offsets, nb.indices, mass, self.psi, rho0,
                                       lam, p["pbf_relaxation"], p["s_corr"], scorr_w, w, gs, dp,
                                       dispatch=self.dispatch)
            if cap > 0.0:  # beyond the thesis: a trust region for eq. 2.36's step (decision 19)
                pbf.limit_delta(dp, n, cap, dispatch=self.dispatch)
            pbf.apply_delta(pts, n, dp, dispatch=self.dispatch)
        self.stats.density_error = errors

    def _density(self) -> None:
        """eq. 2.2 at the new positions; where XSPH or vorticity run, also the pairs' kernel
        weights at these positions, which they then read instead of recomputing."""
        nb = self._nbrs
        args = (self._cur_pts, self.state.n, nb.offsets, nb.indices, self.params["particle_mass"],
                self.psi, self.h, self.state.rho)
        self._distances_step = -1
        if self.enabled["heat"]:  # the pairs' distances too, for the heat assembly at these positions
            r = self._pairs.take_distances(len(nb.indices))
            pairs.density_pairs(*args, *self._pairs.take(len(nb.indices)), r, dispatch=self.dispatch)
            self._distances_step = self.step_index
        elif self.enabled["xsph"] or self.enabled["vorticity"]:
            pairs.density_pairs(*args, *self._pairs.take(len(nb.indices)), dispatch=self.dispatch)
        else:
            pbf.density(*args, dispatch=self.dispatch)

    def _velocity_update(self) -> None:
        s = self.state
        pbf.velocity_update(s.x, s.v, self._cur_pts, self.dt, dispatch=self.dispatch)
        if not (pbf.all_finite(s.x) and pbf.all_finite(s.v)):
            raise Unstable("positions or velocities became non-finite")

    def _xsph(self) -> None:
        s = self.state
        nb = self._nbrs
        v_new = np.empty_like(s.v)
        w, _ = self._pairs.take(len(nb.indices))  # from _density, at these positions
        pairs.xsph_pairs(s.v, s.n, nb.offsets, nb.indices, w, self.params["xsph"], v_new, dispatch=self.dispatch)
        s.v[:] = v_new

    def _vorticity(self) -> None:
        """eqs. 2.37-2.38.  Computed from the end-of-step velocities and applied to them: the
        same as applying it with the external force at the start of the next step (nothing
        changes the velocities in between), but with this step's neighbour lists."""
        s = self.state
        nb = self._nbrs
        omega = np.empty((s.n, 3))
        _, gs = self._pairs.take(len(nb.indices))  # from _density, at these positions
        pairs.vorticity_pairs(s.x, s.v, s.n, nb.offsets, nb.indices, gs, omega, dispatch=self.dispatch)
        pairs.confinement_pairs(s.x, s.v, s.n, nb.offsets, nb.indices, gs, omega, self.params["vorticity"], self.dt,
                              dispatch=self.dispatch)
        if not pbf.all_finite(s.v):
            raise Unstable("vorticity confinement made velocities non-finite")

    def _heat(self) -> None:
        from .sph.heat import assemble

        p = self.params
        s = self.state
        if s.n == 0:
            return
        # the density stage's distances: of these positions (only velocities change in between)
        r = (self._pairs.take_distances(len(self._nbrs.indices))
             if self._distances_step == self.step_index else None)
        problem: HeatProblem = assemble(s.x, s.rho, s.k, p["particle_mass"], p["heat_capacity"], self.h,
                                        self.dt, self._nbrs, s.n, T_old=s.T, dispatch=self.dispatch,
                                        r_pairs=r)
        result = self.thermal.solve(problem)
        T = result.T
        self.stats.heat_iterations += result.iterations
        self.stats.last_heat_iterations = result.iterations
        self.stats.last_heat_residual = result.residual
        if (result.iterations >= getattr(self.thermal, "maxiter", math.inf)
                and result.residual > getattr(self.thermal, "rtol", math.inf)):
            if not self.stats.heat_unconverged and not getattr(self, "_warm_clone", False):
                print(f"flamecli: warning: the {self.thermal.name} heat solve stopped at maxiter = "
                      f"{self.thermal.maxiter} with relative residual {result.residual:.3g} above rtol = "
                      f"{self.thermal.rtol:g} (step {self.step_index + 1}; said once)", file=sys.stderr, flush=True)
            self.stats.heat_unconverged += 1
        if result.dt_lambda_max is not None:
            self.stats.dt_lambda_max = result.dt_lambda_max
        if not pbf.all_finite(T):
            raise Unstable("heat diffusion produced non-finite temperatures")
        tol = p["temperature_tolerance"]
        lo, hi = float(T.min()), float(T.max())
        if lo < p["ambient_temperature"] - tol or hi > p["emit_temperature"] + tol:
            raise Unstable(
                f"temperatures left physical bounds: [{lo:.6g}, {hi:.6g}] K is outside "
                f"[T_amb, T0] = [{p['ambient_temperature']:g}, {p['emit_temperature']:g}] K "
                f"+- {tol:g} K"
            )
        s.T[:] = T

    def _cooling(self) -> None:
        self.state.T[:] -= self.params["cooling_rate"] * self.dt

    def _deletion(self) -> None:
        s = self.state
        if s.n == 0:
            return
        cooled = s.T < self.params["burnout_temperature"]
        x = s.x
        outside = ((x[:, 0] < self.domain_low[0]) | (x[:, 0] > self.domain_high[0])
                   | (x[:, 2] < self.domain_low[2]) | (x[:, 2] > self.domain_high[2])
                   | (x[:, 1] > self.domain_high[1]))
        walls = outside & ~cooled
        self.stats.deleted_cooled += int(cooled.sum())
        self.stats.deleted_walls += int(walls.sum())
        if cooled.any() or walls.any():
            s.compact(~(cooled | walls))

    # ------------------------------------------------------------------ read-outs
    def observer(self, name: str):
        """The observer of the run called ``name`` (``control``), or None."""
        return next((o for o in self.observers if o.name == name), None)

    def fluid_neighbour_counts(self) -> np.ndarray:
        """Fluid neighbours of each live particle at the current positions."""
        nb = self.neighbours.find(np.ascontiguousarray(self.state.x), self.h, self.state.n)
        return pbf.fluid_neighbour_counts(nb.offsets, nb.indices, self.state.n)

    def size(self) -> dict[str, float]:
        """The filtered AABB of the live particles (thesis 2.5.1), normalised by the domain."""
        return flame_size(self.state.x, self.fluid_neighbour_counts(), self.params)

    def report(self) -> dict[str, Any]:
        """The run's summary (``flame simulate --json``): :func:`~flamecli.run_report.report`."""
        return report(self)
