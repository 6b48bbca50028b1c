"""Calibration: monotone fits, interaction compensation, stale calibrations reported, and the
shipped calibration keeps the knobs monotone (a reduced linearity check)."""
import json

import numpy as np
import pytest

from flamecli.lab import calibration as cal
from flamecli.lab import calibration_refine as refinement
from flamecli.config.params import BadInput
from flamecli.config.presets import load_preset
from flamecli.config.scene import KNOBS, Scene, to_scene_units


def test_isotonic_is_monotone_and_identity_on_monotone_input():
    rng = np.random.default_rng(0)
    y = np.linspace(1, 0, 9) + rng.normal(0, 0.1, 9)
    dec = cal.isotonic(y, increasing=False)
    assert np.all(np.diff(dec) <= 1e-15)
    inc = cal.isotonic(np.arange(5.0), increasing=True)
    np.testing.assert_array_equal(inc, np.arange(5.0))
    # least squares: the mean is preserved by pooling
    assert dec.sum() == pytest.approx(y.sum())


def model(knobs):
    """A known separable truth: each parameter's own curve times the others' factors."""
    return {
        "cooling_rate": 9000.0 * (1 - 0.6 * knobs["height"]) * (1 + 0.3 * (knobs["spread"] - 0.5)),
        "buoyancy": 0.4 * (1 - 0.7 * knobs["spread"]) * (1 + 0.1 * (knobs["volume"] - 0.5)),
        "vorticity": 0.03 * knobs["turbulence"] - 0.004 * (knobs["height"] - 0.5) + 0.005,
    }


def synthetic_runs(points=6):
    runs = []
    for k in KNOBS:
        for v in np.linspace(0, 1, points):
            knobs = {q: 0.5 for q in KNOBS}
            knobs[k] = float(v)
            runs.append({"knob": k, "value": float(v), "params": model(knobs)})
    return runs


def test_fit_recovers_a_separable_model():
    data = cal.fit(synthetic_runs(), {"conductivity": 0.5}, {"emission_per_area": 1.2e5})
    rng = np.random.default_rng(2)
    for _ in range(30):
        knobs = dict(zip(KNOBS, rng.uniform(0, 1, 4)))
        got, want = cal.evaluate(data, knobs), model(knobs)
        for p in want:
            assert got[p] == pytest.approx(want[p], rel=0.03), (p, knobs)


def test_fit_enforces_monotone_own_curves():
    runs = synthetic_runs()
    for r in runs:  # a noisy bump in the height curve
        if r["knob"] == "height" and r["value"] == pytest.approx(0.6):
            r["params"]["cooling_rate"] *= 1.5
    data = cal.fit(runs, {}, {"emission_per_area": 1.0})
    y = data["curves"]["cooling_rate"]["y"]
    assert np.all(np.diff(y) <= 0)


def test_stale_calibration_is_reported(tmp_path, capsys, registry):
    import warnings

    resolved = Scene().with_changes(plugins={"mapper": "thesis"}).resolve(registry)
    data = cal.fit(synthetic_runs(), cal.fingerprint(resolved.params), {"emission_per_area": 1.2e5})
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(data))
    scene = Scene().with_changes(plugins={"mapper": "calibrated"}, overrides={"calibrated.file": str(path)})
    with warnings.catch_warnings():
        warnings.simplefilter("error", cal.CalibrationWarning)
        scene.resolve(registry)  # matching settings: silent
    stale = scene.with_changes(overrides={"conductivity": 3.0})
    with pytest.warns(cal.CalibrationWarning) as caught:
        res = stale.resolve(registry)
    # named in seconds, as the user set it (the default 0.1 in the thesis's time is 0.01 W/(m K))
    assert "conductivity: calibrated for 0.01, scene has 3" in str(caught[0].message)
    assert any("conductivity" in w for w in res.warnings)
    assert capsys.readouterr().err == ""  # the library warns; only the CLI prints
    with pytest.raises(BadInput, match="conductivity"):
        stale.with_changes(overrides={"calibrated.strict": True}).resolve(registry)


