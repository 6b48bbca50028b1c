#!/usr/bin/env python
"""Mutation check of the physics: does the fast suite notice when an equation is broken?

Each mutant is one small, deliberate error in the physics code (a flipped sign, a dropped
or doubled term, a swapped index), listed by hand in :data:`MUTANTS` with the equation it
breaks.  For each one the script copies the project's source into a scratch directory (never
touching the working tree), applies the mutant there, and runs the physics tests on the copy:

* ``tests/physics`` (one test per equation) and the kernel and PBF tests always, and the
  heat tests for mutants of ``heat.py`` and ``plugins/thermal/solvers.py``;
* with ``NUMBA_DISABLE_JIT=1`` by default: the kernels run as plain Python, so a mutant
  costs no compilation (mutmut 3 skips decorated functions, and every kernel here is one).
  ``--jit`` compiles instead, with a separate ``NUMBA_CACHE_DIR`` inside each copy, so no copy
  shares or corrupts the working tree's numba cache.

Every test run is a subset of the fast suite (``-m "not slow"``), so a mutant killed here is
killed by the fast suite.  A mutant is *killed* when a test fails (or the run times out),
*survived* when every test passes; survivors must be explained in :data:`EQUIVALENT`
(why the mutant cannot change results) or the check fails.  The report is written to
``docs/mutation.md``.

Usage (from the repository root, in the project's virtual environment)::

    python scripts/mutation.py                 # every mutant, report to docs/mutation.md
    python scripts/mutation.py --only pbf-      # mutants whose id starts with pbf-
    python scripts/mutation.py --list           # the mutants, nothing run
    python scripts/mutation.py --jit --tests "-m 'not slow'"   # the whole fast suite, compiled

Run it by hand, not in CI: all mutants take about 35 minutes on two (busy) cores without the JIT.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
COPIED = ("flamecli", "plugins", "presets", "tests", "pyproject.toml")
BASE_TESTS = ("tests/physics", "tests/sph/test_kernels.py", "tests/sph/test_pbf.py")
HEAT_TESTS = ("tests/sph/test_heat.py",)
#: Results of every run, merged by mutant id, so that ``--only`` reruns update the report.
RESULTS = Path(__file__).with_suffix(".results.json")
DEFAULT_REPORT = ROOT / "docs" / "mutation.md"


@dataclasses.dataclass(frozen=True)
class Mutant:
    id: str
    path: str  # relative to the repository root
    equation: str
    what: str
    old: str
    new: str
    after: str = ""  # the first ``old`` after this anchor (a def line) is replaced
    count: int = 1  # how many consecutive occurrences after the anchor (0: all in the function)

    @property
    def tests(self) -> tuple[str, ...]:
        if self.path in ("flamecli/sph/heat.py", "plugins/thermal/solvers.py"):
            return BASE_TESTS + HEAT_TESTS
        return BASE_TESTS


P, PR, K = "flamecli/sph/pbf.py", "flamecli/sph/pairs.py", "flamecli/sph/kernels.py"
HT, TH, S = "flamecli/sph/heat.py", "plugins/thermal/solvers.py", "flamecli/solver.py"

MUTANTS: tuple[Mutant, ...] = (
    # ---- kernels, eqs. 2.14-2.16
    Mutant("kern-poly6-power", K, "2.14", "Poly6 (h^2 - r^2)^2 instead of ^3",
           "return coef * d * d * d", "return coef * d * d"),
    Mutant("kern-poly6-coef", K, "2.14", "Poly6 constant doubled",
           "315.0 / (64.0 * math.pi * h ** 9)", "630.0 / (64.0 * math.pi * h ** 9)"),
    Mutant("kern-spiky-sign", K, "2.15", "Spiky gradient sign flipped",
           "return -45.0 / (math.pi * h ** 6)", "return 45.0 / (math.pi * h ** 6)"),
    Mutant("kern-visc-lap", K, "2.16", "viscosity Laplacian h^5 instead of h^6",
           "return 45.0 / (math.pi * h ** 6)", "return 45.0 / (math.pi * h ** 5)", after="def viscosity_coef"),
    # ---- boundary and density, eqs. 2.2, 2.17
    Mutant("pbf-bvol-noself", P, "2.17", "boundary volume sum leaves out b itself",
           "if r2 < h2:\n                s += poly6(r2, h)", "if 0.0 < r2 < h2:\n                s += poly6(r2, h)",
           after="def boundary_volumes"),
    Mutant("pbf-density-noself", P, "2.2", "density without the self term",
           "s = mass * w0", "s = 0.0", after="def density"),
    Mutant("pbf-density-nofloor-mass", P, "2.2/2.17", "boundary particles counted with the fluid mass",
           "s += (mass if j < n else psi[j - n]) * w", "s += mass * w", after="def density"),
    Mutant("solver-floor-norho0", S, "2.17", "floor psi = V_b, without rho0",
           'self.psi = p["rest_density"] * pbf.boundary_volumes', "self.psi = pbf.boundary_volumes"),
    Mutant("solver-floor-height", S, "2.2.3", "floor layer half a spacing above the floor, not below",
           "np.full(gx.size, -0.5 * self.spacing)", "np.full(gx.size, 0.5 * self.spacing)"),
    # ---- external force, eq. 2.12
    Mutant("pbf-buoyancy-sign", P, "2.12", "buoyancy pulls down",
           "ay = -alpha * gravity + beta", "ay = -alpha * gravity - beta"),
    Mutant("pbf-gravity-dropped", P, "2.12", "gravity term dropped",
           "ay = -alpha * gravity + beta", "ay = beta"),
    Mutant("pbf-buoyancy-times-rho", P, "2.12", "force per volume multiplied by the density",
           "* gravity / d", "* gravity * d"),
    Mutant("pbf-buoyancy-sph-flag", P, "2.12", "the 'sph'/'rest' density choice inverted",
           "if use_sph_density and rho[i] > 0.0:", "if not use_sph_density and rho[i] > 0.0:"),
    Mutant("solver-force-args-swapped", S, "2.12", "alpha and beta swapped in the stage's call",
           'p["gravity_scale"], p["buoyancy"]', 'p["buoyancy"], p["gravity_scale"]'),
    # ---- predict and velocity, eq. 2.26
    Mutant("pbf-predict-noclamp", P, "PBF step 1", "no floor clamp on prediction",
           "if pts[i, 1] < 0.0:", "if pts[i, 1] < -1e300:", after="def predict"),
    Mutant("pbf-velocity-sign", P, "2.26", "v = (x - p)/dt",
           "v[i, a] = (pts[i, a] - x[i, a]) * inv", "v[i, a] = (x[i, a] - pts[i, a]) * inv"),
    # ---- density constraint, eqs. 2.33-2.36 (sph/pairs.py: the forms the solver runs)
    Mutant("pairs-lambda-density-noself", PR, "2.2/2.33", "the constraint's density without the self term",
           "s = mass * w0", "s = 0.0", after="def constraint_lambda_pairs"),
    Mutant("pairs-lambda-floor-mass", PR, "2.17/2.33-2.34", "boundary particles counted with the fluid mass in C and grad C",
           "mj = mass if j < n else psi[np.uint64(j - n)]", "mj = mass", after="def constraint_lambda_pairs"),
    Mutant("pairs-C-sign", PR, "2.33", "C = 1 - rho/rho0",
           "c = s / rho0 - 1.0", "c = 1.0 - s / rho0"),
    Mutant("pairs-grad-no-rho0", PR, "2.34", "grad C without its 1/rho0",
           "g = bs[t] * mj * inv_rho0", "g = bs[t] * mj"),
    Mutant("pairs-lambda-sign", PR, "2.35", "lambda without its minus sign (the thesis's own typo, METHOD 9.3)",
           "lam_out[i] = -c / (", "lam_out[i] = c / ("),
    Mutant("pairs-lambda-no-kii", PR, "2.35", "denominator without the k = i term",
           "sum_sq + gx * gx + gy * gy + gz * gz + eps", "sum_sq + eps"),
    Mutant("pairs-lambda-floor-in-sum", PR, "2.35", "fixed boundary particles counted in the sum over movable k",
           "if j < n:\n                    sum_sq += g * g * br[t]", "if True:\n                    sum_sq += g * g * br[t]"),
    Mutant("pairs-lambda-eps-doubled", PR, "2.35", "eps_pbf counted twice in the denominator",
           "gz * gz + eps)", "gz * gz + 2.0 * eps)"),
    Mutant("pairs-lambda-kept-gs-sign", PR, "2.36", "the spiky scale kept for the delta pass with its sign flipped "
           "(lambda itself reads it only squared)",
           "bs[t] = spiky_grad_scale_v(", "bs[t] = -spiky_grad_scale_v(", after="def constraint_lambda_pairs"),
    Mutant("pairs-delta-lambda-minus", PR, "2.36", "lambda_i - lambda_j",
           "coef = lam_i + lam[ju]", "coef = lam_i - lam[ju]"),
    Mutant("pairs-delta-no-floor", PR, "2.36", "floor particles do not push",
           "coef = lam_i\n                mj = psi[np.uint64(j - n)]", "coef = 0.0\n                mj = psi[np.uint64(j - n)]"),
    Mutant("pairs-delta-floor-mass", PR, "2.17/2.36", "floor particles push with the fluid mass",
           "coef = lam_i\n                mj = psi[np.uint64(j - n)]", "coef = lam_i\n                mj = mass"),
    Mutant("pairs-delta-swapped-dy", PR, "2.36", "p_j - p_i in the y component of the correction",
           "dy = yi - pts[ju, 1]", "dy = pts[ju, 1] - yi", after="def constraint_delta_pairs"),
    Mutant("pairs-delta-no-rho0", PR, "2.36", "the correction without its 1/rho0",
           "g = gs[e] * coef * mj * inv_rho0", "g = gs[e] * coef * mj"),
    Mutant("pairs-delta-no-relaxation", PR, "2.36 / METHOD 9.2", "relaxation factor ignored (y component)",
           "dp[i, 1] = relaxation * ay", "dp[i, 1] = ay"),
    Mutant("pairs-scorr-sign", PR, "2.36 / METHOD 9.5", "s_corr added with the wrong sign (attracts)",
           "coef -= scorr_k * q * q * q * q", "coef += scorr_k * q * q * q * q"),
    Mutant("pairs-scorr-power", PR, "2.36 / METHOD 9.5", "s_corr's exponent 3 instead of Macklin's 4",
           "coef -= scorr_k * q * q * q * q", "coef -= scorr_k * q * q * q"),
    Mutant("pbf-apply-sign", P, "2.36", "Jacobi update p -= dp",
           "pts[i, a] += dp[i, a]", "pts[i, a] -= dp[i, a]"),
    # ---- density with kept weights, eq. 2.2 (read by XSPH and vorticity)
    Mutant("pairs-density-noself", PR, "2.2", "density without the self term (the kept-weights form)",
           "s = mass * w0", "s = 0.0", after="def density_pairs"),
    Mutant("pairs-density-nofloor-mass", PR, "2.2/2.17", "boundary particles counted with the fluid mass (kept-weights form)",
           "s += (mass if j < n else psi[np.uint64(j - n)]) * w", "s += mass * w", after="def density_pairs"),
    Mutant("pairs-density-kept-w-doubled", PR, "2.2/2.13", "the Poly6 weight kept for XSPH (and summed into the density) doubled",
           "w_out[e] = poly6_c(r2, h2, wc)", "w_out[e] = 2.0 * poly6_c(r2, h2, wc)", after="def density_pairs"),
    Mutant("pairs-density-kept-gs-sign", PR, "2.37-2.38", "the spiky scale kept for vorticity and confinement with its sign flipped",
           "gs_out[e] = spiky_grad_scale_v(", "gs_out[e] = -spiky_grad_scale_v(", after="def density_pairs"),
    # ---- XSPH, eq. 2.13
    Mutant("pairs-xsph-sign", PR, "2.13", "XSPH pushes velocities apart (y component)",
           "v_out[i, 1] = vy + c * sy", "v_out[i, 1] = vy - c * sy"),
    Mutant("pairs-xsph-no-vi", PR, "2.13", "v_j instead of v_j - v_i (x component)",
           "sx += (v[ju, 0] - vx) * we", "sx += v[ju, 0] * we"),
    Mutant("pairs-xsph-z-dropped", PR, "2.13", "the z component not smoothed",
           "v_out[i, 2] = vz + c * sz", "v_out[i, 2] = vz"),
    # ---- vorticity and confinement, eqs. 2.37-2.38
    Mutant("pairs-vort-grad-sign", PR, "2.37", "grad_{p_i} W instead of grad_{p_j} W",
           "s = -gs[e]  # grad_{p_j}", "s = gs[e]  # grad_{p_j}"),
    Mutant("pairs-vort-cross-swap", PR, "2.37", "one component of v_ij x grad W with its factors swapped",
           "oy += uz * gx - ux * gz", "oy += ux * gz - uz * gx"),
    Mutant("pairs-vort-no-vi", PR, "2.37", "v_j instead of v_ij = v_j - v_i (x component)",
           "ux = v[ju, 0] - vx", "ux = v[ju, 0]"),
    Mutant("pairs-conf-eta-sign", PR, "2.38", "N points away from the vortex core (spins down)",
           "* (norm_omega[ju] - wi)", "* (wi - norm_omega[ju])"),
    Mutant("pairs-conf-cross-swap", PR, "2.38", "z component of N x omega reversed",
           "(nx * omega[i, 1] - ny * omega[i, 0])", "(ny * omega[i, 0] - nx * omega[i, 1])"),
    Mutant("pairs-conf-no-dt", PR, "2.38", "confinement applied as a velocity, not an acceleration",
           "+= dt * eps_vort *", "+= eps_vort *", after="def confinement_pairs", count=0),
    Mutant("pairs-conf-eta-dx-swapped", PR, "2.38", "p_j - p_i in the x component of eta = grad |omega|",
           "ex += s * (xi - x[ju, 0])", "ex += s * (x[ju, 0] - xi)"),
    # ---- heat, eqs. 2.39-2.46
    Mutant("heat-harmonic-factor", HT, "2.39", "harmonic mean 2 k k/(k+k) instead of 4",
           "hk = 4.0 * (kp * kq) / ksum", "hk = 2.0 * (kp * kq) / ksum"),
    Mutant("heat-rho-index", HT, "2.44", "1/rho_q^2 instead of 1/(rho_p rho_q)",
           "(inv_rho_p * inv_rho[q])", "(inv_rho[q] * inv_rho[q])",
           after="def assemble_csr", count=0),
    Mutant("heat-offdiag-sign", HT, "2.44", "off-diagonal entries of L with the wrong sign",
           "data[jj] = -a", "data[jj] = a"),
    Mutant("thermal-explicit-sign", TH, "2.40", "explicit Euler T + L T",
           "T_new = T_old - problem.L @ T_old", "T_new = T_old + problem.L @ T_old"),
    # ---- emission, cooling, deletion (solver stages)
    Mutant("solver-emit-profile", S, "emitter", "v_y = v0 (1 - 0.5 r/R): linear instead of quadratic",
           "(1.0 - 0.5 * (r / R) ** 2)", "(1.0 - 0.5 * (r / R))"),
    Mutant("solver-emit-uniform-speed", S, "emitter", "every particle emitted at the same speed",
           'v[:, 1] = p["emit_speed"] * (1.0 - 0.5 * (r / R) ** 2)', 'v[:, 1] = p["emit_speed"]'),
    Mutant("solver-emit-disc", S, "2.1", "r = R u: not uniform over the disc's area",
           "r = R * np.sqrt(u[:, 0])", "r = R * u[:, 0]"),
    Mutant("solver-emit-no-carry", S, "2.48", "fractional particles not carried over",
           "self._emit_carry -= count", "self._emit_carry = 0.0"),
    Mutant("solver-cooling-per-step", S, "2.53 / METHOD 9.7", "cooling per step, not per second",
           'self.state.T[:] -= self.params["cooling_rate"] * self.dt', 'self.state.T[:] -= self.params["cooling_rate"]'),
    Mutant("solver-delete-no-top-wall", S, "deletion", "particles above the domain's top are kept",
           "| (x[:, 1] > self.domain_high[1]))", ")"),
    Mutant("solver-delete-walls-count", S, "deletion", "a cooled particle outside counted as a wall deletion too",
           "walls = outside & ~cooled", "walls = outside"),
)

#: Survivors that cannot change results, with the reason.  Empty: every mutant must be killed.
EQUIVALENT: dict[str, str] = {}


# --------------------------------------------------------------------------- mechanics
def apply(m: Mutant, source: str) -> str:
    start = 0
    if m.after:
        start = source.index(m.after)
    if m.count == 0:
        end = source.find("\ndef ", start + 1)
        end = len(source) if end < 0 else end
        end2 = source.find("\n@", start + 1)
        if 0 <= end2 < end:
            end = end2
        body = source[start:end]
        if m.old not in body:
            raise LookupError(f"{m.id}: {m.old!r} not found in {m.path} after {m.after!r}")
        return source[:start] + body.replace(m.old, m.new) + source[end:]
    at = source.find(m.old, start)
    if at < 0:
        raise LookupError(f"{m.id}: {m.old!r} not found in {m.path}" + (f" after {m.after!r}" if m.after else ""))
    if not m.after and source.find(m.old, at + 1) >= 0:
        raise LookupError(f"{m.id}: {m.old!r} is not unique in {m.path}; give an anchor")
    return source[:at] + m.new + source[at + len(m.old):]


def make_copy(dest: Path, source: str) -> None:
    """The project's source at ``source`` (a commit, e.g. HEAD; or "worktree" for the files as
    they are now, others' uncommitted edits included) copied to ``dest``."""
    dest.mkdir(parents=True)
    if source == "worktree":
        ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache", "*.nbi", "*.nbc")
        for name in COPIED:
            src = ROOT / name
            if src.is_dir():
                shutil.copytree(src, dest / name, ignore=ignore)
            else:
                shutil.copy2(src, dest / name)
    else:
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", source, *COPIED],
                                 capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    # the installed import names of plugins/ and presets/ (pyproject's package-dir), so that the
    # copy's modules shadow the editable install's
    (dest / "flamecli_plugins").symlink_to("plugins")
    (dest / "flamecli_presets").symlink_to("presets")


