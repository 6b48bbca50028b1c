"""``flame stress``: the grid, the verdicts, and the quick run through the CLI (implicit
solvers pass every case; explicit's failures are reported as failures where
dt*lambda_max > 3)."""
from __future__ import annotations

import itertools
import json
import math

import click
import pytest
from click.testing import CliRunner

from flamecli.lab import stress
from flamecli.cli.lab import register


def flame_cli() -> click.Group:
    main = click.Group("flame")
    bench = click.Group("bench")
    main.add_command(bench)
    register(main, bench)
    return main


def test_full_grid_covers_every_corner():
    """The grid is the full product of its axes, each case once, and its knob sets are all 16
    corners of the unit hypercube (the claim of ``flame stress``); the quick grid is a subset
    of the full one's axes with both ends of k and dt."""
    cases = stress.grid()
    keys = [(c["thermal"], tuple(c["knobs"][k] for k in stress.KNOBS), c["k"], c["dt"],
             c["emission_factor"]) for c in cases]
    assert len(set(keys)) == len(keys)  # no case twice
    axes = [sorted({key[a] for key in keys}) for a in range(5)]
    assert set(keys) == set(itertools.product(*axes))  # every combination present
    assert set(axes[1]) == set(itertools.product((0.0, 1.0), repeat=4))  # every corner
    assert set(axes[0]) == {"explicit", "cg", "amg"}
    quick = stress.grid(quick=True)
    q_axes = [{(c["thermal"], tuple(c["knobs"][k] for k in stress.KNOBS), c["k"], c["dt"],
                c["emission_factor"])[a] for c in quick} for a in range(5)]
    assert all(q <= set(full) for q, full in zip(q_axes, axes))
    assert {min(axes[2]), max(axes[2])} <= q_axes[2] and {min(axes[3]), max(axes[3])} <= q_axes[3]
    assert len({c["sim_time"] for c in cases}) == 1


def test_ten_times_emission_scales_the_emitter():
    case = dict(stress.grid()[0], knobs={"volume": 1.0, "height": 0.0, "spread": 0.0, "turbulence": 0.0})
    one = stress.case_scene(dict(case, emission_factor=1)).resolve()
    ten = stress.case_scene(dict(case, emission_factor=10)).resolve()
    assert ten["emission_rate"] == pytest.approx(10 * one["emission_rate"])
    assert ten["emitter_radius"] == pytest.approx(math.sqrt(10) * one["emitter_radius"])
    # 1x is the mapper's own value at volume 1
    from flamecli.config.presets import load_preset

    mapper = load_preset(case["preset"]).with_changes(knobs=case["knobs"]).resolve()
    assert one["emitter_radius"] == pytest.approx(mapper["emitter_radius"])


def test_verdict_band():
    assert stress._expected(True, 500.0) is True
    assert stress._expected(False, 3.5) is False
    assert stress._expected(False, 0.5) is True
    assert stress._expected(False, 2.0) is None
    assert stress._expected(False, None) is None


def test_explicit_failure_is_a_clean_named_failure():
    case = dict(thermal="explicit", knobs=dict.fromkeys(stress.KNOBS, 0.0), k=30.0, dt=0.01,
                emission_factor=1, sim_time=0.02, preset="default", seed=0)
    r = stress.run_case(case)
    assert r["stable"] is False and r["passed"] is False and r["expected"] is False and r["as_expected"] is True
    assert "dt*lambda_max" in r["reason"] and r["failure"]["kind"] == "unstable"
    assert r["dt_lambda_max"] > 3


@pytest.mark.slow
def test_quick_stress_through_the_cli():
    res = CliRunner().invoke(flame_cli(), ["stress", "--quick", "--json", "--workers", "2"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    cases = out["cases"]
    assert len(cases) == 24
    keys = {"thermal", "knobs", "k", "dt", "emission_factor", "stable", "reason", "dt_lambda_max", "size",
            "deleted_walls", "meaningless"}
    assert all(keys <= set(c) for c in cases)
    for c in cases:
        assert c["dt_lambda_max"] is not None and c["dt_lambda_max"] >= 0
        if c["thermal"] in ("cg", "amg"):
            assert c["stable"] is True, c
            assert c["size"] is not None and c["density_error"] is not None
        elif c["dt_lambda_max"] > stress.MUST_FAIL_ABOVE:
            assert c["stable"] is False and "dt*lambda_max" in c["reason"], c
        elif c["dt_lambda_max"] < stress.MUST_PASS_BELOW:
            assert c["stable"] is True, c
        else:
            assert c["stable"] is None
    explicit = [c for c in cases if c["thermal"] == "explicit"]
    assert any(c["stable"] is False for c in explicit)  # k = 30 is beyond explicit's reach
    assert any(c["stable"] is True for c in explicit)  # k = 0.01 is not
    assert out["summary"]["ok"] and out["summary"]["unexpected"] == 0
    table = stress.format_table(out)
    assert "explicit" in table and "unexpected" in table and "every verdict as expected" in table


def test_cli_bad_input_exits_2():
    res = CliRunner().invoke(flame_cli(), ["stress", "--quick", "--thermal", "nope", "--json"])
    assert res.exit_code == 2
    assert json.loads(res.stdout)["error"]["kind"] == "bad_input"
    res = CliRunner().invoke(flame_cli(), ["stress", "--workers", "0"])
    assert res.exit_code == 2