def test_a_calibration_rewritten_in_place_is_read_anew(tmp_path, registry):
    """No stale cache: the mapper reads the file's current contents under the same name."""
    resolved = Scene().with_changes(plugins={"mapper": "thesis"}).resolve(registry)
    path = tmp_path / "cal.json"
    scene = Scene().with_changes(plugins={"mapper": "calibrated"}, overrides={"calibrated.file": str(path)})
    seen = []
    for rate in (1.2e5, 2.4e5):
        data = cal.fit(synthetic_runs(), cal.fingerprint(resolved.params), {"emission_per_area": rate})
        path.write_text(json.dumps(data))
        seen.append(scene.resolve(registry)["emission_rate"])
    assert seen[1] == pytest.approx(2 * seen[0])


def test_the_cli_prints_a_stale_calibration_once(tmp_path):
    from click.testing import CliRunner

    from flamecli.cli.flame import main

    data = cal.load()
    data["fingerprint"] = {**data["fingerprint"], "conductivity": 3.0}
    path = tmp_path / "other.json"
    path.write_text(json.dumps(data))
    res = CliRunner().invoke(main, ["simulate", "--steps", "1", "--calibration", str(path), "--quiet"])
    assert res.exit_code == 0, res.output
    assert res.stderr.count("flamecli: warning: calibration") == 1 and "conductivity" in res.stderr


def test_a_preset_accepts_the_settings_it_changes_on_purpose(registry):
    import warnings

    from flamecli.config.presets import load_preset

    off = load_preset("default").with_changes(overrides={"conductivity": 0.002})
    with pytest.warns(cal.CalibrationWarning, match="conductivity"):
        off.resolve(registry)
    accepted = off.with_changes(overrides={"conductivity": 0.002, "calibrated.accept": "conductivity"})
    with warnings.catch_warnings():
        warnings.simplefilter("error", cal.CalibrationWarning)
        accepted.resolve(registry)  # no warning for the accepted setting ...
    with pytest.warns(cal.CalibrationWarning, match="xsph"):  # ... but for any other
        accepted.with_changes(overrides={"conductivity": 0.002, "calibrated.accept": "conductivity",
                                         "xsph": 0.003}).resolve(registry)
    with pytest.raises(BadInput, match="calibrated.accept: nonsense is not a setting"):
        off.with_changes(overrides={"calibrated.accept": "nonsense"}).resolve(registry)
    with warnings.catch_warnings():  # the shipped candle says what it changes
        warnings.simplefilter("error", cal.CalibrationWarning)
        load_preset("candle").resolve(registry)


def test_missing_calibration_file_is_bad_input(registry):
    scene = Scene().with_changes(plugins={"mapper": "calibrated"}, overrides={"calibrated.file": "/no/such.json"})
    with pytest.raises(BadInput, match="does not exist"):
        scene.resolve(registry)


def shipped_available():
    return cal.default_path().is_file()


@pytest.mark.skipif(not shipped_available(), reason="no shipped calibration yet")
@pytest.mark.parametrize("others", [0.2, 0.5, 0.8])
def test_shipped_calibration_is_monotone_in_every_knob(others):
    data = cal.load()
    grid = np.linspace(0, 1, 21)
    for param, curve in data["curves"].items():
        knob = curve["knob"]
        values = []
        for v in grid:
            knobs = {k: others for k in KNOBS}
            knobs[knob] = float(v)
            values.append(cal.evaluate(data, knobs)[param])
        d = np.diff(values)
        assert np.all(d >= -1e-12) if cal.INCREASING[param] else np.all(d <= 1e-12), (param, others)


@pytest.mark.slow
@pytest.mark.skipif(not shipped_available(), reason="no shipped calibration yet")
def test_reduced_linearity_check_height():
    from flamecli.lab.measure import line_fit, measure

    base = load_preset("default").with_changes(plugins={"mapper": "calibrated"})
    ly = [measure(base.with_changes(knobs={"height": v}), seeds=1)["size"]["ly"] for v in (0.0, 0.5, 1.0)]
    assert ly[0] < ly[1] < ly[2]
    fit = line_fit([0.0, 0.5, 1.0], ly)
    assert fit["max_deviation"] < 0.15, ly