def original(path: str, source: str) -> str:
    if source == "worktree":
        return (ROOT / path).read_text()
    return subprocess.run(["git", "-C", str(ROOT), "show", f"{source}:{path}"], capture_output=True, text=True,
                          check=True).stdout


def environment(copy: Path, jit: bool) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(copy) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["NUMBA_CACHE_DIR"] = str(copy / ".numba_cache")
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    if jit:
        env.pop("NUMBA_DISABLE_JIT", None)
    else:
        env["NUMBA_DISABLE_JIT"] = "1"
    return env


def check_imports_from(copy: Path, env: dict[str, str]) -> None:
    code = ("import flamecli, flamecli.sph.pbf, flamecli.sph.pairs, flamecli_plugins.thermal.solvers as t,"
            " flamecli_presets as pr; print(flamecli.sph.pbf.__file__); print(flamecli.sph.pairs.__file__);"
            " print(t.__file__); print(pr.__file__)")
    out = subprocess.run([sys.executable, "-c", code], cwd=copy, env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    for path in out:
        if not Path(path).resolve().is_relative_to(copy.resolve()):
            raise SystemExit(f"the copy imports {path}, not its own source: refusing to run mutants")


def run_tests(copy: Path, env: dict[str, str], tests: list[str], timeout: float) -> tuple[str, str, float]:
    """('killed' | 'survived' | 'timeout', first failing test or '', seconds)."""
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-o", "addopts=",
           "--rootdir", str(copy), *tests]
    start = time.perf_counter()
    try:
        res = subprocess.run(cmd, cwd=copy, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", f"no result within {timeout:.0f} s", time.perf_counter() - start
    seconds = time.perf_counter() - start
    if res.returncode == 0:
        return "survived", "", seconds
    failed = [line.split(" ")[1] for line in res.stdout.splitlines() if line.startswith(("FAILED ", "ERROR "))]
    if res.returncode not in (1, 2) or not failed:
        tail = (res.stdout + res.stderr).strip().splitlines()[-3:]
        return "killed", "pytest exit %d: %s" % (res.returncode, " / ".join(tail)), seconds
    return "killed", failed[0], seconds


def test_args(m: Mutant | None, override: str | None) -> list[str]:
    if override:
        return shlex.split(override)
    return list(BASE_TESTS + HEAT_TESTS) if m is None else list(m.tests)


# --------------------------------------------------------------------------- report
def write_report(path: Path, rows: list[dict], args, baseline: dict | None) -> None:
    killed = [r for r in rows if r["status"] in ("killed", "timeout")]
    survived = [r for r in rows if r["status"] == "survived"]
    mode = "compiled (numba JIT, a cache directory per copy)" if args.jit else "uncompiled (`NUMBA_DISABLE_JIT=1`)"
    lines = [
        "# Mutation check of the physics",
        "",
        "Made by `python scripts/mutation.py` (see its docstring); do not edit by hand.",
        "Each mutant is one deliberate error in the physics, applied to a copy of the source under a",
        f"scratch directory (source: the commit named in each row); the tests then run on the copy, kernels " + mode + ".",
        "Tests run: " + ("`" + args.tests + "`" if args.tests else
                         "`" + " ".join(BASE_TESTS) + "`, plus `" + " ".join(HEAT_TESTS) +
                         "` for mutants of heat.py and plugins/thermal/solvers.py") +
        ", with `-x` (the first failing test is named below). Every one of them is part of the fast",
        "suite (`-m \"not slow\"`), so a mutant killed here is killed by the fast suite.",
        "",
        f"**{len(rows)} mutants: {len(killed)} killed, {len(survived)} survived"
        + (f" ({sum(r['id'] in EQUIVALENT for r in survived)} explained as equivalent)" if survived else "")
        + ".** Unmutated copy: "
        + (f"all tests pass ({baseline['seconds']:.0f} s, {baseline['rev']})." if baseline else "not run.")
        + " The result column gives each"
        " mutant's run time and the commit it was made from.",
        "",
        *[f"Rows from {', '.join(sorted({r['rev'] for r in rows if r.get('baseline') == note}))}: "
          f"unmutated copy {note}." for note in sorted({r["baseline"] for r in rows if r.get("baseline")})],
        "",
        "Scope: the mutants cover the PBF and velocity stages as the solver runs them: the pair kernels of",
        "`flamecli/sph/pairs.py` (density constraint, the density that keeps the pairs' weights, XSPH,",
        "vorticity, confinement; `pairs-*`) and the other stages in `flamecli/sph/pbf.py` (boundary volumes,",
        "the direct density, external force, prediction, Jacobi update, velocity; `pbf-*`); the SPH kernels",
        "(`flamecli/sph/kernels.py`), the heat operator's assembly (`flamecli/sph/heat.py`), the explicit",
        "scheme (`plugins/thermal/solvers.py`) and the solver's own stages (`flamecli/solver.py`: emission,",
        "the external force's call, the floor, cooling, deletion). Until 9b948a9 the PBF and velocity",
        "mutants (`pbf-lambda-*`, `pbf-delta-*`, `pbf-xsph-*`, `pbf-vort-*`, `pbf-conf-*`, `pbf-C-sign`)",
        "mutated the direct forms in pbf.py, which production no longer ran; those forms are now",
        "tests/sph/pbf_before.py, and the mutants are the `pairs-*` rows. Not mutated here: the CG/AMG",
        "solvers' internals (guarded by tests/sph/test_heat.py's agreement with a dense solve), the",
        "neighbour searches (guarded by their bit-for-bit agreement with brute force), measurement,",
        "control, mappers and rendering.",
        "",
        "| mutant | file | eq. | the error | result | killed by |",
        "|---|---|---|---|---|---|",
    ]
    by_id = {m.id: m for m in MUTANTS}
    for r in rows:
        m = by_id[r["id"]]
        result = f"{r['status']} ({r['seconds']:.0f} s, {r['rev']})"
        lines.append(f"| `{m.id}` | {m.path} | {m.equation} | {m.what} | {result} | {r['detail'] or '-'} |")
    earlier = [r for r in rows if r.get("history")]
    if earlier:
        lines += ["", "## Survivors of earlier runs, killed by tests added since", ""]
        for r in earlier:
            lines.append(f"- `{r['id']}`: {'; '.join(r['history'])}; killed at {r['rev']} by {r['detail']}")
    lines += ["", "## Survivors", ""]
    if not survived:
        lines.append("None.")
    for r in survived:
        reason = EQUIVALENT.get(r["id"], "**unexplained: add a test that kills it, or explain why it is equivalent**")
        lines.append(f"- `{r['id']}`: {reason}")
    lines.append("")
    path.write_text("\n".join(lines))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", action="append", default=[], help="run mutants whose id starts with this (repeatable)")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    ap.add_argument("--jit", action="store_true", help="compile the kernels (a numba cache per copy) instead of "
                                                        "NUMBA_DISABLE_JIT=1")
    ap.add_argument("--tests", default=None, help="pytest arguments instead of the per-mutant physics tests")
    ap.add_argument("--timeout", type=float, default=2400.0, help="seconds per run before a mutant counts as killed "
                    "(the unmutated run must finish within it too; the machine may be busy)")
    ap.add_argument("--report", default=str(DEFAULT_REPORT), help="where to write the report")
    ap.add_argument("--scratch", default=None, help="directory for the copies (default: a new one under /tmp)")
    ap.add_argument("--keep", action="store_true", help="keep the copies")
    ap.add_argument("--skip-baseline", action="store_true", help="do not rerun the unmutated copy's tests")
    ap.add_argument("--fresh", action="store_true", help="forget earlier results (else --only runs merge into them)")
    ap.add_argument("--source", default="HEAD", help="the commit to mutate (default HEAD), or 'worktree' for the "
                                                     "files as they are now")
    ap.add_argument("--report-only", action="store_true", help="rewrite the report from the stored results")
    args = ap.parse_args(argv)
    if args.report_only:
        results = RESULTS if Path(args.report) == DEFAULT_REPORT else Path(args.report).with_suffix(".results.json")
        merged = json.loads(results.read_text())
        write_report(Path(args.report), [merged[m.id] for m in MUTANTS if m.id in merged], args,
                     merged.get("_baseline"))
        return 0
    mutants = [m for m in MUTANTS if not args.only or any(m.id.startswith(p) for p in args.only)]
    if args.list:
        for m in mutants:
            print(f"{m.id:28s} {m.path:20s} eq. {m.equation:10s} {m.what}")
        return 0
    if args.source != "worktree":  # one commit for the whole run, even if others commit meanwhile
        args.source = subprocess.run(["git", "-C", str(ROOT), "rev-parse", args.source], capture_output=True,
                                     text=True, check=True).stdout.strip()
    rev = args.source[:10]
    for m in mutants:  # fail before any work when a mutant no longer matches the source
        apply(m, original(m.path, args.source))
    scratch = Path(args.scratch or tempfile.mkdtemp(prefix="flamecli-mutation-"))
    scratch.mkdir(parents=True, exist_ok=True)
    if scratch.resolve().is_relative_to(ROOT.resolve()):
        raise SystemExit("the scratch directory must lie outside the working tree")
    rows = []
    try:
        base = scratch / "baseline"
        make_copy(base, args.source)
        env = environment(base, args.jit)
        check_imports_from(base, env)
        if args.skip_baseline:
            baseline = None
        else:
            status, detail, seconds = run_tests(base, env, test_args(None, args.tests), args.timeout)
            print(f"baseline: {'pass' if status == 'survived' else status} {detail} ({seconds:.0f} s)", flush=True)
            if status != "survived":
                raise SystemExit("the unmutated copy fails its tests: fix that first")
            baseline = {"seconds": round(seconds, 1), "rev": rev, "jit": args.jit}
        for m in mutants:
            copy = scratch / m.id
            make_copy(copy, args.source)
            target = copy / m.path
            target.write_text(apply(m, target.read_text()))
            status, detail, seconds = run_tests(copy, environment(copy, args.jit), test_args(m, args.tests),
                                                args.timeout)
            rows.append({"id": m.id, "status": status, "detail": detail, "seconds": round(seconds, 1), "rev": rev,
                         "jit": args.jit})
            print(f"{m.id:28s} {status:9s} {seconds:5.0f} s  {detail}", flush=True)
            if not args.keep:
                shutil.rmtree(copy, ignore_errors=True)
    finally:
        if not args.keep:
            shutil.rmtree(scratch, ignore_errors=True)
    results = RESULTS if Path(args.report) == DEFAULT_REPORT else Path(args.report).with_suffix(".results.json")
    merged = json.loads(results.read_text()) if results.exists() and not args.fresh else {}
    for r in rows:  # remember a survivor that a later run (with a new test) kills
        prev = merged.get(r["id"])
        history = list(prev.get("history", [])) if prev else []
        if prev and prev["status"] == "survived" and r["status"] != "survived":
            history.append(f"survived at {prev['rev']}")
        if history:
            r["history"] = history
        merged[r["id"]] = r
    if baseline is not None:
        merged["_baseline"] = baseline
    results.write_text(json.dumps(merged, indent=1) + "\n")
    rows = [merged[m.id] for m in MUTANTS if m.id in merged]
    write_report(Path(args.report), rows, args, merged.get("_baseline"))
    unexplained = [r["id"] for r in rows if r["status"] == "survived" and r["id"] not in EQUIVALENT]
    print(f"{len(rows)} mutants, {sum(r['status'] != 'survived' for r in rows)} killed, "
          f"{len(unexplained)} unexplained survivors; report: {args.report}")
    return 1 if unexplained else 0


if __name__ == "__main__":
    sys.exit(main())
