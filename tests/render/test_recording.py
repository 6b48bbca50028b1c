"""The rerun recorder: what it logs, where the file appears (only after a normal end), the
click options, and that nothing of rerun is imported while recording is off."""
from __future__ import annotations

import importlib.util
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import click
import numpy as np
import pytest
from click.testing import CliRunner

from flamecli.config.params import BadInput
from flamecli.recording import DEFAULT_URL, Recorder, chain, recorder_from_options, temperature_colours
from flamecli.cli.rerun import pop_rerun_options, rerun_options

STEPS = 6
#: rerun-sdk is the optional extra ``flamecli[rerun]``; without it only the off path is tested.
needs_rerun = pytest.mark.skipif(importlib.util.find_spec("rerun") is None, reason="rerun-sdk not installed")


@pytest.fixture(scope="module")
def sim_factory():
    from flamecli import load_preset
    from flamecli.solver import Simulation

    def make():
        return Simulation(load_preset("default"), threads=1, warmup=False)

    return make


def rows_by_entity(path: Path) -> Counter:
    from rerun.chunk import RrdReader

    counts: Counter = Counter()
    for chunk in RrdReader(str(path)).store().stream().to_chunks():
        if not chunk.is_static:
            counts[chunk.entity_path] += chunk.num_rows
    return counts


