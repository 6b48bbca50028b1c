import os

import pytest

# A quiet, deterministic environment for every test.
os.environ.setdefault("NUMBA_NUM_THREADS", "2")


@pytest.fixture
def registry():
    from flamecli.plugins import registry as reg

    return reg()
