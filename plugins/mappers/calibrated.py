"""The calibrated mapper: the knobs mapped to this solver's physical parameters by a
calibration measured with ``flame calibrate`` (see :mod:`flamecli.lab.calibration`).

The emitter radius is open-loop (``2R = width* - spread*`` of the knobs' linear targets,
which may go below the thesis's R_min) and the emission rate follows n ~ R^2 (eq. 2.48);
cooling, buoyancy and vorticity come from the fitted curves with the knobs' interaction
compensation.  A calibration fitted for other solver settings is reported, not silently
used: a :class:`~flamecli.lab.calibration.CalibrationWarning` (the CLI prints it on stderr) and
the run's ``warnings``, and an error with ``calibrated.strict = true``.
"""
from __future__ import annotations

import warnings
from typing import Any, Mapping

from flamecli.lab import calibration
from flamecli.config import targets
from flamecli.config.params import BadInput, Param

class CalibratedMapper:
    name = "calibrated"
    params = (
        Param("file", "", "calibration file from `flame calibrate --out FILE` (empty: the one shipped "
              "with flamecli); also --calibration FILE", kind=str),
        Param("strict", False, "refuse a calibration fitted for other solver settings instead of warning",
              kind=bool),
        Param("accept", "", "comma-separated solver settings this scene changes from the calibration's "
              "on purpose (a preset's look, tuned with them): no warning for those", kind=str),
    )

    def __init__(self, file: str = "", strict: bool = False, accept: str = ""):
        self.file = file
        self.strict = strict
        self.accept = accept
        self._accepted = frozenset(name.strip() for name in accept.split(",") if name.strip())

    def calibration(self) -> Mapping[str, Any]:
        return calibration.load_shared(self.file or None)  # parsed once per file contents

    def physical(self, knobs: Mapping[str, float], fixed: Mapping[str, Any]) -> dict[str, Any]:
        cal = self.calibration()
        unknown = self._accepted - set(cal["fingerprint"])
        if unknown:
            raise BadInput(f"calibrated.accept: {', '.join(sorted(unknown))} is not a setting the calibration "
                           f"records (those are: {', '.join(sorted(cal['fingerprint']))})")
        recorded = {k: v for k, v in cal["fingerprint"].items() if k not in self._accepted}
        stale = calibration.mismatches(recorded, fixed)
        self.warnings = []
        if stale:
            message = (f"calibration {self.file or 'shipped with flamecli'} was fitted for other solver settings ("
                       + "; ".join(stale) + "); run `flame calibrate --out FILE` for this scene and pass "
                       "--calibration FILE, or use --mapper thesis")
            if self.strict:
                raise BadInput(message)
            warnings.warn(message, calibration.CalibrationWarning, stacklevel=2)  # the CLI shows it once
            self.warnings.append(message)
        radius = targets.emitter_radius(knobs, fixed["domain_size"])
        out = calibration.evaluate(cal, knobs)
        out["emitter_radius"] = radius
        out["emission_rate"] = cal["emission_per_area"] * radius ** 2  # eq. 2.48: n ~ R^2
        # the unsteady stages beyond the thesis follow the turbulence knob from off to full;
        # puffing as its square (docs/look.md, 17): a calm flame (turbulence <= 0.1) puffs at
        # most 1% of the full circulation, and the visible flicker, which saturates above
        # half the full circulation, still rises between 0.5 and 1
        out["puffing"] = knobs["turbulence"] ** 2 * fixed["puffing_gain"]
        out["curl_noise"] = knobs["turbulence"] * fixed["curl_noise_gain"]
        # and turbulent mixing at the surface from the knob's middle (docs/look.md, 21): the
        # loose pockets a turbulent flame sheds burn out, a calm one keeps its length
        turbulent = min(max(2.0 * knobs["turbulence"] - 1.0, 0.0), 1.0)
        out["surface_cooling"] = turbulent * fixed["surface_cooling_gain"]
        # the turbulent plume's inflow engulfs the air radially, towards the axis (decision 23)
        calm = fixed["entrainment_axial"]
        out["entrainment_axial"] = calm + turbulent * (fixed["entrainment_axial_turbulent"] - calm)
        return out
