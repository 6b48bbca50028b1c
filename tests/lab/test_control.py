"""Feedback control: settles on a reachable target, saturates cleanly on an unreachable one."""
import numpy as np
import pytest

from flamecli.config import targets as tg
from flamecli.lab.control import Controller
from flamecli.metrics import lifetime
from flamecli.config.presets import load_preset
from flamecli.solver import Simulation


def controlled(target_ly, lifetimes):
    sim = Simulation(load_preset("thesis"))
    ctl = Controller(sim.scene.knobs, loops=("ly",), target_values={"ly": target_ly})
    elapsed = 0.0
    while elapsed < lifetimes:
        sim.step()
        ctl(sim)
        elapsed += sim.params["dt"] / lifetime(sim.params)
    return sim, ctl


@pytest.mark.slow
def test_settles_on_reachable_target_without_oscillating():
    target = 0.30  # the uncontrolled thesis flame is about 0.22 tall
    sim, ctl = controlled(target, 30)
    loop = ctl.loops["ly"]
    assert not loop.saturated
    history = np.array([h[1] for h in loop.history])
    params = np.array([h[2] for h in loop.history])
    late = history[-len(history) // 4:]
    lo, hi = tg.RANGES["ly"]
    assert abs(late.mean() - target) < 0.05 * (hi - lo), late.mean()
    # converged: the cooling rate moves by less than 3% over the last quarter of the run
    tail = params[-len(params) // 4:]
    assert (tail.max() - tail.min()) / tail.mean() < 0.03
    assert sim.params["cooling_rate"] < 8448  # taller needs slower cooling
    settled = ctl.report()["loops"]["ly"]["settled_after_s"]
    assert 0 < settled < 0.8 * sim.time  # settled well before the end ...
    after = [c for step, _, c in loop.history if step * sim.params["dt"] >= settled]
    assert all(abs(c / params[-1] - 1) <= 0.02 for c in after)  # ... and stayed within 2% from then on
    before = [c for step, _, c in loop.history if step * sim.params["dt"] < settled]
    assert abs(before[-1] / params[-1] - 1) > 0.02  # the moment it last left the band


def test_saturates_cleanly_on_unreachable_target():
    sim, ctl = controlled(0.002, 40)  # shorter than one particle spacing: impossible
    loop = ctl.loops["ly"]
    _, fastest = ctl.bounds["cooling_rate"]  # the upper bound: the fastest cooling allowed
    assert loop.saturated and sim.params["cooling_rate"] == fastest
    assert ctl.report()["saturated"] == ["ly"]
    tail = [h[2] for h in loop.history[-10:]]
    assert all(v == fastest for v in tail)  # pinned at the bound: no oscillation, no divergence
    assert sim.report()["finite"]


def test_open_loop_radius_follows_targets():
    params = dict(Simulation(load_preset("thesis"), warmup=False).params)
    rate_per_area = params["emission_rate"] / params["emitter_radius"] ** 2
    ctl = Controller({"volume": 0.0, "height": 0.5, "spread": 0.0, "turbulence": 0.0})
    ctl.apply_open_loop(params)
    lo_w, _ = tg.RANGES["width"]
    lo_s, _ = tg.RANGES["spread"]
    assert params["emitter_radius"] == pytest.approx(0.5 * (lo_w - lo_s) * 10.0)
    # spread does not move the emitter: it widens the body instead
    other = dict(params)
    Controller({"volume": 0.0, "height": 0.5, "spread": 1.0, "turbulence": 0.0}).apply_open_loop(other)
    assert other["emitter_radius"] == params["emitter_radius"]
    assert params["emission_rate"] / params["emitter_radius"] ** 2 == pytest.approx(rate_per_area)  # n ~ R^2


def test_control_scene_option_runs_the_controller_as_an_observer():
    sim = Simulation(load_preset("default").with_changes(control=True, overrides={"resolution": 1.0}))
    sim.run(int(1.5 * lifetime(sim.params) / sim.params["dt"]) + 1)  # it corrects after one lifetime
    assert "control" not in sim.stages_run and "vorticity" in sim.stages_run  # it may raise eps_vort from 0
    assert [o.name for o in sim.observers] == ["control"]
    assert set(sim.report()["control"]["loops"]) == {"ly", "spread", "turbulence_metric"}
    assert sim.observer("control").loops["ly"].history, "the controller never corrected"


def test_controller_gains_and_bounds_are_declared_and_settable_with_set():
    from flamecli.config.params import BadInput

    scene = load_preset("thesis").with_changes(control=True, overrides={"control.cooling_max": 9000.0,
                                                                       "control.gain": 0.5})
    ctl = Simulation(scene, warmup=False).observer("control")
    assert ctl.bounds["cooling_rate"] == (500.0, 9000.0) and ctl.gain == 0.5
    assert Controller().gain == next(p.default for p in Controller.params if p.name == "gain")
    with pytest.raises(BadInput, match=r"control.cooling_min = 9000 must be below control.cooling_max = 500"):
        Controller(cooling_min=9000.0, cooling_max=500.0)
    with pytest.raises(BadInput, match=r"unknown setting 'gian' for control; allowed: gain, interval"):
        Controller(gian=1.0)
    with pytest.raises(BadInput, match=r"control.gain.*allowed \[0, 10\]"):
        load_preset("thesis").with_changes(control=True, overrides={"control.gain": 11.0}).resolve()


def test_controller_reduces_like_flame_measure(monkeypatch):
    """The loops see the last lifetime's median of each size (the mean of the swirl), as
    `flame measure` does: a stray's spike in the box must not drag the spread loop."""
    from types import SimpleNamespace

    import flamecli.lab.control as control

    params = {"dt": 0.001, "cooling_rate": 1000.0 * 10, "emit_temperature": 1500.0, "burnout_temperature": 500.0,
              "buoyancy": 0.5, "vorticity": 0.01}
    tau_steps = int(round(lifetime(params) / params["dt"]))  # 100 steps
    rng = np.random.default_rng(1)
    spreads = 0.01 + 0.0005 * rng.standard_normal(4 * tau_steps)
    spreads[::7] += 0.01  # spikes: the mean is far above the median
    swirls = 1.5 + 0.1 * rng.standard_normal(4 * tau_steps)
    sim = SimpleNamespace(params=params, step_index=0, time=0.0)
    values = iter(zip(spreads, swirls))
    monkeypatch.setattr(control, "snapshot", lambda s: dict(zip(("spread", "turbulence_metric"), next(values))))
    ctl = Controller({"volume": 0.5, "height": 0.5, "spread": 0.5, "turbulence": 0.5},
                     loops=("spread", "turbulence_metric"))
    seen = []
    for i in range(4 * tau_steps):
        sim.step_index, sim.time = i + 1, (i + 1) * params["dt"]
        ctl(sim)
        if ctl.loops["spread"].history and ctl.loops["spread"].history[-1][0] == sim.step_index - 1:  # step just taken
            seen.append(sim.step_index)
    assert seen, "the controller never corrected"
    last = seen[-1]
    window = slice(last - tau_steps, last)
    assert ctl.loops["spread"].history[-1][1] == pytest.approx(np.median(spreads[window]))
    assert ctl.loops["turbulence_metric"].history[-1][1] == pytest.approx(np.mean(swirls[window]))
    assert np.mean(spreads[window]) - np.median(spreads[window]) > 0.001  # the two really differ here
