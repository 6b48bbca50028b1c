"""Fuzzing flame serve with schemathesis over its own OpenAPI schema: no 500, every response
matching its documented status, content type and schema, no file created outside --data.

CI runs a bounded number of examples per operation (FLAMECLI_FUZZ_EXAMPLES, default 10);
docs/serve.md gives the longer run (e.g. FLAMECLI_FUZZ_EXAMPLES=1000).
"""
import atexit
import json
import os
import shutil
import tempfile
from pathlib import Path

import pytest

pytest.importorskip("fastapi")
from hypothesis.configuration import set_hypothesis_home_dir  # noqa: E402

HYPOTHESIS_HOME = tempfile.mkdtemp(prefix="flame-serve-hypothesis-")
set_hypothesis_home_dir(HYPOTHESIS_HOME)  # not .hypothesis/ in the checkout
atexit.register(shutil.rmtree, HYPOTHESIS_HOME, True)
schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import (  # noqa: E402
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)

from flamecli.serve import db  # noqa: E402
from flamecli.serve.app import create_app  # noqa: E402

EXAMPLES = int(os.environ.get("FLAMECLI_FUZZ_EXAMPLES", "10"))
ROOT = Path(tempfile.mkdtemp(prefix="flame-serve-fuzz-"))
atexit.register(shutil.rmtree, ROOT, True)
DATA = ROOT / "data"
APP = create_app(DATA, workers=0, max_queued=200)  # jobs only queue: nothing runs while fuzzing


def _done_job() -> str:
    """A finished render made by hand, so that the file endpoints have something to serve."""
    store = db.JobStore(DATA / "jobs.sqlite")
    job_id = db.new_id()
    store.add(job_id, "render", {"kind": "render"}, frames=1)
    store.claim("fuzz", 60)
    folder = DATA / "jobs" / job_id
    folder.mkdir(parents=True)
    (folder / "frame_00000.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    (folder / "manifest.json").write_text(json.dumps({"frames": [{"file": "frame_00000.png"}], "preview": None}))
    store.finish(job_id, "fuzz", "done")
    store.close()
    return job_id


DONE = _done_job()
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


CWD = ROOT / "cwd"
CWD.mkdir()


def _outside() -> set[str]:
    """Every file under the fuzz root but outside --data (the tests run with the working
    folder inside the root, so a relative path written by the server shows here too)."""
    return {str(p) for p in ROOT.rglob("*") if DATA not in p.parents and p != DATA}


BEFORE = _outside()


@pytest.fixture(autouse=True, scope="module")
def _inside_the_root():
    old = os.getcwd()
    os.chdir(CWD)
    yield
    os.chdir(old)


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
def test_the_api_holds_its_schema(case):
    if "job_id" in (case.path_parameters or {}) and hash(str(case.path_parameters)) % 3 == 0:
        case.path_parameters["job_id"] = DONE  # a third of the cases ask about a real job
    case.call_and_validate(checks=[not_a_server_error, status_code_conformance, content_type_conformance,
                                   response_schema_conformance])


def test_no_file_was_created_outside_data():
    assert _outside() == BEFORE
