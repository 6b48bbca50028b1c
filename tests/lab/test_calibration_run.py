"""``flame calibrate`` as a procedure (flamecli/lab/calibration_run.py): the refinement plan file,
the checks before any work, a resumed run, and the shipped calibration's numbers."""
import json

import pytest
from click.testing import CliRunner

from flamecli.lab import calibration as cal
from flamecli.lab import calibration_run as run
from flamecli.cli.flame import main
from flamecli.config.params import BadInput
from flamecli.config.presets import load_preset
from flamecli.config.scene import KNOBS

# cal.evaluate of the shipped flamecli/data/calibration.json (thesis time), recorded when
# `flame calibrate` moved out of cli.py (updated with each new shipped fit): the file must keep
# loading and mapping to these.
SHIPPED = [
    ({"volume": 0.0, "height": 0.5, "spread": 0.0, "turbulence": 0.0},
     {"cooling_rate": 3776.203203887832, "buoyancy": 0.2487903392889264, "vorticity": 0.004172601413385938}),
    ({"volume": 0.2, "height": 0.25, "spread": 0.75, "turbulence": 0.6},
     {"cooling_rate": 3787.1205923525545, "buoyancy": 0.07713254612757932, "vorticity": 0.016040316552594844}),
    ({"volume": 1.0, "height": 1.0, "spread": 1.0, "turbulence": 1.0},
     {"cooling_rate": 3939.7732058956185, "buoyancy": 0.3127080850350569, "vorticity": 0.02012964697095314}),
    ({"volume": 0.37, "height": 0.81, "spread": 0.12, "turbulence": 0.93},
     {"cooling_rate": 6053.59476901101, "buoyancy": 0.6385079457383096, "vorticity": 0.020832389809003742}),
]
LEVELS = cal.knob_levels([0.0, 0.5, 1.0])


@pytest.mark.parametrize("knobs,expected", SHIPPED)
def test_shipped_calibration_loads_and_gives_the_same_numbers(knobs, expected):
    # to 12 digits, not bit for bit: SciPy's PCHIP can round the last bit differently between
    # releases (a fresh install gave 6990.119947052179 for ...178)
    got = cal.evaluate(cal.load(), knobs)
    assert got.keys() == expected.keys()
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, rel=1e-12, abs=0.0), key


