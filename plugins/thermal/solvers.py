"""Thermal solvers for one heat step (thesis eqs. 2.39-2.46): none, explicit, cg, amg.

Each takes a :class:`~flamecli.interfaces.HeatProblem` (the dt-scaled operator ``L`` of
:func:`flamecli.sph.heat.assemble`, particle masses as ``weights`` and ``T_old``) and returns a
:class:`~flamecli.interfaces.HeatResult`; the numerics are the plugins' own
(plugins/thermal/kernels.py).  ``implicit`` solvers (cg, amg) take a backward-Euler
step, ``(I + L) T_new = T_old``, unconditionally stable; ``explicit`` is the prior work's
forward Euler step, stable only while ``dt * lambda_max <= 2``.
"""
from __future__ import annotations

import numpy as np

from flamecli.errors import Unstable
from flamecli.interfaces import HeatProblem, HeatResult
from flamecli.config.params import Param, settings_of
from flamecli.sph.jit import DEFAULT

from . import kernels as tk

_RTOL_HELP = "relative residual ||b - S T|| / ||b|| at which the solve stops"


def _checked(problem: HeatProblem):
    """``(indptr, indices, data, weights, T_old)`` of the problem, sizes checked, float64."""
    L = problem.L.tocsr()
    n = L.shape[0]
    T_old = np.ascontiguousarray(problem.T_old, dtype=np.float64)
    w = np.ascontiguousarray(problem.weights, dtype=np.float64)
    if L.shape != (n, n) or T_old.shape != (n,) or w.shape != (n,):
        raise ValueError(
            f"heat problem sizes disagree: L {L.shape}, T_old {T_old.shape}, "
            f"weights {w.shape} (set problem.T_old to the fluid temperatures)"
        )
    return L.indptr, L.indices, np.ascontiguousarray(L.data, dtype=np.float64), w, T_old


class NoThermal:
    """No heat exchange between particles: temperatures change only by the host's cooling."""

    name = "none"
    params: tuple[Param, ...] = ()
    implicit = False

    def __init__(self, **settings):
        settings_of(self.name, self.params, settings)  # none, and unknown ones are refused

    def solve(self, problem: HeatProblem) -> HeatResult:
        return HeatResult(T=np.array(problem.T_old, dtype=np.float64, copy=True))


class ExplicitThermal:
    """Forward Euler, eqs. 2.40-2.41 (the prior work's scheme): ``T_new = T_old - L T_old``.

    Every call checks stability, ``dt * lambda_max(L) <= 2`` (``L`` already carries dt).  The
    Gershgorin bound ``2 max L_pp`` settles the common case cheaply; above 2, power iteration
    on ``W^{1/2} L W^{-1/2}`` estimates ``lambda_max`` (from below), and an estimate above 2
    raises :class:`~flamecli.errors.Unstable` unless ``allow_unstable``.
    ``HeatResult.dt_lambda_max`` is the Gershgorin bound when that is <= 2 (an upper bound),
    else the power-iteration estimate.
    """

    name = "explicit"
    params = (
        Param(
            "allow_unstable",
            False,
            "take the step even when dt*lambda_max > 2 (to show the divergence on purpose)",
            kind=bool,
            group="thermal",
        ),
        Param(
            "power_iterations",
            30,
            "power iterations estimating lambda_max when the Gershgorin bound exceeds 2",
            low=1,
            high=1000,
            kind=int,
            group="thermal",
        ),
    )
    implicit = False

    def __init__(self, **settings):
        s = settings_of(self.name, self.params, settings)
        self.allow_unstable = s["allow_unstable"]
        self.power_iterations = s["power_iterations"]
        self.dispatch = DEFAULT  # serial or parallel kernels, by size: the host's policy

    def spectral_bounds(self, problem: HeatProblem, sharpen_above: float = 2.0) -> tuple[float, float]:
        """``(bound, estimate)`` of ``dt * lambda_max(L)``: the Gershgorin upper bound and, where
        that exceeds ``sharpen_above``, the power-iteration estimate (from below; else the
        bound itself)."""
        indptr, indices, data, w, _ = _checked(problem)
        bound = float(tk.gershgorin_max(indptr, indices, data, dispatch=self.dispatch))
        if bound <= sharpen_above:
            return bound, bound
        return bound, float(tk.power_lambda_max(indptr, indices, data, w, self.power_iterations,
                                                dispatch=self.dispatch))

    def solve(self, problem: HeatProblem) -> HeatResult:
        indptr, indices, data, w, T_old = _checked(problem)
        dt_lambda = tk.gershgorin_max(indptr, indices, data, dispatch=self.dispatch)
        if dt_lambda > 2.0:
            dt_lambda = tk.power_lambda_max(indptr, indices, data, w, self.power_iterations,
                                            dispatch=self.dispatch)
            if dt_lambda > 2.0 and not self.allow_unstable:
                raise Unstable(
                    f"explicit heat diffusion is unstable: dt*lambda_max = {dt_lambda:.3g} > 2"
                    " (reduce dt or k, or use an implicit solver)"
                )
        T_new = T_old - problem.L @ T_old  # eq. 2.40: T^{n+1} = T^n + dt f(T^n)
        return HeatResult(T=T_new, iterations=1, residual=0.0, dt_lambda_max=float(dt_lambda))