def test_off_by_default_imports_no_rerun():
    code = ("import sys\n"
            "from flamecli.recording import recorder_from_options; from flamecli.cli.rerun import rerun_options\n"
            "assert recorder_from_options({'rerun': None, 'rerun_connect': None, 'rerun_size_every': 1}) is None\n"
            "assert recorder_from_options({}) is None\n"
            "assert 'rerun' not in sys.modules, 'rerun was imported while recording is off'\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@needs_rerun
def test_records_every_step_and_renames_on_close(tmp_path, sim_factory):
    sim = sim_factory()
    final = tmp_path / "run.rrd"
    rec = recorder_from_options({"rerun": str(final), "rerun_connect": None, "rerun_size_every": 2}, sim)
    assert rec is not None and rec.temp_path.parent == tmp_path
    sim.run(STEPS, callback=rec)
    assert not final.exists(), "the final name must not appear before close()"
    assert rec.temp_path.exists()
    rec.log_frame(np.zeros((8, 12, 4), dtype=np.uint8))
    assert rec.close() == final
    assert final.exists() and not rec.temp_path.exists()
    assert rec.close() is None  # idempotent
    assert rec.seconds > 0 and rec.steps_logged == STEPS

    rows = rows_by_entity(final)
    for entity in ("/world/particles", "/stats/particles", "/stats/deleted", "/stats/heat/iterations",
                   "/stats/heat/residual", "/stats/pbf/density_error", "/timing/step", "/timing/recorder",
                   "/timing/stages"):
        assert rows[entity] == STEPS, entity
    assert rows["/stats/size"] == STEPS // 2  # every second step
    assert rows["/frames/image"] == 1
    from rerun.chunk import RrdReader

    entities = set(RrdReader(str(final)).store().schema().entity_paths())
    assert {"/world/floor", "/world/emitter", "/world/domain", "/scene/preset", "/scene/params"} <= entities
    names = [c for c in RrdReader(str(final)).store().stream().to_chunks()
             if c.entity_path == "/timing/stages" and c.is_static]
    assert names, "the stage series are named"


@needs_rerun
def test_failed_run_keeps_only_the_partial_file(tmp_path, sim_factory):
    sim = sim_factory()
    final = tmp_path / "fail.rrd"
    with pytest.raises(RuntimeError, match="boom"):
        with Recorder(final) as rec:
            sim.run(2, callback=rec)
            raise RuntimeError("boom")
    assert not final.exists()
    assert rec.temp_path.exists()  # a valid recording of the failure, named on stderr
    assert rows_by_entity(rec.temp_path)["/world/particles"] == 2


_KILLED_RUN = """
import sys
from flamecli import load_preset
from flamecli.solver import Simulation
from flamecli.recording import Recorder
sim = Simulation(load_preset("default"), threads=1, warmup=False)
rec = Recorder(sys.argv[1])
def tell(s):
    if s.step_index == 2:
        print("recording", flush=True)
sim.run(10**7, callback=lambda s: (rec.log_step(s), tell(s)))
rec.close()
"""


@needs_rerun
def test_killed_run_leaves_no_final_file(tmp_path):
    final = tmp_path / "killed.rrd"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_RUN, str(final)], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "recording", "the recording subprocess did not start"
        time.sleep(0.5)
        assert proc.poll() is None, "the run ended by itself"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        proc.stdout.close()
    assert not final.exists()
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == [f"killed.partial-{proc.pid}.rrd"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@needs_rerun
def test_streams_to_a_viewer(sim_factory, tmp_path):
    """A listening rerun process (``rerun --port P --save FILE``, the viewer's receiving end
    without its window) gets every step's particles."""
    import shutil

    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).exists():
        pytest.skip("the rerun executable is not installed")
    port = _free_port()
    received = tmp_path / "received.rrd"
    viewer = subprocess.Popen([exe, "--port", str(port), "--save", str(received)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        sim = sim_factory()
        rec = recorder_from_options({"rerun": None, "rerun_connect": url}, sim)
        assert rec.url == url and rec.path is None
        sim.run(2, callback=rec)
        assert rec.close() is None  # flushed to the server without error
        time.sleep(1.0)
    finally:
        viewer.send_signal(signal.SIGINT)
        try:
            viewer.wait(timeout=30)
        except subprocess.TimeoutExpired:
            viewer.kill()
            viewer.wait(timeout=30)
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a streamed file has no footer: read it by a scan
        counts: Counter = Counter()
        for chunk in RrdReader(str(received)).stream().to_chunks():
            if not chunk.is_static:
                counts[chunk.entity_path] += chunk.num_rows
    assert counts["/world/particles"] == 2


def test_click_options():
    seen = {}

    @click.command()
    @rerun_options
    @click.option("--steps", type=int, default=1)
    def cmd(steps, **kwargs):
        seen.clear()
        seen.update(pop_rerun_options(kwargs))
        assert not kwargs

    runner = CliRunner()
    assert runner.invoke(cmd, ["--rerun", "a.rrd", "--steps", "3"]).exit_code == 0
    assert seen == {"rerun": "a.rrd", "rerun_connect": None, "rerun_size_every": 1}
    assert runner.invoke(cmd, ["--rerun-connect", "--steps", "3"]).exit_code == 0
    assert seen["rerun_connect"] == DEFAULT_URL
    assert runner.invoke(cmd, ["--rerun-connect", "rerun+http://10.0.0.1:9000/proxy", "--rerun-size-every", "5"]).exit_code == 0
    assert seen["rerun_connect"] == "rerun+http://10.0.0.1:9000/proxy" and seen["rerun_size_every"] == 5
    assert runner.invoke(cmd, []).exit_code == 0
    assert recorder_from_options(seen) is None


def test_bad_targets_are_bad_input(tmp_path):
    with pytest.raises(BadInput, match="must end in .rrd"):
        Recorder(tmp_path / "run.txt")
    with pytest.raises(BadInput, match="does not exist"):
        Recorder(tmp_path / "missing" / "run.rrd")
    with pytest.raises(BadInput, match="must start with"):
        Recorder(connect="http://localhost:9876")
    with pytest.raises(BadInput, match="needs a file"):
        Recorder()
    with pytest.raises(BadInput, match="size-every"):
        Recorder(tmp_path / "run.rrd", size_every=-1)


def test_chain_and_colours():
    calls = []
    cb = chain(lambda s: calls.append(("a", s)), None, lambda s: calls.append(("b", s)))
    cb(7)
    assert calls == [("a", 7), ("b", 7)]
    c = temperature_colours(np.array([500.0, 650.0, 1000.0, 2000.0]), 650.0, 1000.0)
    assert c.dtype == np.uint8 and c.shape == (4, 4)
    assert (c[0] == c[1]).all() and (c[2] == c[3]).all()  # clamped to the ramp's ends
    assert c[2, 1] > c[1, 1] and (c[:, 3] == 255).all()  # hotter is brighter


@pytest.mark.parametrize("command", [
    ["simulate", "--steps", "12"],
    ["measure", "--window", "0.05:0.12", "--seeds", "2"],
    ["render", "--steps", "4", "--every", "2", "--preroll", "0.01", "--size", "32x32", "--renderer", "raymarch",
     "--quiet"],
])
@needs_rerun
def test_each_command_records_the_documented_entities(tmp_path, command):
    from click.testing import CliRunner

    from flamecli.cli.flame import main

    rrd = tmp_path / "run.rrd"
    args = list(command) + ["--rerun", str(rrd)]
    if command[0] == "render":
        args += ["--out", str(tmp_path / "frames")]
    res = CliRunner().invoke(main, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    from rerun.chunk import RrdReader

    rows = set(RrdReader(str(rrd)).store().schema().entity_paths())
    assert rows_by_entity(rrd)["/world/particles"] >= 4  # per step, not only once
    for entity in ("/world/particles", "/world/floor", "/world/emitter", "/scene", "/stats/particles", "/stats/size",
                   "/stats/heat/iterations", "/stats/pbf/density_error", "/timing/stages"):
        assert any(e == entity or e.startswith(entity + "/") for e in rows), (entity, sorted(rows))
    if command[0] == "render":
        assert any(e.startswith("/frames") for e in rows)
    assert not list(tmp_path.glob("*.partial*"))
