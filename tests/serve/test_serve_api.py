"""flame serve through the ASGI app (FastAPI's TestClient): submit, poll and fetch a short
render; cancel a running one; bad bodies; path traversal; the listings; security."""
import io
import json
import os
import time
import zipfile
from pathlib import Path

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx")
from click.testing import CliRunner  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402
from PIL import Image  # noqa: E402

from flamecli.serve import db  # noqa: E402
from flamecli.serve.app import create_app  # noqa: E402

TINY = {"duration": 0.1, "fps": 30, "size": "32x48", "renderer": "raymarch", "preroll": 0.05}


def _wait(client, job_id, states=("done", "failed", "cancelled"), timeout=180.0):
    deadline = time.monotonic() + timeout
    while True:
        r = client.get(f"/jobs/{job_id}")
        assert r.status_code == 200, r.text
        job = r.json()
        if job["state"] in states:
            return job
        assert time.monotonic() < deadline, f"job still {job['state']} after {timeout} s"
        time.sleep(0.2)


@pytest.fixture(scope="module")
def worker_client(tmp_path_factory):
    """One app with one worker for the tests that run jobs."""
    data = tmp_path_factory.mktemp("serve") / "data"
    with TestClient(create_app(data, workers=1, threads_per_job=1)) as client:
        client.data = data
        yield client


@pytest.fixture
def client(tmp_path):
    """An app without workers: jobs only queue."""
    with TestClient(create_app(tmp_path / "data", workers=0)) as c:
        c.data = tmp_path / "data"
        yield c


def test_submit_poll_and_fetch_a_short_render(worker_client):
    c = worker_client
    r = c.post("/jobs", json={"kind": "render", "preset": "default", "knobs": {"height": 0.6}, "seed": 1,
                              "threads": 1, "options": {**TINY, "preview": "gif"}})
    assert r.status_code == 201, r.text
    submitted = r.json()
    assert submitted["state"] == "queued" and db.is_id(submitted["id"])
    job_id = submitted["id"]
    assert c.get(f"/jobs/{job_id}/manifest").status_code == 404  # not before it is done
    job = _wait(c, job_id)
    assert job["state"] == "done", job["error"]
    assert job["progress"]["frames_done"] == job["progress"]["frames_total"] == 3
    assert job["progress"]["elapsed_s"] > 0 and job["error"] is None

    manifest = c.get(f"/jobs/{job_id}/manifest").json()
    assert [f["file"] for f in manifest["frames"]] == ["frame_00000.png", "frame_00001.png", "frame_00002.png"]
    assert manifest["scene"]["knobs"]["height"] == 0.6 and manifest["seed"] == 1
    for frame in manifest["frames"]:
        r = c.get(f"/jobs/{job_id}/files/{frame['file']}")
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        image = Image.open(io.BytesIO(r.content))
        assert image.size == (32, 48) and image.mode == "RGBA"
    preview = c.get(f"/jobs/{job_id}/preview")
    assert preview.status_code == 200 and preview.content[:6] in (b"GIF87a", b"GIF89a")
    assert c.get(f"/jobs/{job_id}/result").json()["frames"] == manifest["frames"]  # the --json stdout
    names = zipfile.ZipFile(io.BytesIO(c.get(f"/jobs/{job_id}/zip").content)).namelist()
    assert sorted(n.split("/")[1] for n in names) == sorted(
        ["frame_00000.png", "frame_00001.png", "frame_00002.png", "preview.gif", "manifest.json"])
    assert job_id in [j["id"] for j in c.get("/jobs").json()["jobs"]]


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie (its worker reaps it once it ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="needs /proc to see the job's process")
def test_cancel_stops_a_running_job_within_a_frame(worker_client):
    c = worker_client
    job_id = c.post("/jobs", json={"kind": "render", "threads": 1,
                                   "options": {"duration": 10, "fps": 30, "size": "64x64", "renderer": "raymarch",
                                               "preroll": 0.05}}).json()["id"]
    job_dir = c.data.resolve() / "jobs" / job_id
    pid_file = c.data.resolve() / "runs" / job_id / "pid"
    _wait(c, job_id, states=("running",))
    deadline = time.monotonic() + 60
    while not pid_file.exists():
        assert time.monotonic() < deadline, "the job's flame process never appeared"
        time.sleep(0.1)
    pid = int(pid_file.read_text().split()[0])
    assert _alive(pid)
    frames_at_cancel = len(list(job_dir.glob("frame_*.png")))
    r = c.delete(f"/jobs/{job_id}")
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    deadline = time.monotonic() + 30  # a bound, not a timing: the process group is signalled at once
    while _alive(pid):
        assert time.monotonic() < deadline, "the cancelled job's process is still running"
        time.sleep(0.05)
    assert len(list(job_dir.glob("frame_*.png"))) <= frames_at_cancel + 1  # at most the frame in hand
    assert not (job_dir / "manifest.json").exists()
    job = c.get(f"/jobs/{job_id}").json()
    assert job["state"] == "cancelled" and c.get(f"/jobs/{job_id}/manifest").status_code == 404
    # asked to, DELETE removes its files
    assert c.delete(f"/jobs/{job_id}", params={"remove_files": "true"}).json()["files_removed"] is True
    assert not job_dir.exists()