def test_grid_captures_interactions_a_separable_model_cannot():
    import itertools

    levels = [0.0, 0.5, 1.0]

    def truth(k):  # cooling needs depend on height and spread together (not separable)
        base = model(k)
        base["cooling_rate"] *= 1 + 0.4 * k["height"] * k["spread"]
        return base

    runs = synthetic_runs()
    for r in runs:
        knobs = {q: 0.5 for q in KNOBS}
        knobs[r["knob"]] = r["value"]
        r["params"] = truth(knobs)
    data = cal.fit(runs, {}, {"emission_per_area": 1.0})
    grid_runs = [{"knobs": dict(zip(KNOBS, c)), "params": truth(dict(zip(KNOBS, c)))}
                 for c in itertools.product(levels, repeat=4)]
    data["grid"] = cal.grid_table(grid_runs, levels)
    corner = {"volume": 0.0, "height": 1.0, "spread": 1.0, "turbulence": 0.0}
    got = cal.evaluate(data, corner)["cooling_rate"]
    assert got == pytest.approx(truth(corner)["cooling_rate"], rel=0.01)
    separable = cal.evaluate({k: v for k, v in data.items() if k != "grid"}, corner)["cooling_rate"]
    assert abs(separable / truth(corner)["cooling_rate"] - 1) > 0.05  # what the grid fixes


def synthetic_grid_calibration():
    import itertools

    levels = [0.0, 0.5, 1.0]
    data = cal.fit(synthetic_runs(), {}, {"emission_per_area": 1.0})
    grid_runs = [{"knobs": dict(zip(KNOBS, c)), "params": model(dict(zip(KNOBS, c)))}
                 for c in itertools.product(levels, repeat=4)]
    data["grid"] = cal.grid_table(grid_runs, levels)
    return data


def test_refinement_table_corrects_exactly_at_its_node():
    data = synthetic_grid_calibration()
    node = {"volume": 0.0, "height": 1.0, "spread": 0.5, "turbulence": 0.0}
    before = cal.evaluate(data, node)
    shape = (3, 3, 3, 3)
    tables = {p: np.zeros(shape) for p in cal.OWNER}
    tables["cooling_rate"][0, 2, 1, 0] = np.log(1.1)  # x1.1 at that node
    tables["vorticity"][0, 2, 1, 0] = 0.002  # +0.002 there
    data["refine"] = {"levels": [0.0, 0.5, 1.0], "corrections": {p: t.tolist() for p, t in tables.items()}}
    after = cal.evaluate(data, node)
    assert after["cooling_rate"] == pytest.approx(1.1 * before["cooling_rate"])
    assert after["vorticity"] == pytest.approx(before["vorticity"] + 0.002)
    assert after["buoyancy"] == pytest.approx(before["buoyancy"])
    far = {"volume": 1.0, "height": 0.0, "spread": 0.0, "turbulence": 1.0}
    assert cal.evaluate(data, far) == pytest.approx(cal.evaluate({**data, "refine": None}, far))
    halfway = {**node, "height": 0.75}  # multilinear between nodes
    no_refine = cal.evaluate({**data, "refine": None}, halfway)
    assert cal.evaluate(data, halfway)["vorticity"] == pytest.approx(no_refine["vorticity"] + 0.001)


def test_a_refinement_that_reverses_a_knob_is_held_monotone():
    """A noisy refinement table (x1.6 cooling at one node of height 0.5: more cooling, a
    shorter flame, at a higher knob than 0) must not make the height knob reverse: the
    mapper holds each parameter monotone in its own knob, and leaves it alone elsewhere."""
    data = synthetic_grid_calibration()
    tables = {p: np.zeros((3, 3, 3, 3)) for p in cal.OWNER}
    tables["cooling_rate"][1, 1, 1, 1] = np.log(1.6)
    data["refine"] = {"levels": [0.0, 0.5, 1.0], "corrections": {p: t.tolist() for p, t in tables.items()}}
    line = [cal.evaluate(data, {**dict.fromkeys(KNOBS, 0.5), "height": float(v)})["cooling_rate"]
            for v in np.linspace(0, 1, 41)]
    raw = [cal._raw(data, "cooling_rate", dict.fromkeys(KNOBS, 0.5), np.array([v]))[0] for v in np.linspace(0, 1, 41)]
    assert np.any(np.diff(raw) > 0)  # the table alone would reverse the knob ...
    assert np.all(np.diff(line) <= 0)  # ... the mapper does not
    assert line[0] == raw[0] and line[-1] == raw[-1]  # the ends, monotone already, are untouched
    far = {"volume": 0.0, "height": 0.3, "spread": 1.0, "turbulence": 0.0}  # no reversal there
    assert cal.evaluate(data, far)["cooling_rate"] == cal._raw(data, "cooling_rate", far, np.array([0.3]))[0]


