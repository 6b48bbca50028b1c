"""``flame batch FILE``: every job validated first; each runs into its own folder; a failed job
is reported while the others go on; on a 2-worker LocalCluster (``--cluster tcp://...``) the
results and the frames are exactly the local ones."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from flamecli.cli.flame import main

BATCH = """
[[job]]
name = "meas"
kind = "measure"
knobs = { volume = 0.8 }
options = { window = "0:0.03", seeds = 1 }

[[job]]
name = "unstable"
kind = "simulate"
preset = { name = "unstable", plugins = { thermal = "explicit" }, params = { conductivity = 30.0, dt = 0.01 } }
options = { steps = 10 }

[[job]]
kind = "render"
options = { duration = 0.1, fps = 20, size = "32x32", renderer = "raymarch", preroll = 0.02 }
"""
TIMINGS = {"steps_per_second", "seconds", "wall_seconds", "timings", "compile_seconds"}


def invoke(*args):
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


def without_timings(value):
    if isinstance(value, dict):
        return {k: without_timings(v) for k, v in value.items() if k not in TIMINGS}
    if isinstance(value, list):
        return [without_timings(v) for v in value]
    return value


@pytest.fixture()
def batch_file(tmp_path):
    path = tmp_path / "jobs.toml"
    path.write_text(BATCH)
    return path


def check_run(res, out: Path):
    assert res.exit_code == 1  # one job failed ...
    result = json.loads(res.stdout)
    names = [j["name"] for j in result["jobs"]]
    assert names == ["meas", "unstable", "job-003"]  # ... in the file's order
    ok = {j["name"]: j["ok"] for j in result["jobs"]}
    assert ok == {"meas": True, "unstable": False, "job-003": True}  # ... and the others went on
    failed = result["jobs"][1]
    assert failed["exit_code"] == 1 and "unstable" in failed["error"]
    assert "job unstable failed" in res.stderr
    assert result["summary"] == {**result["summary"], "jobs": 3, "ok": 2, "failed": 1}
    assert (out / "meas" / "result.json").is_file()
    assert sorted(p.name for p in (out / "job-003").glob("frame_*.png")) == ["frame_00000.png", "frame_00001.png"]
    return result


def test_batch_runs_each_job_into_its_folder_and_reports_failures(batch_file, tmp_path):
    out = tmp_path / "out"
    result = check_run(invoke("batch", str(batch_file), "--out", str(out), "--json"), out)
    from flamecli.cli.batch import format_batch

    table = format_batch(result)  # what the command prints without --json
    assert "3 jobs: 2 ok, 1 failed" in table and "FAILED (1)" in table


def test_batch_on_a_cluster_equals_local(batch_file, tmp_path):
    distributed = pytest.importorskip("distributed")
    lc = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=40)
    try:
        local, remote = tmp_path / "local", tmp_path / "remote"
        a = check_run(invoke("batch", str(batch_file), "--out", str(local), "--json"), local)
        b = check_run(invoke("batch", str(batch_file), "--out", str(remote), "--json", "--cluster",
                             lc.scheduler_address), remote)
    finally:
        lc.close()
    assert "on the Dask scheduler" in b["summary"]["where"]
    measured = [json.loads((d / "meas" / "result.json").read_text()) for d in (local, remote)]
    assert without_timings(measured[0]) == without_timings(measured[1])
    frames = [sorted((d / "job-003").glob("frame_*.png")) for d in (local, remote)]
    assert [f.read_bytes() for f in frames[0]] == [f.read_bytes() for f in frames[1]]
    assert a["jobs"][1]["error"] == b["jobs"][1]["error"]


def test_a_bad_job_is_exit_2_before_anything_runs(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps([{"kind": "simulate"}, {"kind": "render", "knobs": {"height": 3}}]))
    out = tmp_path / "never"
    res = invoke("batch", str(path), "--out", str(out))
    assert res.exit_code == 2
    assert "job 2" in res.stderr and "knobs.height" in res.stderr
    assert not out.exists()


@pytest.mark.parametrize("text,message", [
    ("[[job]]\nkind = ", "not valid TOML"),
    ("", "non-empty list"),
    ('[[job]]\nname = "a b"\nkind = "simulate"\n', "folder name"),
    ('[[job]]\nname = "x"\nkind = "simulate"\n[[job]]\nname = "x"\nkind = "simulate"\n', "used twice"),
    ('[[jobz]]\nkind = "simulate"\n', "unknown top-level"),
])
def test_bad_files_are_exit_2(tmp_path, text, message):
    path = tmp_path / "jobs.toml"
    path.write_text(text)
    res = invoke("batch", str(path), "--out", str(tmp_path / "o"))
    assert res.exit_code == 2
    assert message in res.stderr


def test_json_batch_and_relative_preset_paths(tmp_path):
    from flamecli.cli.batch import load_batch

    (tmp_path / "mine.toml").write_text('name = "mine"\n[knobs]\nheight = 0.7\n')
    path = tmp_path / "jobs.json"
    path.write_text(json.dumps({"jobs": [{"name": "a", "kind": "simulate", "preset": "mine.toml"}]}))
    [(name, job)] = load_batch(path)
    assert name == "a" and job.preset == str((tmp_path / "mine.toml").resolve())