class CGThermal:
    """Backward Euler (eqs. 2.42-2.46) by Jacobi-preconditioned conjugate gradients.

    Solves ``W (I + L) T = W T_old`` (SPD), warm-started from ``T_old``, in one numba call
    (:func:`flamecli_plugins.thermal.kernels.pcg_heat`); bit-identical for any thread count.  Not converging
    within ``maxiter`` is not an error here: the result carries the residual and the host
    decides.
    """

    name = "cg"
    params = (
        Param("rtol", 1e-8, _RTOL_HELP, low=1e-14, high=0.5, group="thermal"),
        Param("maxiter", 500, "most CG iterations per heat step", low=1, high=100000, kind=int,
              group="thermal"),
    )
    implicit = True

    def __init__(self, **settings):
        s = settings_of(self.name, self.params, settings)
        self.rtol = s["rtol"]
        self.maxiter = s["maxiter"]
        self.dispatch = DEFAULT  # serial or parallel kernels, by size: the host's policy

    def solve(self, problem: HeatProblem) -> HeatResult:
        indptr, indices, data, w, T_old = _checked(problem)
        T, iterations, residual = tk.pcg_heat(
            indptr, indices, data, w, T_old, self.rtol, self.maxiter, dispatch=self.dispatch
        )
        return HeatResult(T=T, iterations=int(iterations), residual=float(residual))


class AMGThermal:
    """Backward Euler (eqs. 2.42-2.46) by smoothed-aggregation AMG-preconditioned CG (pyamg).

    The hierarchy is rebuilt every call (the matrix changes as particles move), so it pays
    off only for stiff scenes (large k dt).  BLAS is held to one thread during setup and
    solve: OpenBLAS threads otherwise make pyamg 10-40x slower on small machines.
    """

    name = "amg"
    params = (
        Param("rtol", 1e-8, _RTOL_HELP, low=1e-14, high=0.5, group="thermal"),
        Param("maxiter", 200, "most AMG-CG iterations per heat step", low=1, high=100000,
              kind=int, group="thermal"),
    )
    implicit = True

    def __init__(self, **settings):
        s = settings_of(self.name, self.params, settings)
        import pyamg  # lazily: users of the other solvers do not pay for the import
        from threadpoolctl import ThreadpoolController

        self._pyamg = pyamg
        # one controller, made once pyamg (and so scipy's and numpy's OpenBLAS) is loaded:
        # entering its limit costs ~0.02 ms against ~0.4 ms for a fresh threadpool_limits
        self._threadpools = ThreadpoolController()
        self.rtol = s["rtol"]
        self.maxiter = s["maxiter"]

    def solve(self, problem: HeatProblem) -> HeatResult:
        _checked(problem)
        if len(problem.T_old) == 0:
            return HeatResult(T=np.zeros(0))
        S, b = problem.symmetric_system()  # eq. 2.45, scaled by the masses: SPD
        x0 = np.array(problem.T_old, dtype=np.float64, copy=True)
        residuals: list[float] = []
        with self._threadpools.limit(limits=1, user_api="blas"), _seeded_global_random():
            ml = self._pyamg.smoothed_aggregation_solver(S, symmetry="hermitian")
            T = ml.solve(b, x0=x0, tol=self.rtol, maxiter=self.maxiter, accel="cg",
                         residuals=residuals)
        norm_b = float(np.linalg.norm(b)) or 1.0
        if residuals:  # pyamg's cg stops on ||r|| < tol ||b||, with r recomputed every 8 steps
            residual = residuals[-1] / norm_b
        else:
            residual = float(np.linalg.norm(b - S @ T)) / norm_b
        return HeatResult(T=np.asarray(T, dtype=np.float64), iterations=max(len(residuals) - 1, 0),
                          residual=residual)


class _seeded_global_random:
    """pyamg's set-up starts its spectral-radius estimate from ``np.random.rand`` (numpy's
    global state): seeded here for the set-up alone, so an AMG solve is reproducible run to
    run; the caller's global state is put back afterwards."""

    def __enter__(self):
        self._state = np.random.get_state()
        np.random.seed(0)

    def __exit__(self, *exc) -> bool:
        np.random.set_state(self._state)
        return False