@pytest.fixture
def refine_on(tmp_path, monkeypatch):
    """``refine_on(data, plant, **kw)``: one :func:`refinement.refine` pass of ``data`` (default
    preset, 1 seed, in-process) with ``plant(args)`` standing in for the measurement."""
    import flamecli.lab.measure as m

    counter = iter(range(1000))

    def path_for(d):
        path = tmp_path / f"c{next(counter)}.json"
        path.write_text(json.dumps(d))
        return path

    def run(data, plant, **kw):
        monkeypatch.setattr(m, "_measure_point", plant)
        return refinement.refine(data, load_preset("default"), 1, 1, path_for, **kw)

    return run


def offset_plant(calls, spread=0.0, swirl=0.0):
    """A flame on every target but spread and swirl, off by these; records the knobs asked for."""
    from flamecli.config import targets as tg

    def plant(args):
        k = dict(args[0].knobs)
        calls.append(k)
        want = tg.targets(k)
        return {"size": {"width": want["width"], "ly": want["ly"], "spread": want["spread"] + spread},
                "turbulence_metric": want["turbulence_metric"] + swirl}

    return plant


def test_refinement_passes_converge_on_a_plant_the_calibration_gets_wrong(refine_on):
    """A synthetic plant whose true needs differ from the calibration by up to ~10%, and whose
    sensitivities differ from the ones read off the curves by 20-30%: the Newton passes pull
    every grid node onto its targets."""
    import math

    from flamecli.config import targets as tg

    data = synthetic_grid_calibration()
    start = json.loads(json.dumps(data))

    def truth(k):  # what the flame really needs at knobs k
        p = cal.evaluate(start, k)
        p["cooling_rate"] *= math.exp(0.1 * (k["height"] - 0.5) * (k["volume"] - 0.3))
        p["buoyancy"] *= math.exp(0.08 * math.sin(3 * (k["spread"] + k["turbulence"])))
        p["vorticity"] += 0.002 * (k["height"] - 0.5)
        return p

    def plant(args):
        scene = args[0]
        k = dict(scene.knobs)
        used = cal.evaluate(json.loads(open(scene.overrides["calibrated.file"]).read()), k)
        need, want, s = truth(k), tg.targets(k), refinement.sensitivities(start, k)
        ly = want["ly"] * (used["cooling_rate"] / need["cooling_rate"]) ** (1.3 * s["cooling_rate"]) \
            * (used["buoyancy"] / need["buoyancy"]) ** 0.7
        spread = want["spread"] + 1.2 * s["buoyancy"] * math.log(used["buoyancy"] / need["buoyancy"])
        swirl = want["turbulence_metric"] + 0.8 * s["vorticity"] * (used["vorticity"] - need["vorticity"])
        return {"size": {"width": want["width"], "ly": ly, "spread": spread}, "turbulence_metric": swirl}

    passes = [refine_on(data, plant) for _ in range(4)]  # each: residuals before it
    for metric in ("ly", "spread", "turbulence_metric"):
        first, last = passes[0][metric]["rms"], passes[-1][metric]["rms"]
        assert first > 0.01, metric  # the plant really is off at the start
        assert last < 0.2 * first, (metric, [p[metric]["rms"] for p in passes])
    assert data["refine"]["passes"] == 4 and len(data["refine"]["last_pass"]) == 81


def coupled_plant(start, jacobian_at):
    """A linear flame: (log ly, spread, swirl) = targets + J(knobs) (x_used - x_needed), x =
    (log c, log beta, eps), J coupling every parameter to every metric, and the needs off the
    calibration ``start`` by a few per cent.  Honours parameter overrides (the Jacobian
    measurement's central differences)."""
    import math

    from flamecli.config import targets as tg

    def x(p):
        return np.array([math.log(p["cooling_rate"]), math.log(p["buoyancy"]), p["vorticity"]])

    def plant(args):
        scene = args[0]
        k = dict(scene.knobs)
        used = cal.evaluate(json.loads(open(scene.overrides["calibrated.file"]).read()), k)
        # overrides are in the scene's units (seconds, its resolution), the mapper's in the thesis's time
        given = {p: v for p, v in scene.overrides.items() if p in refinement.STEP_PARAMS}
        used.update(to_scene_units(given, scene.resolve().params, inverse=True))
        need = cal.evaluate(start, k)
        need["cooling_rate"] *= math.exp(0.05 * (k["height"] - 0.5))
        need["buoyancy"] *= math.exp(0.1 * (k["spread"] - 0.3))
        need["vorticity"] += 0.001 * (k["turbulence"] - 0.5)
        want = tg.targets(k)
        m = refinement._step_metrics(want) + jacobian_at(k) @ (x(used) - x(need))
        return {"size": {"width": want["width"], "ly": math.exp(m[0]), "spread": m[1]}, "turbulence_metric": m[2]}

    return plant


