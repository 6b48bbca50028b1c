"""The one camera model both renderers share: a perspective pin-hole looking at a target.

The camera sits at ``distance`` from ``target``, raised by ``elevation`` degrees above the
horizontal plane and turned by ``azimuth`` degrees about the vertical (y) axis.  Azimuth 0
looks along -z, so +x is to the right of the image and +y (up in the simulation) is up in the
image; positive azimuth swings the camera towards +x, positive elevation looks down.  ``fov``
is the *vertical* field of view; the horizontal one follows from the image's aspect ratio.

Pixel ``(row, col)`` (row 0 at the top) is sampled through its centre:
``ndc_x = 2 (col + 0.5) / W - 1``, ``ndc_y = 1 - 2 (row + 0.5) / H``, ray direction
``forward + ndc_x tan(fov_x / 2) right + ndc_y tan(fov / 2) up``.  The GL renderer's
projection matrix is built from the same numbers, so both renderers shoot the same rays.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from ..config.params import BadInput

#: Fraction of the image the fitted flame fills on its tighter axis.
FIT_FILL = 0.9


@dataclass(frozen=True)
class Camera:
    """A camera as a user states it; ``distance`` and ``target`` may be left to :func:`fit_camera`."""

    distance: float | None = None  # m; None: fit the flame into the picture
    elevation: float = 10.0  # degrees above the horizontal
    azimuth: float = 0.0  # degrees about +y; 0 looks along -z
    fov: float = 30.0  # vertical field of view, degrees
    target: tuple[float, float, float] | None = None  # m; None: the centre of the flame's box

    def __post_init__(self) -> None:
        if self.distance is not None and not (math.isfinite(self.distance) and self.distance > 0):
            raise BadInput(f"camera distance = {self.distance!r} must be a positive number of metres")
        if not (math.isfinite(self.elevation) and -89.0 <= self.elevation <= 89.0):
            raise BadInput(f"camera elevation = {self.elevation!r} is out of range: allowed [-89, 89] degrees")
        if not math.isfinite(self.azimuth):
            raise BadInput(f"camera azimuth = {self.azimuth!r} must be a finite number of degrees")
        if not (math.isfinite(self.fov) and 1.0 <= self.fov <= 170.0):
            raise BadInput(f"camera fov = {self.fov!r} is out of range: allowed [1, 170] degrees")

    @property
    def resolved(self) -> bool:
        return self.distance is not None and self.target is not None

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit ``forward``, ``right``, ``up`` vectors (world space)."""
        el, az = math.radians(self.elevation), math.radians(self.azimuth)
        towards_camera = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        forward = -towards_camera
        right = np.cross(forward, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        return forward, right, up

    def view(self, size: tuple[int, int]) -> "View":
        if not self.resolved:
            raise ValueError("camera has no distance/target yet: call fit_camera first")
        width, height = size
        forward, right, up = self.basis()
        target = np.asarray(self.target, dtype=float)
        tan_y = math.tan(math.radians(self.fov) / 2.0)
        return View(
            eye=target - self.distance * forward,
            forward=forward,
            right=right,
            up=up,
            tan_x=tan_y * width / height,
            tan_y=tan_y,
            width=int(width),
            height=int(height),
        )

    def as_dict(self) -> dict:
        d = asdict(self)
        if self.target is not None:
            d["target"] = [float(v) for v in self.target]
        return d


@dataclass(frozen=True)
class View:
    """A resolved camera at one image size: what the renderers read."""

    eye: np.ndarray
    forward: np.ndarray
    right: np.ndarray
    up: np.ndarray
    tan_x: float
    tan_y: float
    width: int
    height: int

    def depth_range(self, lo: np.ndarray, hi: np.ndarray) -> tuple[float, float]:
        """Nearest and farthest distance along ``forward`` of the box ``[lo, hi]``'s corners."""
        corners = box_corners(lo, hi)
        z = (corners - self.eye) @ self.forward
        return float(z.min()), float(z.max())

    def ndc_rect(self, lo: np.ndarray, hi: np.ndarray) -> tuple[float, float, float, float]:
        """Screen rectangle (ndc x0, x1, y0, y1, clipped to [-1, 1]) covering the box.

        A corner at or behind the eye makes the box cover the whole screen."""
        rel = box_corners(lo, hi) - self.eye
        z = rel @ self.forward
        if np.any(z <= 1e-9):
            return -1.0, 1.0, -1.0, 1.0
        x = (rel @ self.right) / (z * self.tan_x)
        y = (rel @ self.up) / (z * self.tan_y)
        clip = lambda v: float(min(1.0, max(-1.0, v)))  # noqa: E731
        return clip(x.min()), clip(x.max()), clip(y.min()), clip(y.max())


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                     for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def fit_camera(camera: Camera, lo, hi, size: tuple[int, int], fill: float = FIT_FILL) -> Camera:
    """Fill in ``target`` (the box centre) and ``distance`` (the nearest distance at which
    every corner of the box ``[lo, hi]`` projects inside ``fill`` of the image) where the
    user left them out.  Done once per sequence, never per frame."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    target = camera.target if camera.target is not None else tuple(float(v) for v in (lo + hi) / 2)
    if camera.distance is not None:
        return replace(camera, target=target)
    forward, right, up = camera.basis()
    tan_y = math.tan(math.radians(camera.fov) / 2.0) * fill
    tan_x = tan_y * size[0] / size[1]
    rel = box_corners(lo, hi) - np.asarray(target)
    # a corner at (x, y) across and z towards the camera is inside if |x| <= tan_x (d - z)
    towards = rel @ -forward
    need = towards + np.maximum(np.abs(rel @ right) / tan_x, np.abs(rel @ up) / tan_y)
    distance = float(max(need.max(), towards.max() * 1.01, 1e-3))
    return replace(camera, target=target, distance=distance)
