"""Stability at the extremes (``flame stress``): every thermal solver over every corner of the
four knobs, conductivities and time steps far from the thesis's, and ten times the emission,
each case run for the same simulated time in its own process.

The thesis's claim (section 3, METHOD.md section 8): explicit diffusion is unstable at
k = 0.01, 0.5 and 3, implicit is stable.  What a case checks:

* the run ends without a :class:`~flamecli.errors.SimulationError` (kind ``unstable``: a stage
  went non-finite or out of bounds, or explicit's own ``dt*lambda_max > 2`` check fired);
* every heat step's output lies in ``[T_min, T0]`` within the solver's tolerance (the discrete
  maximum principle: before the heat step every live particle is in ``[T_min, T0]``, since
  cooler ones were deleted and new ones are emitted at ``T0``);
* no particle below the floor (``y >= 0``) after any step; everything finite at the end.

``dt_lambda_max`` is measured for every solver on the actual matrices, with the explicit
plugin's own estimator (the Gershgorin bound, then the same deterministic power iteration),
and is the largest over the run, so the report says what explicit faced or would have faced.
Verdicts: implicit solvers must pass every case; explicit must fail where
``dt_lambda_max > 3`` and pass where ``< 1`` (below 1 the diagonal of ``dt L`` is below 1, so
forward Euler keeps the maximum principle); between 1 and 3 there is no verdict
(``stable: null``).  A flame that hits the walls or the ceiling is still checked, but flagged
``meaningless`` (its size says nothing about the knobs).
"""
from __future__ import annotations

import concurrent.futures as cf
import itertools
import math
import multiprocessing as mp
import os
import time
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from ..config.scene import KNOBS

THERMALS = ("explicit", "cg", "amg")
CONDUCTIVITIES = (0.01, 0.5, 3.0, 30.0)
TIME_STEPS = (0.0005, 0.001, 0.004, 0.01)
EMISSION_FACTORS = (1, 10)
SIM_TIME = 0.05  # s simulated per case

QUICK_CORNERS = ((0, 0, 0, 0), (1, 1, 1, 1))
QUICK_CONDUCTIVITIES = (0.01, 30.0)
QUICK_TIME_STEPS = (0.0005, 0.01)
QUICK_SIM_TIME = 0.05

#: Explicit verdict band on dt*lambda_max: must pass below, must fail above, no verdict between.
MUST_PASS_BELOW = 1.0
MUST_FAIL_ABOVE = 3.0
#: A flame is ``meaningless`` when more than this fraction of the emitted particles left
#: through the side or top walls, or when its filtered box spans this much of the domain.
WALL_FRACTION = 0.05
SPAN_LIMIT = 0.95


def corners() -> list[tuple[int, int, int, int]]:
    """All 16 corners of the knob cube (volume, height, spread, turbulence) in {0, 1}^4."""
    return list(itertools.product((0, 1), repeat=4))


def grid(quick: bool = False, *, thermals: Iterable[str] = THERMALS, sim_time: float | None = None,
         preset: str = "default", seed: int = 0) -> list[dict[str, Any]]:
    """The cases to run, as plain dicts (they cross process boundaries)."""
    if quick:
        knob_sets, ks, dts, ems = QUICK_CORNERS, QUICK_CONDUCTIVITIES, QUICK_TIME_STEPS, (1,)
        sim_time = QUICK_SIM_TIME if sim_time is None else sim_time
    else:
        knob_sets, ks, dts, ems = corners(), CONDUCTIVITIES, TIME_STEPS, EMISSION_FACTORS
        sim_time = SIM_TIME if sim_time is None else sim_time
    cases = []
    for thermal, corner, k, dt, em in itertools.product(tuple(thermals), knob_sets, ks, dts, ems):
        cases.append({"thermal": thermal, "knobs": dict(zip(KNOBS, map(float, corner))), "k": k,
                      "dt": dt, "emission_factor": em, "sim_time": sim_time, "preset": preset,
                      "seed": seed})
    return cases


def _cost(case: Mapping[str, Any]) -> float:
    """Rough relative cost, to start the longest cases first."""
    return case["emission_factor"] * case["sim_time"] / case["dt"] * (1.5 if case["thermal"] == "amg" else 1.0)