def test_measured_jacobian_is_recovered_and_one_pass_with_it_lands_on_every_node(refine_on, tmp_path, monkeypatch):
    """On a plant whose every parameter moves every metric (as measured: cooling moves the
    spread as much as buoyancy does), the central differences recover its Jacobian at each
    point, interpolation between the points is linear in the knobs' mean, and one Newton
    pass with it puts every node on its targets, where the curves' secants leave it off."""
    import flamecli.lab.measure as m

    data = synthetic_grid_calibration()
    start = json.loads(json.dumps(data))
    low = np.array([[-2.0, 0.8, 0.4], [-0.02, -0.015, 0.6], [-0.3, 0.2, 50.0]])
    high = np.array([[-1.5, 0.9, 0.0], [-0.04, -0.02, 1.4], [-0.3, 0.3, 80.0]])
    means = [float(np.mean(list(p.values()))) for p in refinement.JACOBIAN_POINTS]

    def jacobian_at(k):
        t = np.clip((np.mean(list(k.values())) - means[0]) / (means[-1] - means[0]), 0, 1)
        return low + t * (high - low)

    plant = coupled_plant(start, jacobian_at)
    monkeypatch.setattr(m, "_measure_point", plant)
    path = tmp_path / "c.json"
    path.write_text(json.dumps(data))
    measured = refinement.measure_jacobian(data, load_preset("default"), 1, 1, lambda d: path)
    for point, matrix in zip(refinement.JACOBIAN_POINTS, measured["matrices"]):
        np.testing.assert_allclose(matrix, jacobian_at(point), rtol=1e-6, atol=1e-9)
    halfway = {k: (a + b) / 2 for (k, a), b in zip(refinement.JACOBIAN_POINTS[0].items(), refinement.JACOBIAN_POINTS[1].values())}
    with_jacobian = {**data, "jacobian": measured}
    np.testing.assert_allclose(refinement.jacobian(with_jacobian, halfway), jacobian_at(halfway), rtol=1e-6)

    secants = json.loads(json.dumps(data))
    refine_on(secants, plant)
    off = refine_on(secants, plant)  # residuals after one pass on the curves' secants
    refine_on(with_jacobian, plant)
    on = refine_on(with_jacobian, plant)  # ... and on the measured Jacobian
    for metric in refinement.STEP_METRICS:
        assert off[metric]["rms"] > 0.005, metric  # the secants miss the coupling
        assert on[metric]["max"] < 1e-3 * off[metric]["rms"], (metric, on, off)
    assert with_jacobian["refine"]["jacobian"] == "measured" and secants["refine"]["jacobian"] == "curve secants"