def test_cancel_a_queued_job(client):
    job_id = client.post("/jobs", json={"kind": "simulate"}).json()["id"]
    assert client.get(f"/jobs/{job_id}").json()["state"] == "queued"
    assert client.delete(f"/jobs/{job_id}").json()["state"] == "cancelled"
    assert client.delete("/jobs/" + "0" * 32).status_code == 404


@pytest.mark.parametrize("body, status, field", [
    ({"kind": "render", "colour": "red"}, 422, "colour"),                                  # unknown key
    ({"kind": "render", "options": {"shutter": 1}}, 422, "options.shutter"),               # unknown option
    ({"kind": "render", "knobs": {"height": 1.5}}, 422, "knobs.height"),                   # out of range
    ({"kind": "render", "set": {"cg.rtol": 2.0}}, 422, "set.cg.rtol"),                     # out of range
    ({"kind": "render", "knobs": {"height": "tall"}}, 422, "knobs.height"),                # wrong type
    ({"kind": "render", "seed": "one"}, 422, "seed"),                                      # wrong type
    ({"kind": "render", "options": {"size": "4096x4096"}}, 422, "options.size"),           # over a limit
    ({"kind": "render", "options": {"duration": 30, "fps": 30}}, 422, "options.duration"),  # over a limit
    (["kind", "render"], 422, "job"),                                                       # not an object
    ({"kind": "sculpt"}, 422, "kind"),
])
def test_bad_bodies_get_422_naming_the_field(client, body, status, field):
    r = client.post("/jobs", json=body)
    assert r.status_code == status, r.text
    error = r.json()["error"]
    assert error["kind"] == "bad_input" and error["field"] == field and error["message"]


