"""The command line as a user types it: CliRunner for most, one real subprocess."""
import json
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from flamecli.cli.flame import main


def invoke(*args):
    runner = CliRunner()
    return runner.invoke(main, list(args), catch_exceptions=False)


def test_simulate_json_is_one_object_with_schema():
    res = invoke("simulate", "--preset", "default", "--steps", "30", "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)  # stdout holds exactly one JSON object
    for key in ("particles", "steps", "wall_seconds", "compile_seconds", "particle_steps_per_second", "finite",
                "temperature", "size", "deleted", "stages_run", "stage_seconds", "schema_version"):
        assert key in data, key
    assert data["steps"] == 30 and data["finite"] is True and data["particles"] > 0
    assert set(data["size"]) == {"lx", "ly", "lz", "width", "spread"}
    assert set(data["deleted"]) == {"cooled", "walls"}
    assert data["temperature"]["max"] <= 1000.0


def test_simulate_table_output():
    res = invoke("simulate", "--steps", "5", "--volume", "0.5", "--set", "cg.rtol=1e-6")
    assert res.exit_code == 0
    assert "particles" in res.stdout and "stage seconds" in res.stdout


@pytest.mark.parametrize("args,needle", [
    (["--volume", "1.5"], "'volume' = 1.5 is out of range: allowed [0, 1]"),
    (["--set", "cg.rtol=7"], "'cg.rtol'"),
    (["--set", "nonsense=1"], "unknown parameter 'nonsense'"),
    (["--set", "noequals"], "expected KEY=VALUE"),
    (["--thermal", "magic"], "unknown thermal plugin 'magic'"),
    (["--preset", "nope"], "unknown preset 'nope'"),
    (["--dt", "5"], "'dt'"),
])
def test_bad_input_exit_2_with_json_error(args, needle):
    res = invoke("simulate", "--steps", "2", "--json", *args)
    assert res.exit_code == 2
    err = json.loads(res.stdout)["error"]
    assert err["kind"] == "bad_input" and needle in err["message"]
    assert needle in res.stderr


def test_unstable_run_exits_1_with_named_error():
    res = invoke("simulate", "--steps", "20", "--thermal", "explicit", "--conductivity", "30", "--dt", "0.01", "--json")
    assert res.exit_code == 1
    err = json.loads(res.stdout)["error"]
    assert err["kind"] == "unstable" and err["stage"] == "heat" and err["step"] >= 1
    assert "dt*lambda_max" in err["message"]
    assert "nan" not in res.stdout.lower()


def test_save_npz(tmp_path):
    out = tmp_path / "state.npz"
    res = invoke("simulate", "--steps", "20", "--save", str(out), "--json")
    assert res.exit_code == 0
    data = np.load(out)
    n = json.loads(res.stdout)["particles"]
    assert data["x"].shape == (n, 3) and data["T"].shape == (n,)
    assert [p.name for p in tmp_path.iterdir()] == ["state.npz"]  # no temporary left behind


def test_save_into_missing_folder_is_bad_input(tmp_path):
    res = invoke("simulate", "--steps", "2", "--save", str(tmp_path / "no" / "s.npz"))
    assert res.exit_code == 2 and "does not exist" in res.stderr


def test_params_lists_core_and_plugin_keys():
    res = invoke("params", "--json")
    names = {p["name"] for p in json.loads(res.stdout)["params"]}
    assert {"volume", "dt", "conductivity", "pbf_relaxation", "cg.rtol", "cg.maxiter", "amg.rtol",
            "amg.maxiter"} <= names
    table = invoke("params").stdout
    assert "cg.rtol" in table and "[0, 1]" in table


def test_plugins_lists_every_kind():
    data = json.loads(invoke("plugins", "--json").stdout)["plugins"]
    assert {"grid", "kdtree", "brute"} <= {p["name"] for p in data["neighbours"]}
    assert {"none", "explicit", "cg", "amg"} <= {p["name"] for p in data["thermal"]}
    cg = next(p for p in data["thermal"] if p["name"] == "cg")
    assert cg["origin"] == "flamecli" and any(p["name"] == "cg.rtol" for p in cg["params"])


def test_presets_command():
    res = invoke("presets")
    assert res.exit_code == 0 and "thesis" in res.stdout and "default" in res.stdout


def test_help_explains():
    res = invoke("simulate", "--help")
    for option in ("--preset", "--volume", "--thermal", "--set", "--steps", "--json", "--save"):
        assert option in res.stdout


def test_real_subprocess_json():
    proc = subprocess.run([sys.executable, "-m", "flamecli", "simulate", "--steps", "10", "--json"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["steps"] == 10


def test_render_command_writes_frames_and_manifest(tmp_path):
    from flamecli.config.presets import preset_from_dict

    out = tmp_path / "frames"
    res = invoke("render", "--preset", "default", "--steps", "4", "--every", "2", "--preroll", "0.3",
                 "--size", "48x64", "--renderer", "raymarch", "--out", str(out), "--json", "--quiet")
    assert res.exit_code == 0, res.output
    manifest = json.loads(res.stdout)
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["frame_00000.png", "frame_00001.png", "manifest.json", "particles.npz",
                            ".flamecli-render"])
    # a 0.3 s pre-roll, then frames after 2 and 4 more steps (the step follows the
    # resolution: 6.3 ms at the presets' 4)
    pre = round(0.3 / manifest["sequence"]["dt"])
    assert [f["step"] for f in manifest["frames"]] == [pre + 2, pre + 4]
    from PIL import Image

    im = Image.open(out / "frame_00000.png")
    assert im.mode == "RGBA" and im.size == (48, 64)
    assert preset_from_dict(manifest["scene"]).resolve().params["emitter_radius"] > 0


def test_render_refuses_non_empty_folder(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    res = invoke("render", "--steps", "2", "--renderer", "raymarch", "--size", "32x32", "--out", str(tmp_path))
    assert res.exit_code == 2 and "--overwrite" in res.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["precious.txt"]


def test_saved_preset_loads_back_to_the_same_run(tmp_path):
    preset = tmp_path / "mine.toml"
    first = invoke("simulate", "--steps", "25", "--height", "0.7", "--set", "cg.rtol=1e-7", "--seed", "3",
                   "--save-preset", str(preset), "--json")
    assert first.exit_code == 0, first.output
    again = invoke("simulate", "--steps", "25", "--preset", str(preset), "--json")
    a, b = json.loads(first.stdout), json.loads(again.stdout)
    assert a["params"] == b["params"] and a["seed"] == b["seed"] == 3
    assert a["size"] == b["size"] and a["particles"] == b["particles"]  # the same run, bit for bit


def test_measure_sweep_all_reports_every_knob():
    res = invoke("measure", "--sweep", "all", "--points", "2", "--seeds", "1", "--window", "0.01:0.02", "--json",
                 "--quiet")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)["summary"]
    assert [r["knob"] for r in summary] == ["volume", "height", "spread", "turbulence"]
    assert all(set(r) >= {"r2", "max_deviation", "cross_talk"} for r in summary)


@pytest.mark.parametrize("args,needle", [
    (["--refine", "1", "--grid-levels", "0"], "--refine needs a grid"),
    (["--refine-seeds", "0"], "--refine-seeds = 0 is out of range: allowed [1, 1000]"),
    (["--grid-levels", "1"], "--grid-levels 1: 0, or at least 2"),
    (["--jacobian-seeds", "-1"], "--jacobian-seeds = -1 is out of range: allowed [0, 1000]"),
    (["--plan", "/no/such.toml"], "'/no/such.toml' does not exist"),
])
def test_calibrate_refuses_bad_options_before_any_work(args, needle):
    res = CliRunner().invoke(main, ["calibrate", *args])
    assert res.exit_code == 2, res.output
    assert needle in res.stderr


def test_calibrate_start_from_a_calibration_for_other_settings_is_bad_input(tmp_path):
    from flamecli.lab import calibration as cal

    data = cal.load()
    data["fingerprint"] = {**data["fingerprint"], "conductivity": 3.0}
    path = tmp_path / "other.json"
    path.write_text(json.dumps(data))
    res = CliRunner().invoke(main, ["calibrate", "--start-from", str(path), "--check-points", "0"])
    assert res.exit_code == 2, res.output
    # the fingerprint is in the thesis's time; the message in seconds (time scale 10)
    assert "conductivity: calibrated for 0.3," in res.stderr and "--start-from" in res.stderr


def test_measure_with_control_reports_each_seeds_loops():
    res = invoke("measure", "--control", "--height", "0.7", "--seeds", "2", "--window", "0.5:1.5", "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert len(data["control"]) == 2  # one report per seed
    for report in data["control"]:
        assert set(report["loops"]) == {"ly", "spread", "turbulence_metric"}
        for loop in report["loops"].values():
            assert "settled_after_s" in loop and loop["param_value"] is not None