def test_a_measured_face_at_turbulence_1_takes_over_from_the_diagonal(refine_on, tmp_path, monkeypatch):
    """A plant whose Jacobian at turbulence 1 differs from the diagonal's (vorticity shortens
    the flame there, as the burning pockets do): the face's central differences recover it,
    the lookup is the diagonal's bit for bit up to turbulence 0.8 and the face's at 1, linear
    between, and one fresh pass of the turbulence-1 nodes with it lands them on their
    targets, where the diagonal's matrix leaves them off; the other nodes keep their counts."""
    import flamecli.lab.measure as m

    data = synthetic_grid_calibration()
    start = json.loads(json.dumps(data))
    diag = np.array([[-1.8, 0.85, 0.2], [-0.03, -0.015, 1.0], [-0.3, 0.25, 60.0]])
    face = np.array([[-1.2, 0.5, -8.0], [-0.01, -0.004, 0.3], [-0.2, 0.1, 30.0]])

    def jacobian_at(k):
        w = np.clip((k["turbulence"] - 0.8) / 0.2, 0.0, 1.0)
        return (1 - w) * diag + w * face

    plant = coupled_plant(start, jacobian_at)
    monkeypatch.setattr(m, "_measure_point", plant)
    path = tmp_path / "c.json"
    path.write_text(json.dumps(data))
    measured = refinement.measure_jacobian(data, load_preset("default"), 1, 1, lambda d: path)
    on_face = refinement.measure_jacobian(data, load_preset("default"), 1, 1, lambda d: path,
                                          points=refinement.face_points(1.0))
    assert all(p["turbulence"] == 1.0 for p in on_face["points"])
    for matrix in on_face["matrices"]:
        np.testing.assert_allclose(matrix, face, rtol=1e-6, atol=1e-9)
    with_face = {**data, "jacobian": {**measured, "face": on_face}}
    diagonal_only = {**data, "jacobian": measured}
    knobs = {"volume": 0.3, "height": 0.7, "spread": 0.1}
    for t in (0.0, 0.5, 0.8):
        assert np.array_equal(refinement.jacobian(with_face, {**knobs, "turbulence": t}),
                              refinement.jacobian(diagonal_only, {**knobs, "turbulence": t}))
    np.testing.assert_allclose(refinement.jacobian(with_face, {**knobs, "turbulence": 1.0}), face, rtol=1e-6)
    np.testing.assert_allclose(refinement.jacobian(with_face, {**knobs, "turbulence": 0.9}),
                               (refinement.jacobian(with_face, {**knobs, "turbulence": 1.0})
                                + refinement.jacobian(with_face, {**knobs, "turbulence": 0.8})) / 2, rtol=1e-9)

    refine_on(with_face, plant)
    refine_on(diagonal_only, plant)  # every node measured once on each
    only = {"turbulence": [1.0]}
    off = refine_on(diagonal_only, plant, only=only, fresh=True)  # residuals after a pass on the diagonal
    counts = np.array(with_face["refine"]["counts"])
    refine_on(with_face, plant, only=only, fresh=True)
    on = refine_on(with_face, plant, only=only, fresh=True)
    for metric in refinement.STEP_METRICS:
        assert off[metric]["rms"] > 0.005, metric  # the diagonal's matrix misses the face
        assert on[metric]["max"] < 1e-3 * off[metric]["rms"], (metric, on, off)
    after = np.array(with_face["refine"]["counts"])
    np.testing.assert_array_equal(after[..., :2], counts[..., :2])  # fresh left the others' counts
    assert np.all(after[..., 2] == 1)


def test_jacobian_stencil_stays_in_the_vorticity_range(tmp_path, monkeypatch):
    """Where the mapped vorticity is under half the stencil's step, the central difference is
    shifted up instead of asking for a negative vorticity (out of range: the run failed),
    and still recovers the derivative of a linear plant."""
    import flamecli.lab.measure as m

    data = synthetic_grid_calibration()
    start = json.loads(json.dumps(data))
    curve = data["curves"]["vorticity"]
    curve["y"] = [1e-4 * v / max(curve["y"]) for v in curve["y"]]  # all far under the step
    for table in data["compensation"]["vorticity"].values():
        table[:2] = [0.0, 0.0]
    J = np.array([[-1.8, 0.85, 0.2], [-0.03, -0.015, 1.0], [-0.3, 0.25, 60.0]])
    plant = coupled_plant(start, lambda k: J)
    asked = []

    def recording(args):
        asked.append(args[0].overrides.get("vorticity"))
        return plant(args)

    monkeypatch.setattr(m, "_measure_point", recording)
    path = tmp_path / "c.json"
    path.write_text(json.dumps(data))
    measured = refinement.measure_jacobian(data, load_preset("default"), 1, 1, lambda d: path)
    values = [v for v in asked if v is not None]
    assert values and min(values) >= 0.0
    for matrix in measured["matrices"]:
        np.testing.assert_allclose(matrix, J, rtol=1e-6, atol=1e-9)


