"""A third-party plugin, from outside: a minimal distribution with its own entry point adds a
thermal solver that `flame plugins` lists and `--thermal NAME` runs."""
import json
import os
import subprocess
import sys
import textwrap

import pytest

PYPROJECT = """
[build-system]
requires = ["setuptools"]
build-backend = "setuptools.build_meta"

[project]
name = "flame-halfstep"
version = "0.0.1"

[project.entry-points."flamecli.thermal"]
halfstep = "flame_halfstep:HalfStep"
broken = "flame_halfstep:DoesNotExist"

[tool.setuptools]
py-modules = ["flame_halfstep"]
"""

MODULE = '''
"""Two half backward-Euler steps: a toy implicit solver for the plugin test."""
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from flamecli.interfaces import HeatResult, Param


class HalfStep:
    name = "halfstep"
    implicit = True
    params = (Param("steps", 2, "sub-steps", "", 1, 10, kind=int),)

    def __init__(self, steps=2):
        self.steps = steps

    def solve(self, problem):
        A = (sp.identity(problem.L.shape[0]) + problem.L / self.steps).tocsc()
        T = problem.T_old
        for _ in range(self.steps):
            T = spla.spsolve(A, T)
        return HeatResult(np.asarray(T), iterations=self.steps)
'''


@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory):
    src = tmp_path_factory.mktemp("src")
    (src / "pyproject.toml").write_text(PYPROJECT)
    (src / "flame_halfstep.py").write_text(textwrap.dedent(MODULE))
    target = tmp_path_factory.mktemp("site")
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                    "--target", str(target), str(src)], check=True, capture_output=True, timeout=300)
    return target


def run_flame(plugin_dir, *args):
    env = dict(os.environ, PYTHONPATH=str(plugin_dir) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "flamecli", *args], capture_output=True, text=True, env=env,
                          timeout=300)


def test_external_plugin_listed_and_broken_one_reported(plugin_dir):
    proc = run_flame(plugin_dir, "plugins", "--json")
    assert proc.returncode == 0, proc.stderr
    thermal = {p["name"]: p for p in json.loads(proc.stdout)["plugins"]["thermal"]}
    assert thermal["halfstep"]["ok"] and thermal["halfstep"]["origin"] == "flame-halfstep"
    assert thermal["halfstep"]["params"][0]["name"] == "halfstep.steps"
    assert not thermal["broken"]["ok"] and "DoesNotExist" in thermal["broken"]["error"]
    assert thermal["cg"]["ok"]  # the others still work


def test_external_plugin_runs(plugin_dir):
    proc = run_flame(plugin_dir, "simulate", "--steps", "15", "--thermal", "halfstep", "--set", "halfstep.steps=3",
                     "--json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert data["heat"]["solver"] == "halfstep" and data["heat"]["iterations_total"] == 3 * 15
    assert "heat" in data["stages_run"]
