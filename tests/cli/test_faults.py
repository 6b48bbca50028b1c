"""Every bad input and every fault gets a clear answer (issue 15): exit 2 naming the key or
file for bad input, exit 1 with kind ``io`` for a failed write, exit 130 with kind
``interrupted`` for Ctrl-C; never a traceback, never a partial file under a final name, and
no run that cannot fit in memory."""
import errno
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from flamecli.cli.flame import main


@pytest.fixture
def no_work(monkeypatch):
    """Bad input must be refused before any simulation is built (and so before any allocation)."""
    from flamecli import solver

    def refuse(self, *args, **kwargs):
        raise AssertionError("a Simulation was built: the input was not refused up front")

    monkeypatch.setattr(solver.Simulation, "__init__", refuse)


def files(tmp_path: Path) -> dict[str, str]:
    (tmp_path / "utf16.toml").write_bytes("name = 'x'\n".encode("utf-16"))
    (tmp_path / "binary.json").write_bytes(bytes(range(256)) * 4)
    (tmp_path / "empty.toml").write_text("")
    (tmp_path / "name5.toml").write_text("name = 5\n")
    (tmp_path / "dt_text.toml").write_text('[params]\ndt = "0.001"\n')
    (tmp_path / "folder.toml").mkdir()
    (tmp_path / "a_file").write_text("not a folder")
    return {k: str(tmp_path / k) for k in ("utf16.toml", "binary.json", "empty.toml", "name5.toml",
                                             "dt_text.toml", "folder.toml", "a_file", "frames")}


# one row per class of issue 15: (command line, what stderr and the JSON error must name)
BAD_INPUT = [
    # files that are not text, folders, empty files, wrong types
    (["simulate", "--preset", "{utf16.toml}"], "UTF-16"),
    (["simulate", "--calibration", "{binary.json}"], "binary.json"),
    (["simulate", "--calibration", "{folder.toml}"], "is a folder"),
    (["simulate", "--preset", "{folder.toml}"], "is a folder"),
    (["simulate", "--preset", "{empty.toml}"], "is empty"),
    (["simulate", "--preset", "{name5.toml}"], "'name' must be text"),
    (["simulate", "--preset", "{dt_text.toml}"], "'dt' = '0.001' is a string, expected a number"),
    (["calibrate", "--start-from", "{utf16.toml}", "--workers", "1"], "UTF-16"),
    # values that bypassed the declared ranges, NaN and infinities by name
    (["simulate", "--dt", "nan"], "--dt: parameter 'dt' = nan is NaN"),
    (["simulate", "--steps", "inf"], "--steps = inf is infinite"),
    (["measure", "--window", "0:nan"], "END = nan is NaN"),
    (["bench", "speed", "--case", "dambreak", "--particles", "-5"], "--particles = -5 is out of range: allowed [8"),
    (["calibrate", "--lifetimes", "-1"], "--lifetimes = -1 is out of range: allowed (0, 1000]"),
    (["calibrate", "--lifetimes", "nan"], "--lifetimes = nan is NaN"),
    # silent acceptance, now refused
    (["measure", "--window", "0:1e9"], "END = 1e9 is out of range: allowed [0, 600] s"),
    (["measure", "--workers", "0"], "--workers = 0 is out of range: allowed [1, 1024]"),
    (["calibrate", "--workers", "-1"], "--workers = -1 is out of range"),
    (["calibrate", "--check-seeds", "0", "--workers", "1"], "--check-seeds = 0 is out of range"),
    (["bench", "speed", "--steps", "0"], "--steps = 0 is out of range: allowed [1, 100000]"),
    (["bench", "speed", "--particles", "0"], "--particles = 0 is out of range"),
    # click's own type errors in the project's form, with the range
    (["simulate", "--volume", "abc"], "--volume: parameter 'volume' = abc is not a number (allowed range [0, 1])"),
    (["measure", "--seeds", "two"], "--seeds = two is not an integer (allowed range [1, 1000])"),
    (["simulate", "--no-such-option"], "No such option"),
    # paths that cannot be written, refused before the work
    (["simulate", "--save", "/proc/flamecli-x.npz"], "cannot write --save '/proc/flamecli-x.npz'"),
    (["simulate", "--save-preset", "/proc/flamecli-p.toml"], "cannot write --save-preset"),
    (["simulate", "--rerun", "/proc/flamecli-x.rrd"], "cannot write --rerun"),
    (["simulate", "--rerun", "{a_file}/x.rrd"], "a_file is not a folder"),
    (["calibrate", "--out", "/proc/flamecli-c.json", "--workers", "1"], "cannot write --out"),
    # misleading messages, now plain
    (["simulate", "--set", "height=3"], "height is a visual knob (0..1), not a parameter: use --height 3"),
    # resources: a run that cannot fit is refused before any allocation, naming the parameter
    (["simulate", "--set", "emission_rate=1e8"], "emission_rate = 1e+08 1/s (x 4 at resolution 4): about"),
    (["simulate", "--set", "emission_rate=1e8", "--set", "cooling_rate=0"], "particles never burn out"),
    (["bench", "speed", "--case", "dambreak", "--particles", "40000000", "--max-memory", "8G"],
     "lower --particles"),
    (["simulate", "--max-memory", "lots"], "--max-memory 'lots'"),
    (["simulate", "--set", "particle_mass=1e-6", "--set", "rest_density=1000", "--set", "domain_size=1000"],
     "the floor: "),  # found by fuzzing: 3e9 boundary particles, 23 GiB in one meshgrid
    (["simulate", "--preset", "/dev/zero"], "is not a regular file"),  # found by fuzzing: read forever
    # render's own options, through the same path
    (["render", "--out", "{frames}", "--preroll", "nan"], "--preroll = nan is NaN"),
    (["render", "--out", "{frames}", "--preroll", "1e9"], "--preroll = 1e9 is out of range: allowed [0, 600] s"),
    (["render", "--out", "{frames}", "--duration", "1e9"], "--duration = 1e9 is out of range: allowed (0, 600]"),
    (["render", "--out", "{frames}", "--fps", "0"], "--fps = 0 is out of range: allowed (0, 240]"),
    (["render", "--out", "{frames}", "--every", "0"], "--every = 0 is out of range"),
    (["render", "--out", "/proc/flamecli-frames"], "cannot write --out '/proc/flamecli-frames'"),
    (["render", "--out", "{frames}", "--set", "emission_rate=1e8"], "emission_rate = 1e+08 1/s (x 4 at resolution 4): about"),
]