def test_bad_bodies_that_are_not_jobs(client):
    r = client.post("/jobs", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "body"
    big = json.dumps({"kind": "render", "preset": {"description": "x" * 100_000}})
    r = client.post("/jobs", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["error"]["field"] == "body"

    def chunks():  # no content-length: the limit still holds while reading
        yield b'{"kind": "render", "preset": {"description": "'
        for _ in range(100):
            yield b"x" * 1000
        yield b'"}}'

    r = client.post("/jobs", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert client.get("/health").json()["jobs"]["queued"] == 0  # nothing was queued


def test_operator_limits_and_a_full_queue(tmp_path):
    from flamecli.runs.jobs import Limits

    with TestClient(create_app(tmp_path / "d", workers=0, max_queued=2, limits=Limits(max_frames=5))) as c:
        r = c.post("/jobs", json={"kind": "render", "options": {"duration": 1, "fps": 30}})
        assert r.status_code == 422 and r.json()["error"]["field"] == "options.duration"
        assert "at most 5" in r.json()["error"]["message"]
        assert [c.post("/jobs", json={"kind": "simulate"}).status_code for _ in range(3)] == [201, 201, 429]


def _fake_done_job(data: Path, files: dict[str, bytes], manifest: dict) -> str:
    """A finished render made by hand (no process), to test what is served."""
    store = db.JobStore(data / "jobs.sqlite")
    job_id = db.new_id()
    store.add(job_id, "render", {"kind": "render"}, frames=len(manifest.get("frames", [])))
    claimed = store.claim("test", 60)
    assert claimed["id"] == job_id
    folder = data / "jobs" / job_id
    folder.mkdir(parents=True)
    for name, content in files.items():
        (folder / name).write_bytes(content)
    (folder / "manifest.json").write_text(json.dumps(manifest))
    assert store.finish(job_id, "test", "done")
    store.close()
    return job_id


def test_path_traversal_is_a_404_and_reads_nothing_outside_the_job(client):
    data = client.data
    secret = b"SECRET-outside-the-job-folder"
    (data / "secret.txt").write_bytes(secret)
    (data / "jobs" / "secret.png").write_bytes(secret)
    job_id = _fake_done_job(data, {"frame_00000.png": b"\x89PNG frame", "particles.npz": secret,
                                   "other.png": secret},
                            {"frames": [{"file": "frame_00000.png"}], "preview": None, "flipbook": None})
    assert client.get(f"/jobs/{job_id}/files/frame_00000.png").content == b"\x89PNG frame"
    attempts = ["..", "../secret.png", "..%2Fsecret.png", "%2e%2e%2fsecret.png", "%252e%252e%252fsecret.png",
                "..%2F..%2Fsecret.txt", "%2Fetc%2Fpasswd", "/etc/passwd", "..\\secret.png", "%5c..%5csecret.png",
                "manifest.json", "particles.npz", "other.png", ".flamecli-render", "frame_00000.png%00.txt",
                "frame_00000.png/", "FRAME_00000.PNG", "frame_00000.png.."]
    for name in attempts:
        r = client.get(f"/jobs/{job_id}/files/{name}")
        if "/files/" in r.url.path:  # (the client resolves a bare '..' itself: no file is asked for)
            assert r.status_code == 404, (name, r.status_code)
        assert secret not in r.content and r.content != b"\x89PNG frame", name
    for path in (f"/jobs/{job_id}/../secret.txt", "/jobs/..%2F..%2Fsecret.txt/manifest", "/jobs/../secret.txt",
                 "/static/..%2F..%2Fapp.py", "/static/secret.txt"):
        r = client.get(path)
        assert r.status_code == 404 and secret not in r.content, path
    # a manifest that lists a path outside the folder is not followed either
    sneaky = _fake_done_job(data, {}, {"frames": [{"file": "../secret.png"}, {"file": "/etc/passwd"}],
                                       "preview": "../../secret.txt"})
    for name in ("../secret.png", "..%2Fsecret.png", "%2Fetc%2Fpasswd"):
        assert client.get(f"/jobs/{sneaky}/files/{name}").status_code == 404
    r = client.get(f"/jobs/{sneaky}/preview")
    assert r.status_code == 404 and secret not in r.content


def test_unknown_jobs_and_ids_are_404(client):
    for path in ("/jobs/nope", "/jobs/" + "f" * 32, "/jobs/" + "f" * 32 + "/manifest", "/jobs/..%2F/files/x"):
        r = client.get(path)
        assert r.status_code == 404 and r.json()["error"]["kind"] == "not_found"


def test_listings_match_the_cli(client):
    from flamecli.cli.flame import main

    runner = CliRunner()
    for path in ("presets", "params", "plugins"):
        cli = json.loads(runner.invoke(main, [path, "--json"]).stdout)  # a warning goes to stderr
        assert client.get(f"/{path}").json() == cli, path
    health = client.get("/health").json()
    assert health["status"] == "ok" and health["workers"] == {"configured": 0, "alive": 0}
    schema = client.get("/openapi.json").json()
    body = schema["paths"]["/jobs"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert body["properties"]["knobs"]["properties"]["height"]["maximum"] == 1.0
    page = client.get("/")
    assert page.status_code == 200 and "<form" in page.text and "/static/page.js" in page.text
    assert "fetch(" in client.get("/static/page.js").text


# --------------------------------------------------------------------------- security
def test_a_token_is_needed_for_every_request_and_compared_in_constant_time(tmp_path, monkeypatch):
    import secrets as secrets_module

    calls = []
    real = secrets_module.compare_digest

    def spy(a, b):
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr("flamecli.serve.app.secrets.compare_digest", spy)
    token = "t0ken-" + "x" * 20
    with TestClient(create_app(tmp_path / "d", workers=0, token=token)) as c:
        for path in ("/health", "/jobs", "/presets", "/openapi.json", "/jobs/" + "0" * 32):
            assert c.get(path).status_code == 401
            assert c.get(path, headers={"Authorization": "Bearer wrong"}).status_code == 401
            assert c.get(path, headers={"Authorization": f"Bearer {token}x"}).status_code == 401
            assert c.get(path, headers={"Authorization": token}).status_code == 401
        r = c.post("/jobs", json={"kind": "simulate"})
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert c.get("/health").json()["error"]["kind"] == "unauthorized"
        good = {"Authorization": f"Bearer {token}"}
        assert c.get("/health", headers=good).status_code == 200
        assert c.post("/jobs", json={"kind": "simulate"}, headers=good).status_code == 201
        assert c.get("/", headers={}).status_code == 200  # the page itself (static, no data) loads
    assert calls and all(b == f"Bearer {token}".encode() for _, b in calls)


def test_binding_outside_loopback_without_a_token_is_refused(tmp_path):
    from flamecli.cli.flame import main

    runner = CliRunner()
    for host in ("0.0.0.0", "::", "192.168.1.5", "example.org"):
        r = runner.invoke(main, ["serve", "--host", host, "--data", str(tmp_path / "d")])
        assert r.exit_code == 2, (host, r.output)
        assert "--token-file" in r.output
    short = tmp_path / "short.txt"
    short.write_text("abc\n")
    r = runner.invoke(main, ["serve", "--host", "0.0.0.0", "--token-file", str(short)])
    assert r.exit_code == 2 and "at least 16" in r.output
    r = runner.invoke(main, ["serve", "--token-file", str(tmp_path / "missing.txt")])
    assert r.exit_code == 2 and "cannot read" in r.output
    assert not (tmp_path / "d").exists()  # refused before anything was made

    from flamecli.cli.serve import is_loopback

    assert all(is_loopback(h) for h in ("127.0.0.1", "127.1.2.3", "::1", "[::1]", "localhost", "LOCALHOST"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "::", "10.0.0.1", "localhost.example.org"))


def test_missing_fastapi_or_uvicorn_names_the_extra(monkeypatch, tmp_path):
    import sys

    from flamecli.cli.flame import main

    monkeypatch.setitem(sys.modules, "uvicorn", None)  # import uvicorn -> ImportError
    r = CliRunner().invoke(main, ["serve", "--data", str(tmp_path / "d")])
    assert r.exit_code == 2
    assert "pip install 'flamecli[serve]'" in r.output and "uvicorn" in r.output


def test_a_port_in_use_is_exit_1(tmp_path):
    import socket

    from flamecli.cli.flame import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        r = CliRunner().invoke(main, ["serve", "--port", str(port), "--workers", "0", "--data", str(tmp_path / "d")])
    assert r.exit_code == 1, r.output
    assert "could not start" in r.output


def test_a_job_over_the_wall_time_limit_is_stopped_and_failed(tmp_path):
    with TestClient(create_app(tmp_path / "d", workers=1, wall_seconds=0.5, threads_per_job=1)) as c:
        r = c.post("/jobs", json={"kind": "render", "options": {**TINY, "duration": 10}})
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        job = _wait(c, job_id)
        assert job["state"] == "failed"
        assert job["error"]["kind"] == "limit" and "0.5 s" in job["error"]["message"]
        assert c.get(f"/jobs/{job_id}/result").status_code == 404


def test_the_server_imports_neither_numpy_nor_numba_before_it_listens(tmp_path):
    """`python -m flamecli serve` runs serve alone: the rest of the CLI (numpy, numba, scipy)
    is not imported before the server is up (python -X importtime lists every import, in
    order, on stderr; the server's own line comes right before uvicorn starts)."""
    import subprocess
    import sys

    from flamecli.serve.process import free_port, request, wait_for

    port = free_port()
    log = tmp_path / "stderr.txt"
    with open(log, "wb") as err:
        proc = subprocess.Popen([sys.executable, "-X", "importtime", "-m", "flamecli", "serve", "--port", str(port),
                                 "--data", str(tmp_path / "data"), "--workers", "0"], stderr=err,
                                stdout=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
        try:
            wait_for(lambda: _answers(request, port), 120, 0.1, "the server's first answer")
        finally:
            proc.terminate()
            proc.wait(30)
    text = log.read_text()
    before = text[:text.index("flame serve: http://")]
    imported = {line.rsplit("|", 1)[1].strip() for line in before.splitlines() if line.startswith("import time:")}
    assert {"fastapi", "uvicorn", "flamecli.serve.app"} <= imported  # the list is the server's imports
    heavy = sorted(m for m in imported if m.split(".")[0] in ("numpy", "numba", "scipy")
                   or m in ("flamecli.cli.flame", "flamecli.cli.look", "flamecli.render.look"))
    assert heavy == []


def _answers(request, port) -> bool:
    try:
        return request(port, "GET", "/health", timeout=2.0)[0] == 200
    except OSError:
        return False
