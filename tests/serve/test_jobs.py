"""Job specifications (flamecli.runs.jobs): validation against the CLI's declarations, limits,
paths refused from the network, and the command line a job turns into."""
import pytest

from flamecli.runs.jobs import JobError, Limits, job_args, validate_job


def _error(body, **kw) -> JobError:
    with pytest.raises(JobError) as info:
        validate_job(body, **kw)
    return info.value


def test_the_issue_example_validates_and_becomes_the_cli_command():
    job = validate_job({"kind": "render", "preset": "default", "knobs": {"height": 0.6},
                        "set": {"cg.rtol": 1e-6}, "seed": 1,
                        "options": {"duration": 1, "fps": 30, "size": "256x384", "renderer": "raymarch"}})
    assert job.frames == 30
    args = job_args(job, "/tmp/out")
    assert args[:3] == ["render", "--preset", "default"]
    for pair in (["--height", "0.6"], ["--set", "cg.rtol=1e-06"], ["--seed", "1"], ["--out", "/tmp/out"],
                 ["--duration", "1.0"], ["--fps", "30.0"], ["--size", "256x384"], ["--renderer", "raymarch"]):
        i = args.index(pair[0])
        assert args[i:i + 2] == pair
    assert args[-2:] == ["--json", "--quiet"]


@pytest.mark.parametrize("body, field, words", [
    ({"kind": "paint"}, "kind", "render, simulate, measure"),
    ({}, "kind", "missing"),
    ({"kind": "render", "colour": 1}, "colour", "unknown key"),
    ({"kind": "render", "knobs": {"height": 2}}, "knobs.height", "[0, 1]"),
    ({"kind": "render", "knobs": {"height": "tall"}}, "knobs.height", "wrong type"),
    ({"kind": "render", "knobs": {"colour": 0.5}}, "knobs.colour", "unknown knob"),
    ({"kind": "render", "set": {"cg.rtol": -1}}, "set.cg.rtol", "[1e-14, 0.5]"),
    ({"kind": "render", "set": {"cg.rtoll": 1e-6}}, "set.cg.rtoll", "did you mean 'cg.rtol'"),
    ({"kind": "render", "seed": -3}, "seed", "[0,"),
    ({"kind": "render", "options": {"size": "4096x4096"}}, "options.size", "1024"),
    ({"kind": "render", "options": {"size": 12}}, "options.size", "wrong type"),
    ({"kind": "render", "options": {"duration": 60}}, "options.duration", "(0, 20]"),
    ({"kind": "render", "options": {"fps": 0}}, "options.fps", "frames per second"),
    ({"kind": "render", "options": {"camera": "zoom=3"}}, "options.camera", "allowed: distance"),
    ({"kind": "render", "options": {"window": "auto"}}, "options.window", "allowed: duration"),
    ({"kind": "simulate", "options": {"steps": 10 ** 8}}, "options.steps", "limit"),
    ({"kind": "measure", "options": {"seeds": 99}}, "options.seeds", "[1, 10]"),
    ({"kind": "render", "preset": "no such preset"}, "preset", "available"),
    ({"kind": "render", "preset": {"knobs": {"height": 3}}}, "preset", "[0, 1]"),
])
def test_bad_jobs_name_the_field_and_the_allowed_values(body, field, words):
    err = _error(body)
    assert err.field == field
    assert words in err.message


def test_limits_are_the_operators():
    assert validate_job({"kind": "render", "options": {"size": "64x64"}}).options["size"] == "64x64"
    err = _error({"kind": "render", "options": {"size": "64x64"}}, limits=Limits(max_side=32))
    assert err.field == "options.size" and "32" in err.message
    err = _error({"kind": "render", "options": {"duration": 2, "fps": 30}}, limits=Limits(max_frames=10))
    assert err.field == "options.duration" and "at most 10" in err.message
    err = _error({"kind": "render", "knobs": {"volume": 1}}, limits=Limits(max_particles=100))
    assert err.field == "knobs.volume" and "particles" in err.message


def test_paths_on_the_server_are_refused_unless_allowed(tmp_path):
    for body, field in (({"kind": "render", "preset": "/etc/hostname.toml"}, "preset"),
                        ({"kind": "render", "options": {"ramp": "/etc/strip.png"}}, "options.ramp"),
                        ({"kind": "render", "set": {"calibrated.file": "/etc/passwd"}}, "set.calibrated.file"),
                        ({"kind": "render", "preset": {"ramp": "strip.png"}}, "preset.ramp")):
        err = _error(body)
        assert err.field == field and "not a file" in err.message
    preset = tmp_path / "mine.toml"
    preset.write_text('name = "mine"\n[knobs]\nheight = 0.7\n')
    job = validate_job({"kind": "simulate", "preset": str(preset)}, allow_paths=True)
    assert job_args(job, tmp_path / "out")[:3] == ["simulate", "--preset", str(preset)]


def test_an_inline_preset_is_written_beside_the_output_folder(tmp_path):
    job = validate_job({"kind": "render", "preset": {"name": "inline", "knobs": {"height": 0.3},
                                                     "ramp": [[0, 0, 0, 0], [1, 1, 0.5, 0]]},
                        "options": {"steps": 4, "every": 2, "flipbook": "2x1"}})
    assert job.frames == 2
    args = job_args(job, tmp_path / "job1")
    path = tmp_path / "job1.preset.toml"
    assert args[args.index("--preset") + 1] == str(path)
    from flamecli.config.presets import load_preset

    scene = load_preset(path)
    assert scene.name == "inline" and scene.knobs["height"] == 0.3
    assert not (tmp_path / "job1").exists()  # the output folder is the render's own


def test_a_job_round_trips_through_its_spec():
    job = validate_job({"kind": "measure", "knobs": {"spread": 0.4}, "seed": 2, "control": True,
                        "options": {"window": [0.2, 0.3], "seeds": 2}})
    again = validate_job(job.spec())
    assert again == job
    args = job_args(job, "unused")
    assert "--control" in args and args[args.index("--window") + 1] == "0.2:0.3"


def test_render_jobs_take_the_export_options_and_the_server_lists_their_files():
    job = validate_job({"kind": "render", "options": {"duration": 1, "format": "png,exr", "export": ["vdb", "ply"],
                                                      "flipbook": "2x2", "motion_vectors": True}})
    args = job_args(job, "out")
    assert args[args.index("--format") + 1] == "png,exr" and args[args.index("--export") + 1] == "vdb,ply"
    assert "--motion-vectors" in args
    assert "--motion-vectors" not in job_args(validate_job({"kind": "render", "options": {"motion_vectors": False}}),
                                              "out")
    for options, field in (({"motion_vectors": True}, "options.motion_vectors"),
                           ({"format": "tiff"}, "options.format"), ({"export": "obj"}, "options.export"),
                           ({"motion_vectors": "yes"}, "options.motion_vectors")):
        assert _error({"kind": "render", "options": options}).field == field
    from flamecli.serve.service import Service

    manifest = {"frames": [{"file": "frame_00000.png", "files": [{"file": "frame_00000.exr", "format": "exr"},
                                                                 {"file": "volume_00000.vdb", "format": "vdb"}]}],
                "exports": {"motion": {"image": "flipbook_motion.png"}}, "preview": None}
    names = Service.listed_files(None, manifest)
    assert {"frame_00000.png", "frame_00000.exr", "volume_00000.vdb", "flipbook_motion.png"} <= set(names)