@pytest.mark.parametrize("args,needle", BAD_INPUT, ids=[" ".join(a) for a, _ in BAD_INPUT])
def test_bad_input_exit_2_names_the_key_and_prints_one_json_error(args, needle, tmp_path, no_work):
    paths = files(tmp_path)

    def fill(text: str) -> str:
        for name, path in paths.items():
            text = text.replace("{" + name + "}", path)
        return text

    argv = [fill(a) for a in args] + ["--json"]
    needle = fill(needle)
    res = CliRunner().invoke(main, argv, catch_exceptions=False)
    assert res.exit_code == 2, res.output
    assert needle in res.stderr and "Traceback" not in res.output + res.stderr
    error = json.loads(res.stdout)["error"]
    assert error["kind"] == "bad_input" and needle in error["message"]


def test_json_anywhere_on_the_line_gives_json_for_click_errors():
    """click stops at the bad value and never reads the --json after it; the answer is JSON anyway."""
    res = CliRunner().invoke(main, ["bench", "speed", "--case", "nope", "--json"], catch_exceptions=False)
    assert res.exit_code == 2
    error = json.loads(res.stdout)["error"]
    assert error["kind"] == "bad_input" and "'nope' is not one of" in error["message"]


def test_memory_refusal_gives_the_estimate_before_any_allocation(no_work):
    res = CliRunner().invoke(main, ["simulate", "--steps", "3", "--set", "emission_rate=1e8"],
                             catch_exceptions=False)
    assert res.exit_code == 2
    assert "live particles" in res.stderr and "estimated" in res.stderr and "emission_rate" in res.stderr


# --------------------------------------------------------------------------- disk full
def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.mark.parametrize("option,name,patch", [
    ("--save", "state.npz", ("numpy", "savez")),
    ("--save-preset", "scene.toml", ("pathlib", "Path.write_text")),
])
def test_disk_full_is_exit_1_kind_io_and_no_final_file(option, name, patch, tmp_path, monkeypatch):
    import importlib

    module = importlib.import_module(patch[0])
    owner, _, attr = patch[1].rpartition(".")
    monkeypatch.setattr(getattr(module, owner) if owner else module, attr, _enospc)
    target = tmp_path / name
    res = CliRunner().invoke(main, ["simulate", "--steps", "3", option, str(target), "--json"],
                             catch_exceptions=False)
    assert res.exit_code == 1, res.output
    error = json.loads(res.stdout)["error"]
    assert error["kind"] == "io" and str(target) in error["message"] and "No space left" in error["message"]
    assert "Traceback" not in res.stderr
    assert list(tmp_path.iterdir()) == []  # neither the final name nor a temporary left behind


