"""Parameter declarations: one declaration, clear refusals naming the key and the range."""
import pytest

from flamecli.config.params import BadInput, Param, ParamSpace
from flamecli.config.scene import CORE_PARAMS, KNOB_SPACE, Scene, full_space


def test_every_core_param_is_fully_declared():
    for p in CORE_PARAMS:
        assert p.description and p.name
        p.coerce(p.default)  # its own default is allowed


def test_out_of_range_names_key_and_range():
    space = ParamSpace.of([Param("dt", 0.001, "time step", "s", 1e-5, 0.05)])
    with pytest.raises(BadInput) as err:
        space.validate({"dt": 1.0})
    msg = str(err.value)
    assert "'dt'" in msg and "[1e-05, 0.05]" in msg and "s" in msg


def test_unknown_key_is_refused_with_suggestion():
    space = ParamSpace.of([Param("conductivity", 0.5, "k", low=0.0)])
    with pytest.raises(BadInput, match="unknown parameter 'conductivty'.*'conductivity'"):
        space.validate({"conductivty": 1})


@pytest.mark.parametrize("value,kind,expect", [("3", int, 3), ("1e-3", float, 1e-3), ("true", bool, True),
                                               ("off", bool, False), (2.0, int, 2)])
def test_coercion_from_strings(value, kind, expect):
    p = Param("x", expect, "x", kind=kind, low=None if kind is bool else -10, high=None if kind is bool else 10)
    assert p.coerce(value) == expect


@pytest.mark.parametrize("value", ["abc", "nan", "inf", 2.5])
def test_bad_numbers_refused(value):
    p = Param("n", 1, "count", kind=int, low=0, high=10)
    with pytest.raises(BadInput):
        p.coerce(value)


def test_choice_param():
    p = Param("mode", "rest", "m", choices=("rest", "sph"))
    assert p.coerce("sph") == "sph"
    with pytest.raises(BadInput, match="one of 'rest', 'sph'"):
        p.coerce("other")


def test_plugin_params_are_prefixed(registry):
    space = full_space(registry)
    for key in ("cg.rtol", "cg.maxiter", "amg.rtol", "amg.maxiter", "thesis.tau"):
        assert key in space


def test_knobs_out_of_range_refused():
    with pytest.raises(BadInput, match="'height'.*\\[0, 1\\]"):
        Scene().with_changes(knobs={"height": 1.2})
    with pytest.raises(BadInput, match="unknown parameter 'heigth'"):
        KNOB_SPACE.validate({"heigth": 0.2})


def test_override_wins_over_mapper(registry):
    scene = Scene().with_changes(knobs={"height": 1.0}, overrides={"cooling_rate": 1234.0})
    res = scene.resolve(registry)
    assert res["cooling_rate"] == 1234.0 and res.source["cooling_rate"] == "override"
    assert res.source["buoyancy"] == "mapper"


def test_inconsistent_temperatures_refused(registry):
    with pytest.raises(BadInput, match="burnout_temperature"):
        Scene().with_changes(overrides={"burnout_temperature": 1200}).resolve(registry)


def test_unknown_plugin_refused(registry):
    with pytest.raises(BadInput, match="unknown thermal plugin 'magic'.*available: .*cg"):
        Scene().with_changes(plugins={"thermal": "magic"}).resolve(registry)