# --------------------------------------------------------------------------- one case
class _Probe:
    """Wraps the thermal plugin of one run: before each solve, estimate ``dt*lambda_max`` of
    the problem's operator exactly as the explicit plugin does (Gershgorin bound, then the
    same deterministic power iteration, so the numbers agree bit for bit); after it, check the
    maximum principle.  It only reads the problem and the result."""

    def __init__(self, inner, t_low: float, t_high: float, power_iterations: int):
        self.inner = inner
        self.name = inner.name
        self.implicit = getattr(inner, "implicit", False)
        self.params = getattr(inner, "params", ())
        self.t_low, self.t_high = t_low, t_high
        self.power_iterations = power_iterations
        from ..plugins import registry

        self.estimator = registry().create("thermal", "explicit", {"power_iterations": power_iterations})
        self.dt_lambda_max = 0.0  # largest power estimate (a lower bound of the true value)
        self.dt_lambda_bound = 0.0  # largest Gershgorin bound (an upper bound)
        self.t_min, self.t_max = math.inf, -math.inf
        self.violation = 0.0  # K beyond [T_min - tol, T0 + tol], worst over the run
        self.tolerance = 0.0
        self.estimates = 0  # problems seen (a solve that raised is seen but not solved)
        self.solves = 0
        self.iterations = 0

    def solve(self, problem):
        # power <= true <= bound: below the largest estimate so far it cannot raise the max
        bound, lam = self.estimator.spectral_bounds(problem, sharpen_above=self.dt_lambda_max)
        self.dt_lambda_bound = max(self.dt_lambda_bound, bound)
        if bound > self.dt_lambda_max:
            self.dt_lambda_max = max(self.dt_lambda_max, min(lam, bound))
        self.estimates += 1
        result = self.inner.solve(problem)
        T = np.asarray(result.T)
        self.solves += 1
        self.iterations += int(result.iterations)
        if T.size and np.isfinite(T).all():
            rtol = float(getattr(self.inner, "rtol", 0.0))
            # ||T - T*||_2 <= ||r||_2 / (m lambda_min(I + L)) <= rtol ||T_old||_2 (S = m (I + L),
            # lambda_min >= 1); a factor 10 for the recursively updated CG residual
            tol = max(1e-6, 10.0 * rtol * float(np.linalg.norm(problem.T_old)))
            self.tolerance = max(self.tolerance, tol)
            lo, hi = float(T.min()), float(T.max())
            self.t_min, self.t_max = min(self.t_min, lo), max(self.t_max, hi)
            self.violation = max(self.violation, (self.t_low - tol) - lo, hi - (self.t_high + tol))
        return result


def case_scene(case: Mapping[str, Any]):
    """The scene of a case: the preset with the case's knobs, solver, k and dt; for an
    emission factor f, ``f`` times the mapper's emission rate from an emitter ``sqrt(f)``
    times wider (eq. 2.48: n ~ R^2; METHOD.md section 9 item 9)."""
    from ..config.presets import load_preset

    scene = load_preset(case["preset"]).with_changes(
        knobs=case["knobs"], plugins={"thermal": case["thermal"]},
        overrides={"conductivity": case["k"], "dt": case["dt"]}, seed=case.get("seed", 0))
    f = case["emission_factor"]
    if f != 1:
        from ..config.scene import to_resolution

        resolved = scene.resolve()  # explicit values are at resolution 1: convert back first
        rate = to_resolution({"emission_rate": resolved["emission_rate"]}, resolved["resolution"], inverse=True)
        scene = scene.with_changes(overrides={"emission_rate": rate["emission_rate"] * f,
                                              "emitter_radius": resolved["emitter_radius"] * math.sqrt(f)})
    return scene