def test_refinement_of_a_subset_of_nodes_leaves_the_others(refine_on):
    data = synthetic_grid_calibration()
    calls = []
    plant = offset_plant(calls, swirl=0.05)
    refine_on(data, plant)
    first = np.array(data["refine"]["corrections"]["vorticity"])
    calls.clear()
    refine_on(data, plant, only={"height": [0.0], "spread": [0.5, 1.0]})
    assert len(calls) == 3 * 1 * 2 * 3 and all(k["height"] == 0.0 and k["spread"] > 0 for k in calls)
    after = np.array(data["refine"]["corrections"]["vorticity"])
    counts = np.array(data["refine"]["counts"])
    assert np.all(after[:, 0, 1:] < first[:, 0, 1:]) and np.all(counts[:, 0, 1:] == 2)
    np.testing.assert_array_equal(after[:, 1:], first[:, 1:])
    np.testing.assert_array_equal(after[:, 0, 0], first[:, 0, 0])


def test_fresh_refinement_takes_full_steps(refine_on):
    """A second pass moves 1/2 of its step (noise averaging); ``fresh`` counts the nodes as
    never measured, so it moves the whole step."""
    calls = []
    plant = offset_plant(calls, swirl=0.05)  # the refinement never reaches this plant
    runs = {}
    for fresh in (False, True):
        data = synthetic_grid_calibration()
        refine_on(data, plant)
        first = np.array(data["refine"]["corrections"]["vorticity"])
        refine_on(data, plant, fresh=fresh)
        runs[fresh] = np.array(data["refine"]["corrections"]["vorticity"]) - first
        assert np.all(np.array(data["refine"]["counts"]) == (1 if fresh else 2))
    np.testing.assert_allclose(runs[True], 2 * runs[False])
    assert np.all(runs[True] < 0)


def test_refinement_onto_finer_levels_carries_the_corrections_and_measures_only_new_nodes(refine_on):
    from flamecli.config import targets as tg

    data = synthetic_grid_calibration()
    calls = []
    plant = offset_plant(calls, swirl=0.05)  # a flame whose swirl is 0.05 m/s high everywhere
    refine_on(data, plant)
    first = np.array(data["refine"]["corrections"]["vorticity"])
    assert len(calls) == 81 and np.all(first < 0)  # less vorticity at every node
    calls.clear()
    refine_on(data, plant, levels=[0.0, 0.5, 0.75, 1.0], only_new=True)
    assert len(calls) == 4 ** 4 - 3 ** 4  # only the nodes with a knob at 0.75
    assert all(0.75 in k.values() for k in calls)
    after = np.array(data["refine"]["corrections"]["vorticity"])
    old = np.ix_([0, 1, 3], [0, 1, 3], [0, 1, 3], [0, 1, 3])
    np.testing.assert_allclose(after[old], first)  # the nodes measured before keep their corrections
    assert np.all(np.array(data["refine"]["counts"]) == 1)
    node = {"volume": 0.75, "height": 0.5, "spread": 0.0, "turbulence": 1.0}  # a new node: corrected twice
    carried = cal.table_value([0.0, 0.5, 1.0], first.tolist(), node)
    assert after[2, 1, 0, 3] == pytest.approx(carried + refinement.newton_step(data, node, {
        **tg.targets(node), "turbulence_metric": tg.targets(node)["turbulence_metric"] + 0.05})["vorticity"])


def test_refinement_with_a_knobs_own_levels(refine_on):
    data = synthetic_grid_calibration()
    calls = []
    plant = offset_plant(calls, spread=-0.001)  # spread 0.001 short of its target everywhere
    refine_on(data, plant)
    calls.clear()
    levels = {k: [0.0, 0.5, 1.0] for k in KNOBS}
    levels["spread"] = [0.0, 0.25, 0.5, 0.75, 1.0]
    refine_on(data, plant, levels=levels, only_new=True)
    assert len(calls) == 27 * 2 and all(k["spread"] in (0.25, 0.75) for k in calls)
    table = np.array(data["refine"]["corrections"]["buoyancy"])
    assert table.shape == (3, 3, 5, 3) and np.all(table < 0)  # less buoyancy: more spread, everywhere
    node = {"volume": 0.5, "height": 1.0, "spread": 0.25, "turbulence": 0.0}
    assert cal.table_value(data["refine"]["levels"], table.tolist(), node) == pytest.approx(table[1, 2, 1, 0])


def test_calibration_runs_at_resolution_one_whatever_the_preset_renders_at():
    from flamecli.lab.calibration_run import prepare
    from flamecli.config.presets import load_preset

    scene = load_preset("default")
    assert scene.resolve()["resolution"] == 4.0, "the presets render at resolution 4"
    assert prepare(scene).scene.resolve()["resolution"] == 1.0