def test_rerun_close_is_bounded_and_keeps_the_partial_file(tmp_path, monkeypatch):
    pytest.importorskip("rerun")
    from flamecli import recording
    from flamecli.errors import SimulationError

    monkeypatch.setattr(recording, "CLOSE_TIMEOUT", 0.5)
    rec = recording.Recorder(tmp_path / "run.rrd")
    real_disconnect = rec.stream.disconnect
    rec.stream.disconnect = lambda: time.sleep(5)  # a sink stuck on a full disk
    try:
        with pytest.raises(SimulationError) as err:
            rec.close(ok=True)
        assert err.value.kind == "io" and "partial recording kept" in err.value.message
        assert not (tmp_path / "run.rrd").exists() and rec.temp_path.exists()
    finally:
        real_disconnect()


# --------------------------------------------------------------------------- Ctrl-C
def _catches_sigterm(pid: int) -> bool:
    """Whether the process has a SIGTERM handler yet (flamecli.cli.flame installs one first thing;
    before that, Python itself is still starting, which no program can answer for)."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            caught = next(int(line.split()[1], 16) for line in fh if line.startswith("SigCgt:"))
    except (OSError, StopIteration):
        return True
    return bool(caught & (1 << (signal.SIGTERM - 1)))


def _interrupt(args, ready, sig=signal.SIGINT):
    """Start ``flame ARGS`` as a user would, wait until ``ready()`` and interrupt it."""
    proc = subprocess.Popen([sys.executable, "-m", "flamecli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not _catches_sigterm(proc.pid) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        while not ready() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, out, err


@pytest.mark.parametrize("moment", ["starting", "warm-up SIGTERM", "mid-run"])
def test_interrupt_at_any_moment_is_exit_130_without_traceback(moment, tmp_path):
    rrd = tmp_path / "run.rrd"
    started = time.monotonic()
    recording = {}

    def running() -> bool:  # the recording starts with the run: a second after it, the run is on
        if "at" not in recording and any(tmp_path.glob("run.partial-*.rrd")):
            recording["at"] = time.monotonic()
        return time.monotonic() - recording.get("at", math.inf) > 1.0

    ready = {
        "starting": lambda: True,  # Python loads the command's modules
        "warm-up SIGTERM": lambda: time.monotonic() - started > 2.5,  # resolving, loading kernels
        "mid-run": running,
    }[moment]
    sig = signal.SIGTERM if "SIGTERM" in moment else signal.SIGINT
    code, out, err = _interrupt(["simulate", "--steps", "1000000", "--rerun", str(rrd), "--json"], ready, sig)
    assert "Traceback" not in err and "Error" not in err, err
    assert code == 130, (out, err)
    assert json.loads(out)["error"]["kind"] == "interrupted"
    assert not rrd.exists()  # never under the final name
    if moment.startswith("mid-run"):
        assert "partial recording kept" in err and any(tmp_path.glob("run.partial-*.rrd"))


def test_interrupt_wrapped_by_numba_is_still_an_interrupt(monkeypatch):
    """Ctrl-C while numba loads a cached kernel surfaces as SystemError caused by it."""
    from flamecli import solver

    def wrapped(self, *args, **kwargs):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("CPUDispatcher(...) returned a result with an exception set") from exc

    monkeypatch.setattr(solver.Simulation, "__init__", wrapped)
    res = CliRunner().invoke(main, ["simulate", "--steps", "3", "--json"], catch_exceptions=False)
    assert res.exit_code == 130
    assert json.loads(res.stdout)["error"]["kind"] == "interrupted"


def test_unexpected_error_is_reported_without_traceback(monkeypatch):
    from flamecli import solver

    def broken(self, *args, **kwargs):
        raise TypeError("something nobody expected")

    monkeypatch.setattr(solver.Simulation, "__init__", broken)
    monkeypatch.delenv("FLAMECLI_DEBUG", raising=False)
    res = CliRunner().invoke(main, ["simulate", "--steps", "3", "--json"], catch_exceptions=False)
    assert res.exit_code == 1
    error = json.loads(res.stdout)["error"]
    assert error["kind"] == "internal" and "something nobody expected" in error["message"]


# --------------------------------------------------------------------------- small things
def test_params_listing_has_no_blank_first_line():
    res = CliRunner().invoke(main, ["params"], catch_exceptions=False)
    assert res.exit_code == 0 and res.stdout.splitlines()[0].startswith("[")


def test_save_preset_describes_its_changes_and_loads_back(tmp_path):
    out = tmp_path / "mine.toml"
    res = CliRunner().invoke(main, ["simulate", "--steps", "0", "--height", "0.7", "--set", "cg.rtol=1e-6",
                                    "--save-preset", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    from flamecli.config.presets import load_preset

    scene = load_preset(out)
    assert scene.name == "mine" and "--height 0.7" in scene.description and "cg.rtol=1e-6" in scene.description
    assert scene.overrides["cg.rtol"] == 1e-6  # the value, not the text typed


def test_interrupted_parallel_map_ends_its_workers_at_once():
    """Ctrl-C during a sweep or calibration: the workers are ended (SIGTERM), not waited for
    until their jobs finish (then they would exit normally, code 0)."""
    import multiprocessing as mp

    from flamecli.runs.parallel import parallel_map

    workers = []
    before = set(mp.active_children())  # children of earlier tests are not this pool's

    def interrupt():
        workers.extend(set(mp.active_children()) - before)
        raise KeyboardInterrupt

    start = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        parallel_map(time.sleep, [0, 60, 60], 2, progress=interrupt)  # the first result interrupts
    returned_after = time.monotonic() - start
    assert workers
    assert returned_after < 30, "parallel_map waited for the jobs (60 s each)"
    for proc in workers:
        proc.join(30)
        # terminated (or killed, if it was still starting), not waited for (exit code 0);
        # a worker whose status another waiter took (its exit code unknown here) is gone
        state = _process_state(proc.pid)
        assert proc.exitcode in (-signal.SIGTERM, -signal.SIGKILL) or (
            proc.exitcode is None and state == "no such process"), (
            proc, f"parallel_map returned after {returned_after:.1f} s", state)


def _process_state(pid: int) -> str:
    """The kernel's word on a process (for a failure's message): running, zombie, or gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return next(line.strip() for line in f if line.startswith("State:"))
    except (OSError, StopIteration):
        return "no such process"