def run_case(case: Mapping[str, Any], threads: int | None = 1) -> dict[str, Any]:
    """Run one case and return its report (a JSON-able dict).  Never raises for a failed run.
    ``threads``: numba threads (1 in a worker process, where the processes share the cores;
    results do not depend on it)."""
    from ..errors import SimulationError
    from ..config.params import BadInput
    from ..solver import Simulation

    start = time.perf_counter()
    out: dict[str, Any] = {
        "thermal": case["thermal"], "knobs": dict(case["knobs"]), "k": case["k"], "dt": case["dt"],
        "emission_factor": case["emission_factor"],
    }
    try:
        sim = Simulation(case_scene(case), threads=threads, warmup=False)
    except Exception as exc:  # bad input (e.g. an emitter wider than the domain) or a bug
        kind = "bad_input" if isinstance(exc, BadInput) else "error"
        message = str(exc) if kind == "bad_input" else f"{type(exc).__name__}: {exc}"
        return {**out, "stable": False, "passed": False, "expected": None, "as_expected": False,
                "reason": f"{kind}: {message}", "failure": {"kind": kind, "message": message,
                                                             "stage": None, "step": None}}
    p = sim.params
    probe = _Probe(sim.thermal, p["burnout_temperature"], p["emit_temperature"],
                   getattr(sim.thermal, "power_iterations", 30))
    sim.thermal = probe  # the run's own plugin, observed
    steps = max(1, int(math.ceil(case["sim_time"] / case["dt"] - 1e-9)))
    below_floor = 0
    failure = None

    def check(s) -> None:
        nonlocal below_floor
        if s.state.n:
            below_floor = max(below_floor, int(np.count_nonzero(s.state.x[:, 1] < 0.0)))

    try:
        sim.run(steps, callback=check)
    except SimulationError as exc:
        failure = exc.as_dict()
    except Exception as exc:  # a bug, not an instability: reported as such, never hidden
        failure = {"kind": "error", "message": f"{type(exc).__name__}: {exc}", "stage": None,
                   "step": sim.step_index + 1}
    st = sim.stats
    s = sim.state
    finite = bool(np.isfinite(s.x).all() and np.isfinite(s.v).all() and np.isfinite(s.T).all())
    reasons = []
    if failure is not None:
        where = f" (stage {failure['stage']}, step {failure['step']})" if failure.get("stage") else ""
        reasons.append(f"{failure['kind']}: {failure['message']}{where}")
    if not finite:
        reasons.append("non-finite state")
    if probe.violation > 0.0:
        reasons.append(f"heat step left [T_min, T0] = [{probe.t_low:g}, {probe.t_high:g}] K by "
                       f"{probe.violation:.3g} K (tolerance {probe.tolerance:.3g} K)")
    if below_floor:
        reasons.append(f"{below_floor} particles below the floor")
    passed = not reasons
    size = sim.size() if finite and s.n else None
    emitted = st.emitted
    meaningless = []
    if emitted and st.deleted_walls > WALL_FRACTION * emitted:
        meaningless.append(f"{st.deleted_walls} of {emitted} particles left through the walls")
    if size is not None and max(size["lx"], size["ly"], size["lz"]) >= SPAN_LIMIT:
        meaningless.append("the flame spans the domain")
    dlm = probe.dt_lambda_max if probe.estimates else None
    expected = _expected(probe.implicit, dlm)
    stable = passed if expected is not None else None
    out.update({
        "stable": stable,
        "passed": passed,
        "expected": expected,
        "as_expected": None if expected is None else passed == expected,
        "reason": "; ".join(reasons) or None,
        "failure": failure,
        "dt_lambda_max": dlm,
        "dt_lambda_bound": probe.dt_lambda_bound if probe.estimates else None,
        "steps": st.steps,
        "steps_planned": steps,
        "simulated_seconds": sim.time,
        "particles": int(s.n),
        "emitted": emitted,
        "deleted_walls": st.deleted_walls,
        "deleted_cooled": st.deleted_cooled,
        "size": size,
        "meaningless": bool(meaningless),
        "meaningless_reason": "; ".join(meaningless) or None,
        "density_error": st.density_error[-1] if st.density_error else None,
        "heat_t_min": probe.t_min if probe.solves else None,
        "heat_t_max": probe.t_max if probe.solves else None,
        "heat_tolerance": probe.tolerance,
        "heat_iterations_per_step": probe.iterations / probe.solves if probe.solves else None,
        "finite": finite,
        "below_floor": below_floor,
        "wall_seconds": time.perf_counter() - start,
    })
    return out


def _expected(implicit: bool, dt_lambda_max: float | None) -> bool | None:
    """Implicit solvers must pass; a non-implicit one must fail above
    :data:`MUST_FAIL_ABOVE` and pass below :data:`MUST_PASS_BELOW`; no verdict otherwise
    (nor without a heat step)."""
    if implicit:
        return True
    if dt_lambda_max is None:
        return None
    if dt_lambda_max > MUST_FAIL_ABOVE:
        return False
    if dt_lambda_max < MUST_PASS_BELOW:
        return True
    return None


# --------------------------------------------------------------------------- many cases
def _init_worker() -> None:
    from ..runs.parallel import ignore_interrupts

    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    ignore_interrupts()


