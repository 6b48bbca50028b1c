"""Fixtures shared by the service's tests."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def cluster():
    """A local Dask cluster of two single-threaded worker processes, one a test module:
    ``(scheduler address, client)``."""
    distributed = pytest.importorskip("distributed")
    lc = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=40)
    client = distributed.Client(lc)
    yield lc.scheduler_address, client
    client.close()
    lc.close()
