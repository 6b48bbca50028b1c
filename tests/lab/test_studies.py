"""Every study script under docs/studies/ runs once, on a tiny case, so that none rots: the
figures in the docs come from them.  A script added there without a tiny case here fails."""
import runpy
import sys
from pathlib import Path

import pytest

STUDIES = Path(__file__).resolve().parents[2] / "docs" / "studies"


def plant(args):
    """A flame on every target (the jacobian study's measurements, in a test's time)."""
    from flamecli.config import targets as tg

    want = tg.targets(args[0].knobs)
    return {"size": {"width": want["width"], "ly": want["ly"] * (1 + 0.01 * args[0].overrides.get("cooling_rate", 1.0)),
                     "spread": want["spread"]}, "turbulence_metric": want["turbulence_metric"]}


def shipped():
    from flamecli.lab import calibration as cal

    return str(cal.default_path())


#: script -> (argv, what its output must contain, whether the measurements are stood in for)
TINY = {
    "control_study.py": (["--tiny"], "step response", False),
    "interpolation_check.py": ([], "rms error", False),
    "jacobian_study.py": ([shipped(), "1", "1"], "knobs (0.2, 0.2, 0.25, 0.2)", True),
}


def test_every_study_script_has_a_tiny_case():
    assert sorted(p.name for p in STUDIES.glob("*.py")) == sorted(TINY)


@pytest.mark.parametrize("name", sorted(TINY))
def test_study_runs_on_a_tiny_case(name, monkeypatch, capsys):
    argv, needle, stand_in = TINY[name]
    if stand_in:
        import flamecli.lab.measure as m

        monkeypatch.setattr(m, "_measure_point", plant)
    monkeypatch.setattr(sys, "argv", [name, *argv])
    runpy.run_path(str(STUDIES / name), run_name="__main__")
    assert needle in capsys.readouterr().out