def test_a_heat_solve_that_stops_above_its_tolerance_says_so_once():
    res = CliRunner().invoke(main, ["simulate", "--steps", "4", "--set", "cg.maxiter=1", "--set", "cg.rtol=1e-14",
                                    "--json"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    heat = json.loads(res.stdout)["heat"]
    assert heat["converged"] is False and heat["unconverged_solves"] >= 2
    assert res.stderr.count("heat solve stopped at maxiter = 1") == 1
    res = CliRunner().invoke(main, ["simulate", "--steps", "4", "--json"], catch_exceptions=False)
    assert json.loads(res.stdout)["heat"]["converged"] is True and "maxiter" not in res.stderr


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_stdout_on_a_full_disk_is_kind_io_without_traceback():
    with open("/dev/full", "w") as full:
        proc = subprocess.run([sys.executable, "-m", "flamecli", "params", "--json"], stdout=full,
                              stderr=subprocess.PIPE, text=True, timeout=120)
    assert proc.returncode == 1
    assert "cannot write standard output: No space left on device" in proc.stderr
    assert "Traceback" not in proc.stderr and "Exception ignored" not in proc.stderr


def test_compile_notice_is_quiet_once_the_kernels_are_cached():
    from flamecli.sph import jit

    key = ("test-only", os.getpid(), time.time_ns())
    marker = jit._warm_marker(key)
    try:
        assert not jit.compiled_before(key)
        jit.mark_compiled(key)
        assert jit.compiled_before(key)
    finally:
        marker.unlink(missing_ok=True)


RENDER = ["render", "--steps", "2", "--every", "1", "--preroll", "0.02", "--size", "32x32", "--renderer", "raymarch",
          "--quiet"]


def test_a_failed_render_leaves_no_folder_holding_only_its_marker(tmp_path):
    out = tmp_path / "new"
    res = CliRunner().invoke(main, [*RENDER, "--out", str(out), "--set", "emission_rate=0", "--json"],
                             catch_exceptions=False)
    assert res.exit_code == 2 and "no particles" in json.loads(res.stdout)["error"]["message"]
    assert not out.exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    res = CliRunner().invoke(main, [*RENDER, "--out", str(kept), "--set", "emission_rate=0"], catch_exceptions=False)
    assert res.exit_code == 2 and kept.is_dir() and list(kept.iterdir()) == []  # the user's folder stays


def test_render_on_a_full_disk_is_kind_io_and_no_final_frame(tmp_path, monkeypatch):
    from PIL import Image

    monkeypatch.setattr(Image.Image, "save", _enospc)  # the PNG encoder's write fails
    out = tmp_path / "frames"
    res = CliRunner().invoke(main, [*RENDER, "--out", str(out), "--json"], catch_exceptions=False)
    assert res.exit_code == 1, res.output
    error = json.loads(res.stdout)["error"]
    assert error["kind"] == "io" and str(out / "frame_00000.png") in error["message"]
    assert "Traceback" not in res.stderr
    assert not list(out.glob("frame_*.png")) and not list(out.glob(".*.part")) and not (out / "manifest.json").exists()
