"""Work on a Dask cluster (issue 17): a LocalCluster of 2 single-threaded worker processes,
reached through ``--cluster tcp://...`` exactly as a real scheduler would be, gives exactly
the local results in the local order (sweep, stress, trade, calibration); a worker killed
mid-sweep does not change them; an unreachable scheduler is exit code 2 naming it."""
from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest
from click.testing import CliRunner

distributed = pytest.importorskip("distributed")

from flamecli.runs import distributed as fd  # noqa: E402
from flamecli.cli.flame import main  # noqa: E402

SWEEP = ["measure", "--sweep", "volume", "--points", "3", "--window", "0:0.05", "--seeds", "1", "--json"]
TIMINGS = {"steps_per_second", "seconds", "wall_seconds", "seconds_per_step", "note"}


def invoke(*args, env=None):
    return CliRunner().invoke(main, list(args), catch_exceptions=False, env=env)


def without_timings(value):
    """The result with the machines' own timings dropped (they are never equal)."""
    if isinstance(value, dict):
        return {k: without_timings(v) for k, v in value.items() if k not in TIMINGS}
    if isinstance(value, list):
        return [without_timings(v) for v in value]
    return value


def test_sweep_on_the_cluster_equals_the_local_sweep(cluster):
    address, client = cluster
    local = invoke(*SWEEP)
    assert local.exit_code == 0, local.output
    remote = invoke(*SWEEP, "--cluster", address)
    assert remote.exit_code == 0, remote.stderr
    assert "2 workers on the Dask scheduler" in remote.stderr
    a, b = json.loads(local.stdout), json.loads(remote.stdout)
    assert [r["value"] for r in b["rows"]] == [0.0, 0.5, 1.0]
    assert without_timings(b) == without_timings(a)
    assert len({r["width"] for r in a["rows"]}) == 3  # three different flames, not one repeated