def write(tmp_path, text, name="plan.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_plan_file_levels_a_knobs_own_levels_and_a_subset(tmp_path):
    path = write(tmp_path, "levels = [0, 0.5, 0.75, 1]\nonly_new = true\n[knob_levels]\nspread = [0, 0.25, 0.5, 1]\n"
                           "[only]\nheight = [0, 0.75]\n")
    plan = run.load_plan(path, LEVELS)
    assert plan.levels == {"volume": [0.0, 0.5, 0.75, 1.0], "height": [0.0, 0.5, 0.75, 1.0],
                           "spread": [0.0, 0.25, 0.5, 1.0], "turbulence": [0.0, 0.5, 0.75, 1.0]}
    assert plan.only == {"height": {0.0, 0.75}} and plan.only_new and not plan.fresh
    assert run.plan_from_mapping({}, LEVELS) == run.RefinePlan()  # nothing said: the levels so far


@pytest.mark.parametrize("plan,needle", [
    ({"level": [0, 1]}, "unknown key 'level'; allowed: levels, knob_levels, only, only_new, fresh"),
    ({"levels": [0, 0.5]}, "need at least 0 and 1"),
    ({"levels": "0,1"}, "expected a list of numbers"),
    ({"knob_levels": {"colour": [0, 1]}}, "knob_levels.colour: unknown knob; allowed: volume"),
    ({"only": {"height": [0.3]}}, "only.height = [0.3]: expected levels among the refinement's: [0.0, 0.5, 1.0]"),
    ({"fresh": True, "only_new": True}, "cannot go with only_new"),
    ({"fresh": 1}, "fresh = 1: expected true or false"),
])
def test_bad_plans_are_named(plan, needle):
    with pytest.raises(BadInput) as exc:
        run.plan_from_mapping(plan, LEVELS)
    assert needle in str(exc.value)


@pytest.mark.parametrize("text,needle", [
    ("levels = [0, 1\n", "not valid TOML"),
    ("[only]\nheight = [0.3]\n", "only.height = [0.3]"),
])
def test_calibrate_refuses_a_bad_plan_before_any_work(tmp_path, text, needle):
    res = CliRunner().invoke(main, ["calibrate", "--plan", str(write(tmp_path, text))])
    assert res.exit_code == 2, res.output
    assert needle in res.stderr and "--plan" in res.stderr


def start_file(tmp_path, scene):
    """The shipped calibration, fingerprinted for ``scene`` (so it resumes there)."""
    data = cal.load()
    data["fingerprint"] = cal.fingerprint(scene.with_changes(plugins={"mapper": "thesis"}).resolve().params)
    return write(tmp_path, json.dumps(data), "start.json")


def test_resumed_run_refines_only_the_planned_node(tmp_path, monkeypatch):
    """Resuming from a file skips the controlled runs and the Jacobian the file has; a plan of
    one node measures that node alone and adds one pass (the plant stands in for flames)."""
    import flamecli.lab.measure as m
    from flamecli.config import targets as tg

    scene = load_preset("default")
    start = start_file(tmp_path, scene)
    recorded = json.loads(start.read_text())
    onset = recorded["fingerprint"].pop("surface_cooling_onset")  # a setting added since the file
    recorded["fingerprint"]["surface_cooling"] = 0.0  # and one no longer fingerprinted
    start.write_text(json.dumps(recorded))
    calls = []

    def plant(args):
        calls.append(dict(args[0].knobs))
        want = tg.targets(args[0].knobs)
        return {"size": {"width": want["width"], "ly": want["ly"], "spread": want["spread"]},
                "turbulence_metric": want["turbulence_metric"]}

    monkeypatch.setattr(m, "_measure_point", plant)
    node = {"volume": 0.0, "height": 0.5, "spread": 1.0, "turbulence": 0.5}
    job = run.prepare(scene, run.Settings(check_points=0), plan={"only": {k: [v] for k, v in node.items()}},
                      start_from=start)
    assert job.total == 1 and not job.measures_jacobian
    data, result = run.run(job, 1)
    before = json.loads(start.read_text())
    assert calls == [node]
    assert data["refine"]["passes"] == before["refine"]["passes"] + 1
    assert len(result["refine_residuals"]) == len(before["refine"]["residuals"]) + 1
    assert data["jacobian"] == before["jacobian"] and data["grid"] == before["grid"]
    # the settings it measured with are recorded: the one added, not the one dropped
    assert data["fingerprint"]["surface_cooling_onset"] == onset and "surface_cooling" not in data["fingerprint"]


def test_plan_jacobian_turbulence_is_checked_and_counted():
    scene = load_preset("default")
    for bad in (0.5, 0.8, 1.5, True, "1"):
        with pytest.raises(BadInput, match="jacobian_turbulence"):
            run.prepare(scene, run.Settings(check_points=0), plan={"jacobian_turbulence": bad})
    with pytest.raises(BadInput, match="jacobian_turbulence needs --jacobian-seeds"):
        run.prepare(scene, run.Settings(check_points=0, jacobian_seeds=0), plan={"jacobian_turbulence": 1.0})
    plain = run.prepare(scene, run.Settings(check_points=0))
    job = run.prepare(scene, run.Settings(check_points=0), plan={"jacobian_turbulence": 1.0})
    assert job.measures_face and not plain.measures_face
    assert job.plan.jacobian_turbulence == 1.0 and job.total == plain.total + 6 * 3


def test_prepare_checks_options_before_any_work():
    scene = load_preset("default")
    with pytest.raises(BadInput, match="--grid-levels 1: 0, or at least 2"):
        run.prepare(scene, run.Settings(grid_levels=1))
    with pytest.raises(BadInput, match="--refine needs a grid"):
        run.prepare(scene, run.Settings(grid_levels=0))
    job = run.prepare(scene, run.Settings(points=3, grid_levels=2, refine_passes=2, jacobian_seeds=0, check_points=2))
    assert job.total == 4 * 3 + 2 ** 4 + 2 * 2 ** len(KNOBS) + 2 * 4 * 2
