"""Synthetic volumes and particle clouds for tests and benchmarks (no simulator needed).

The flame-like cloud matches the default flame's statistics (METHOD.md section 9 item 1):
about 1,250 particles, about 1 m wide at the base and 2 m tall, emitted from a disc of
radius 0.5 m on the floor, hottest at the base.  :class:`FakeSimulation` offers the slice
of the ``Simulation`` API the render command reads.
"""
from __future__ import annotations

import numpy as np

from .volume import Volume, volume_from_fields

#: Default-flame parameters the fake simulation reports (thesis table 3.2 and METHOD.md 9.1).
FLAME_PARAMS = {
    "dt": 0.001,
    "domain_size": 10.0,
    "emit_temperature": 1000.0,
    "ambient_temperature": 300.0,
    "burnout_temperature": 650.0,
    "particle_mass": 0.001,
    "rest_density": 1.0,
    "emitter_radius": 0.5,
}
FLAME_SUPPORT_RADIUS = 0.193


def _centres(lo, hi, voxel):
    axes = [lo[a] + (np.arange(int(round((hi[a] - lo[a]) / voxel))) + 0.5) * voxel for a in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    return x, y, z


def hot_sphere(radius: float = 0.5, voxel: float = 0.05, centre=(0.0, 1.0, 0.0),
               density: float = 1.0) -> Volume:
    """A ball of gas: density falls smoothly to 0 at ``radius``; hot (t = 1) at the centre,
    cool (t = 0) at the rim."""
    c = np.asarray(centre, float)
    half = radius * 1.25
    x, y, z = _centres(c - half, c + half, voxel)
    r = np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) / radius
    rho = density * np.clip(1.0 - r ** 2, 0.0, None) ** 2
    t = np.clip(1.0 - r, 0.0, 1.0)
    return volume_from_fields(rho, t, c - half, voxel)


def column(radius: float = 0.25, height: float = 2.0, voxel: float = 0.05, density: float = 1.0) -> Volume:
    """An upright cylinder of gas on the floor, ``y`` in [0, height]: hot (t = 1) at the top,
    cool (t = 0) at the bottom, so the image's top rows take the ramp's hot end."""
    pad = 2 * voxel
    lo = np.array([-radius - pad, 0.0 - pad, -radius - pad])
    hi = np.array([radius + pad, height + pad, radius + pad])
    x, y, z = _centres(lo, hi, voxel)
    r = np.sqrt(x ** 2 + z ** 2) / radius
    inside_y = (y >= 0) & (y <= height)
    rho = density * np.clip(1.0 - r ** 2, 0.0, None) * inside_y
    t = np.clip(y / height, 0.0, 1.0)
    return volume_from_fields(rho, t, lo, voxel)


def flame_cloud(n: int = 1250, seed: int = 0, phase: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 3) and temperatures (n,) of a flame-like column: base disc radius 0.5 m
    on y = 0, about 2.15 m tall, narrowing and rounded at the top, temperature falling
    from T0 = 1000 K at the base to T_min = 650 K at the tip (like the default flame after
    100 steps: splatted density mostly 0.4-1.8 times rest density).  ``phase`` sways it a
    little, for animated sequences."""
    rng = np.random.default_rng(seed)
    s = rng.random(n)  # fraction of the height
    y = 0.06 + 2.15 * s
    radius = 0.5 * (1.0 - 0.25 * s) * np.sqrt(np.clip(1.0 - ((s - 0.8) / 0.2).clip(0.0) ** 2, 0.05, 1.0))
    r = radius * np.sqrt(rng.random(n))
    a = rng.random(n) * 2 * np.pi
    sway = 0.08 * np.sin(2 * np.pi * (s * 1.5 - phase)) * s
    x = np.stack([r * np.cos(a) + sway, y, r * np.sin(a)], axis=1)
    T = 1000.0 - 350.0 * s + rng.normal(0.0, 10.0, n)
    return x, np.clip(T, 650.0, 1000.0)


class _State:
    def __init__(self, x, T):
        self.x, self.T = x, T
        self.rho = np.full(len(T), 0.6)

    @property
    def n(self) -> int:
        return len(self.T)


class _Scene:
    def __init__(self, seed: int):
        self.seed = seed

    def to_preset(self) -> dict:
        return {"name": "synthetic", "description": "flamecli.render.synthetic.FakeSimulation",
                "seed": self.seed, "knobs": {}, "plugins": {}, "params": {}}


class FakeSimulation:
    """A stand-in for ``flamecli.api.Simulation``: a swaying flame-like cloud, 2 ms per step of
    simulated time at ``dt`` (no physics)."""

    def __init__(self, n: int = 1250, seed: int = 0, sway_period_steps: int = 200):
        self.params = dict(FLAME_PARAMS)
        self.h = FLAME_SUPPORT_RADIUS
        self.seed = seed
        self.scene = _Scene(seed)
        self.step_index = 0
        self._n, self._period = n, sway_period_steps
        self._update()

    @property
    def dt(self) -> float:
        return self.params["dt"]

    @property
    def time(self) -> float:
        return self.step_index * self.params["dt"]

    def _update(self) -> None:
        x, T = flame_cloud(self._n, seed=self.seed + self.step_index, phase=self.step_index / self._period)
        self.state = _State(x, T)

    def step(self) -> None:
        self.step_index += 1
        self._update()

    def run(self, n_steps: int, callback=None) -> None:
        """Jump ``n_steps`` ahead (the cloud depends only on the step); ``callback(self)``
        once at the end, as a stand-in for the per-step callback of Simulation.run."""
        if n_steps <= 0:
            return
        self.step_index += int(n_steps) - 1
        self.step()
        if callback is not None:
            callback(self)

    def report(self) -> dict:
        return {"steps": self.step_index, "time": self.time, "particles": self._n,
                "stage_seconds": {}}