def run_stress(cases: list[dict[str, Any]], *, workers: int | None = None,
               on_done: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run ``cases`` over ``workers`` processes (default: the cores; 1 runs them here, in
    order), or on the Dask cluster of a :mod:`flamecli.runs.distributed` executor passed as
    ``workers``, and return ``{"cases": [...], "summary": {...}}`` in the grid's order."""
    from ..config.params import BadInput

    executor = None if workers is None or isinstance(workers, int) else workers
    if executor is not None and not executor.remote:
        executor, workers = None, executor.workers
    workers = (os.cpu_count() or 1) if workers is None else (executor.workers if executor else int(workers))
    if workers < 1:
        raise BadInput(f"--workers {workers}: must be at least 1")
    start = time.perf_counter()
    results: list[dict[str, Any] | None] = [None] * len(cases)
    order = sorted(range(len(cases)), key=lambda i: -_cost(cases[i]))
    if executor is not None:  # each worker's NUMBA_NUM_THREADS is its share: threads=None
        import functools

        for j, result in executor.as_completed(functools.partial(run_case, threads=None), [cases[i] for i in order]):
            results[order[j]] = result
            if on_done:
                on_done(result)
    elif workers == 1 or len(cases) <= 1:
        for i in order:
            results[i] = run_case(cases[i], None)
            if on_done:
                on_done(results[i])
    else:
        methods = mp.get_all_start_methods()
        ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
        with cf.ProcessPoolExecutor(max_workers=min(workers, len(cases)), mp_context=ctx,
                                    initializer=_init_worker) as pool:
            try:
                futures = {pool.submit(run_case, cases[i], 1): i for i in order}
                for fut in cf.as_completed(futures):
                    i = futures[fut]
                    results[i] = fut.result()
                    if on_done:
                        on_done(results[i])
            except BaseException:  # Ctrl-C: end the workers now, not after their cases
                from ..runs.parallel import stop

                stop(pool)
                raise
    done = [r for r in results if r is not None]
    return {"cases": done, "summary": summarise(done, time.perf_counter() - start, workers)}


def summarise(cases: list[dict[str, Any]], wall: float, workers: int) -> dict[str, Any]:
    by: dict[str, dict[str, int]] = {}
    for c in cases:
        b = by.setdefault(c["thermal"], {"cases": 0, "passed": 0, "failed": 0, "no_verdict": 0,
                                         "unexpected": 0, "meaningless": 0})
        b["cases"] += 1
        b["passed" if c["passed"] else "failed"] += 1
        b["no_verdict"] += c["expected"] is None
        b["unexpected"] += c["as_expected"] is False
        b["meaningless"] += bool(c.get("meaningless"))
    unexpected = sum(b["unexpected"] for b in by.values())
    return {"cases": len(cases), "unexpected": unexpected, "ok": unexpected == 0, "by_thermal": by,
            "wall_seconds": wall, "workers": workers}


# --------------------------------------------------------------------------- table
def _knob_code(knobs: Mapping[str, float]) -> str:
    return "".join(f"{knobs[k]:g}" if knobs[k] in (0.0, 1.0) else f"{knobs[k]:.2g}," for k in KNOBS)


def format_table(result: Mapping[str, Any], *, reason_width: int = 80) -> str:
    """A readable table of the cases and the counts (knobs as volume/height/spread/turbulence
    digits, e.g. 1011)."""
    head = (f"{'thermal':<8} {'vhst':<4} {'k':>5} {'dt':>7} {'em':>3} {'stable':<6} {'expect':<6} "
            f"{'dtLmax':>8} {'dens.err':>8} {'ly':>6} {'walls':>6} {'it/step':>7}  note")
    lines = [head, "-" * len(head)]
    for c in result["cases"]:
        stable = {True: "yes", False: "NO", None: "-"}[c["stable"]]
        expect = {True: "pass", False: "fail", None: "-"}[c["expected"]]
        if c["as_expected"] is False:
            expect += "!"
        size = c.get("size") or {}
        note = c["reason"] or ""
        failure = c.get("failure")
        if failure and failure.get("message"):  # the message, without its advice in parentheses
            where = f"step {failure['step']}: " if failure.get("step") else ""
            note = where + failure["message"].split(" (")[0] + note[len(c["reason"].split(";")[0]):]
        if c.get("meaningless"):
            note = ("[meaningless] " + note).strip()
        if len(note) > reason_width:
            note = note[: reason_width - 3] + "..."
        lines.append(
            f"{c['thermal']:<8} {_knob_code(c['knobs']):<4} {c['k']:>5g} {c['dt']:>7g} "
            f"{c['emission_factor']:>2}x {stable:<6} {expect:<6} {_fmt(c.get('dt_lambda_max'), '8.3g')} "
            f"{_fmt(c.get('density_error'), '8.4f')} {_fmt(size.get('ly'), '6.3f')} "
            f"{c.get('deleted_walls', 0):>6} {_fmt(c.get('heat_iterations_per_step'), '7.1f')}  {note}")
    s = result["summary"]
    lines.append("")
    for thermal, b in s["by_thermal"].items():
        lines.append(f"{thermal:<8} {b['cases']} cases: {b['passed']} passed, {b['failed']} failed, "
                     f"{b['no_verdict']} without verdict, {b['unexpected']} unexpected, "
                     f"{b['meaningless']} meaningless")
    lines.append(f"{s['cases']} cases in {s['wall_seconds']:.1f} s on {s['workers']} workers: "
                 + ("every verdict as expected" if s["ok"] else f"{s['unexpected']} UNEXPECTED (marked !)"))
    return "\n".join(lines)


def _fmt(x, spec: str) -> str:
    width = int(spec.split(".")[0])
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return f"{'-':>{width}}"
    return format(x, spec)
