"""The look targets of the issue "The flame looks like fire", in a quick form: fewer frames
and wider bounds than `flame bench look` (the full targets, docs/look.md)."""
from __future__ import annotations

import math

import pytest

from flamecli.config.presets import load_preset
from flamecli.render.run import run_render
from flamecli.solver import Simulation


def render(tmp_path, preset, seconds, **knobs):
    scene = load_preset(preset).with_changes(knobs=knobs, seed=3)
    resolved = scene.resolve()
    return run_render(lambda: Simulation(resolved, threads=1), duration=seconds, fps=15.0, preroll=200,
                      out_dir=tmp_path / preset, size=(128, 192), renderer="raymarch", quiet=True,
                      settings=dict(resolved.params))


@pytest.mark.slow
def test_calm_and_turbulent_flames_meet_the_look_targets_quickly(tmp_path):
    calm = render(tmp_path, "default", 3.0)["look"]
    assert calm["taper"] <= 0.40 and calm["tip_width"] <= 0.2, "a pointed flame"
    assert calm["low_high"] >= 1.5, "brightest low in the flame"
    assert calm["overlap"] >= 0.7, "smooth motion at the frame rate"
    assert calm["flicker_cv"] <= 0.08 and calm["pieces"] <= 2.0, "calm at turbulence 0"
    m = render(tmp_path, "tall thin turbulent", 4.0)
    turb, law = m["look"], m["look"]["f_law_hz"]
    assert turb["taper"] <= 0.45 and turb["overlap"] >= 0.6
    assert turb["flicker_cv"] >= 0.08 and turb["intermittent_band"] >= 0.2, "a tip that flickers"
    assert turb["flicker_cv"] > 2.5 * calm["flicker_cv"], "the turbulence knob shows"
    assert 0.5 * law <= turb["flicker_hz"] <= 2.0 * law, "puffing near 1.5 / sqrt(D)"
    assert law == pytest.approx(1.5 / math.sqrt(2 * m["params"]["emitter_radius"]))
