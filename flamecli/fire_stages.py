"""The stages beyond the thesis (:mod:`flamecli.sph.fire`: surface cooling, entrainment,
puffing, curl noise), as the stages of :class:`~flamecli.solver.Simulation` that call them.
Each reads the step's state, parameters and neighbour lists from the simulation it is a
stage of, exactly as the thesis's stages in :mod:`flamecli.solver` do."""
from __future__ import annotations

import math

import numpy as np

from .sph import fire


class FireStages:
    """Mixed into :class:`~flamecli.solver.Simulation`: one method a stage, named ``_<stage>``."""

    def _exposure(self) -> np.ndarray:
        if self._exposure_step != self.step_index:
            n = self.state.n
            self._exposure_cache = fire.exposure(self.state.rho, self._nbrs.offsets[:n + 1], self._nbrs.indices)
            self._exposure_step = self.step_index
        return self._exposure_cache

    def _surface_cooling(self) -> None:
        p = self.params
        fire.surface_cooling(self.state.T, self._exposure(), p["surface_cooling"], p["ambient_temperature"],
                             self.dt, p["surface_cooling_onset"])

    def _entrainment(self) -> None:
        s = self.state
        nb = self._nbrs
        share = self.params["entrainment_axial"]
        axial = fire.axial_normals(s.x, self.h) if share > 0.0 else None  # u_r ~ -r within h of the axis
        local = None
        if share < 1.0:
            local = np.empty((s.n, 3))
            fire.inward_normals(s.x, s.n, nb.offsets, nb.indices, self.h, local, dispatch=self.dispatch)
        normals = fire.entrainment_directions(local, axial, share)
        s.x[:] += self.dt * fire.entrainment_velocity(s.v, self._exposure(), normals, self.params["entrainment"])

    def _carry(self, u: np.ndarray) -> None:
        """The gas carried by the ambient flow ``u`` for a step, stopped at the floor y = 0 as
        every other displacement is (``pbf.predict``, ``pbf.apply_delta``): near the emitter a
        ring's downflow outside it, tilted towards the floor, would carry gas through it."""
        x = self.state.x
        x += self.dt * u
        np.maximum(x[:, 1], 0.0, out=x[:, 1])

    def _flow_rng(self, salt: int) -> np.random.Generator:
        # streams of their own: switching a stage on leaves the emitter's draws unchanged
        return np.random.Generator(np.random.PCG64([self.scene.seed, salt]))

    def _puffing(self) -> None:
        p = self.params
        if self._rings is None:
            self._rings = fire.Puffing(p["puffing"], p["emitter_radius"], p["gravity"], p["emit_height"],
                                       self._flow_rng(1))
        self._carry(self._rings.velocity(self.state.x, self.time))

    def _curl_noise(self) -> None:
        p = self.params
        if self._noise is None:
            D = 2.0 * p["emitter_radius"]
            speed = math.sqrt(p["gravity"] * D)
            self._noise = fire.CurlNoise(p["curl_noise"] * speed, p["curl_noise_scale"] * D, speed,
                                         self._flow_rng(2))
        self._carry(self._noise.velocity(self.state.x, self.time))