def test_workers_are_set_up_before_work(cluster):
    address, client = cluster
    with fd.executor_from_option(address, None) as ex:
        reports = ex.worker_reports()
        assert ex.workers == 2
    assert len(reports) == 2
    share = max(1, len(os.sched_getaffinity(0)) // 2)
    for report in reports.values():
        assert report["numba_threads"] == share
        assert report["cache"] == fd_node_cache()
        assert report["warm_seconds"] > 0
    threads = client.run(lambda: __import__("numba").config.NUMBA_NUM_THREADS)
    assert set(threads.values()) == {share}


def fd_node_cache():
    from flamecli.runs.dask_worker import node_cache_dir

    return node_cache_dir()


def test_a_worker_killed_mid_sweep_changes_nothing(cluster):
    """SIGKILL the worker running a task; the nanny starts a new one, Dask reruns the task and
    the sweep still equals the local one."""
    from flamecli.lab import measure as m
    from flamecli.config.presets import load_preset

    address, client = cluster
    scene = load_preset("default")
    values = [0.0, 0.5, 1.0]
    window = (0.0, 0.3)
    local = m.sweep(scene, "volume", values, window=window, seeds=1, workers=1)
    out: dict = {}
    with fd.executor_from_option(address, None) as ex:
        pids = client.run(os.getpid)
        thread = threading.Thread(target=lambda: out.update(
            r=m.sweep(scene, "volume", values, window=window, seeds=1, workers=ex)))
        thread.start()
        victim = None
        deadline = time.monotonic() + 60
        while victim is None and time.monotonic() < deadline and thread.is_alive():
            for worker, keys in client.processing().items():
                if any("_measure_point" in str(k) for k in keys):
                    victim = worker
                    break
            time.sleep(0.05)
        assert victim is not None, "no task was seen running"
        os.kill(pids[victim], signal.SIGKILL)
        thread.join(180)
        assert not thread.is_alive()
        assert pids[victim] not in client.run(os.getpid).values()  # the worker did die
    client.wait_for_workers(2, timeout=120)  # its nanny starts a new one: the next tests see 2
    assert without_timings(out["r"]) == without_timings(local)


def test_stress_on_the_cluster_equals_local(cluster):
    address, _ = cluster
    args = ["stress", "--quick", "--thermal", "explicit", "--thermal", "cg", "--time", "0.01", "--json"]
    local = invoke(*args, "--workers", "1")
    remote = invoke(*args, "--cluster", address)
    assert remote.exit_code == local.exit_code
    a, b = json.loads(local.stdout), json.loads(remote.stdout)
    assert len(a["cases"]) == 16
    assert without_timings(b["cases"]) == without_timings(a["cases"])
    assert b["summary"]["workers"] == 2
    assert any(c["passed"] is False for c in a["cases"])  # explicit fails somewhere: a real comparison


def test_trade_on_the_cluster_equals_local(cluster):
    from flamecli.lab.trade import run_trade
    from flamecli.lab.trade_grid import Grid

    address, _ = cluster
    grid = Grid(ks=(0.5,), dts=(0.01,), t_end=0.01, snapshots=(("default", {}),), snapshot_steps=20,
                initials=("flame", "random"), cg_rtols=(1e-4,), repeats=1, pbf_iterations=(1,),
                pbf_relaxations=(1.0,), pbf_preroll=5, pbf_steps=3, neighbour_preroll=5, neighbour_steps=3)
    sections = ("thermal", "pbf", "neighbours")
    local = run_trade(grid, sections=sections)
    with fd.executor_from_option(address, None) as ex:
        remote = run_trade(grid, sections=sections, executor=ex)
    assert [r["section"] for r in remote["rows"]] == [r["section"] for r in local["rows"]]
    # pyamg's setup starts a power iteration from numpy's global random state, so amg's
    # errors differ in the last digits from run to run even on one machine: compared loosely
    exact = lambda rows: without_timings([r for r in rows if r["choice"] != "amg"])  # noqa: E731
    assert exact(remote["rows"]) == exact(local["rows"])
    loose = ("error", "error_vs_exact", "iterations_per_step")
    amg = [(a, b) for a, b in zip(local["rows"], remote["rows"]) if a["choice"] == "amg"]
    assert amg
    for a, b in amg:
        assert {k: v for k, v in without_timings(b).items() if k not in loose} == \
            {k: v for k, v in without_timings(a).items() if k not in loose}
        assert a["error"] < 1e-3 and b["error"] < 1e-3  # both solved to rtol 1e-8 (K)
        assert b["error_vs_exact"] == pytest.approx(a["error_vs_exact"], rel=1e-6)
    assert {r["initial"] for r in local["rows"] if r["section"] == "thermal"} == {"flame", "random"}


def test_calibrate_on_the_cluster_equals_local(cluster):
    address, _ = cluster
    args = ["calibrate", "--points", "3", "--lifetimes", "0.5", "--grid-levels", "0", "--refine", "0",
            "--check-points", "0", "--json"]
    local = invoke(*args, "--workers", "1")
    remote = invoke(*args, "--cluster", address)
    assert local.exit_code == 0 and remote.exit_code == 0, remote.stderr
    a, b = json.loads(local.stdout), json.loads(remote.stdout)
    assert b == a
    assert a["calibration"]["curves"]


def test_local_cluster_option_starts_and_stops_its_own(tmp_path):
    res = invoke(*SWEEP, "--cluster", "local:2")
    assert res.exit_code == 0, res.stderr
    assert "2 workers on a LocalCluster" in res.stderr
    assert len(json.loads(res.stdout)["rows"]) == 3


@pytest.mark.parametrize("how", ["option", "environment"])
def test_unreachable_scheduler_is_exit_2_naming_it(how):
    address = "tcp://127.0.0.1:9"  # discard: nothing listens
    env = {"FLAMECLI_CLUSTER_TIMEOUT": "1"}
    if how == "option":
        res = invoke(*SWEEP, "--cluster", address, env=env)
    else:
        res = invoke(*SWEEP, env={**env, "FLAMECLI_CLUSTER": address})
    assert res.exit_code == 2
    assert address in res.stderr and "cannot reach a Dask scheduler" in res.stderr
    assert res.stdout.strip().startswith("{") and json.loads(res.stdout)["error"]["kind"] == "bad_input"


@pytest.mark.parametrize("text", ["local:0", "local:x", "tcp://", "http://host:8786", "nohost"])
def test_bad_addresses_are_exit_2(text):
    res = invoke(*SWEEP, "--cluster", text)
    assert res.exit_code == 2
    assert "--cluster" in res.stderr


def test_parse_cluster():
    assert fd.parse_cluster("local") == ("local", None)
    assert fd.parse_cluster("local:3") == ("local", 3)
    assert fd.parse_cluster("local[2]") == ("local", 2)
    assert fd.parse_cluster("10.0.0.5:8786") == ("scheduler", "tcp://10.0.0.5:8786")
    assert fd.parse_cluster("tls://sched:8786") == ("scheduler", "tls://sched:8786")


def test_without_a_cluster_work_stays_on_local_processes(monkeypatch):
    monkeypatch.delenv("FLAMECLI_CLUSTER", raising=False)
    ex = fd.executor_from_option(None, 3)
    assert isinstance(ex, fd.LocalProcesses) and not ex.remote
    assert ex.workers == 3 and ex.job_threads == 1
    assert fd.executor_from_option(None, 1).job_threads is None
    assert ex.map(abs, [-1, 2, -3]) == [1, 2, 3]
    assert sorted(fd.LocalProcesses(1).as_completed(abs, [-4, 5])) == [(0, 4), (1, 5)]


def test_scratch_dir_for_files_the_workers_read(monkeypatch, tmp_path, capsys):
    class Remote:
        remote, cluster = True, None

    monkeypatch.delenv("FLAMECLI_SHARED_DIR", raising=False)
    assert fd.scratch_dir(Remote()) is None
    assert "FLAMECLI_SHARED_DIR" in capsys.readouterr().err  # a remote scheduler: warned
    assert fd.scratch_dir(fd.LocalProcesses(1)) is None
    assert capsys.readouterr().err == ""
    monkeypatch.setenv("FLAMECLI_SHARED_DIR", str(tmp_path))
    assert fd.scratch_dir(Remote()) == str(tmp_path)
    monkeypatch.setenv("FLAMECLI_SHARED_DIR", str(tmp_path / "missing"))
    with pytest.raises(fd.BadInput, match="not a folder"):
        fd.scratch_dir(Remote())
