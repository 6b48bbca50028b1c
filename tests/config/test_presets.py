"""Presets: found as package data, loaded by name or path, broken ones explained."""
import pytest

from flamecli.config.params import BadInput
from flamecli.config.presets import list_presets, load_preset, normalise, preset_from_dict, to_toml


def test_builtin_presets_listed_with_descriptions():
    items = {p["key"]: p for p in list_presets()}
    assert {"default", "thesis"} <= set(items)
    assert all(p["description"] for p in items.values())


@pytest.mark.parametrize("name", ["thesis", "THESIS", " Thesis "])
def test_names_are_case_insensitive(name):
    assert load_preset(name).name == "thesis"


def test_normalise_spaces_and_hyphens():
    assert normalise("Wide-Spreading") == normalise("wide spreading") == normalise("wide_spreading")


def test_thesis_preset_resolves_to_thesis_literal_settings(registry):
    res = load_preset("thesis").resolve(registry)
    assert res["pbf_relaxation"] == 0.001 and res["pbf_iterations"] == 3
    assert res["emitter_radius"] == 0.5 and res["emission_rate"] == pytest.approx(30000)


def test_unknown_preset_lists_available():
    with pytest.raises(BadInput, match="unknown preset 'nope'.*default"):
        load_preset("nope")


def write(tmp_path, text):
    p = tmp_path / "p.toml"
    p.write_text(text)
    return str(p)


def test_broken_toml_names_file(tmp_path):
    path = write(tmp_path, "name = 'x'\n[knobs\n")
    with pytest.raises(BadInput, match="p.toml.*not valid TOML"):
        load_preset(path)


def test_bad_knob_names_file_key_and_range(tmp_path):
    path = write(tmp_path, "[knobs]\nheight = 3\n")
    with pytest.raises(BadInput, match=r"p.toml.*'height'.*\[0, 1\]"):
        load_preset(path)


def test_unknown_top_level_key(tmp_path):
    path = write(tmp_path, "nmae = 'x'\n")
    with pytest.raises(BadInput, match="p.toml.*unknown key.*nmae"):
        load_preset(path)


def test_bad_param_value_refused_on_resolve(tmp_path, registry):
    path = write(tmp_path, "[params]\n\"cg.rtol\" = 7.0\n")
    with pytest.raises(BadInput, match="cg.rtol.*out of range"):
        load_preset(path).resolve(registry)


def test_round_trip_through_toml(tmp_path, registry):
    scene = load_preset("thesis").with_changes(knobs={"height": 0.7}, overrides={"cg.rtol": 1e-7}, seed=4)
    path = write(tmp_path, to_toml(scene.to_preset()))
    back = load_preset(path)
    assert back.resolve(registry).params == scene.resolve(registry).params
    assert back.seed == 4 and dict(back.knobs) == dict(scene.knobs)


def test_preset_from_dict_rejects_plugin_kind():
    with pytest.raises(BadInput, match="plugins: unknown kind"):
        preset_from_dict({"plugins": {"solver": "cg"}})


@pytest.mark.parametrize("key", [p["key"] for p in list_presets()])
def test_every_preset_loads_and_runs(key, registry):
    from flamecli.solver import Simulation

    sim = Simulation(load_preset(key)).run(5)
    assert sim.state.n > 0 and sim.report()["finite"]


def test_thesis_figure_presets_exist():
    keys = {p["key"] for p in list_presets()}
    assert {"wide_spreading", "medium_tall_thin", "small_round", "tall_thin_turbulent", "candle", "campfire"} <= keys
