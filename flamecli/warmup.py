"""Setting up a run's compute: numba's thread count, and the warm-up that compiles (or loads
from numba's cache) every kernel a scene uses before its first timed step."""
from __future__ import annotations

import math
import sys
import threading
import time

import numba
import numpy as np

from .errors import SimulationError
from .sph import fire, jit


def set_threads(threads: int | None) -> int:
    available = numba.config.NUMBA_NUM_THREADS
    n = available if threads is None else int(threads)
    if not 1 <= n <= available:
        from .config.params import BadInput

        raise BadInput(f"--threads {threads} is out of range: allowed [1, {available}]")
    numba.set_num_threads(n)
    return n


#: Plugin and stage combinations warmed in this process (a cache of what numba has loaded,
#: which is itself per process; it never changes a result).
_WARMED: set[tuple] = set()


def warm_up(sim) -> float:
    """Compile every kernel this scene uses, on a throwaway copy of the scene, so the run's
    ``wall_seconds`` exclude compilation.  The first run after install compiles for several
    seconds and says so on stderr, once; later runs load numba's cache."""
    key = (sim.scene.plugins["neighbours"], sim.scene.plugins["thermal"], tuple(sorted(sim.stages_run)))
    if key in _WARMED:
        return 0.0
    notice = threading.Timer(0.75, lambda: print(
        "flamecli: compiling numba kernels for these plugins and stages (once; cached afterwards)...",
        file=sys.stderr, flush=True))
    notice.daemon = True
    start = time.perf_counter()
    if not jit.compiled_before(key):  # loading the cache on a busy machine also takes a second
        notice.start()
    try:
        clone = type(sim)(sim.resolved, threads=sim.threads, registry=sim.registry, warmup=False)
        clone._warm_clone = True  # its solves say nothing
        clone.params["temperature_tolerance"] = math.inf  # the clone's values do not matter
        for dispatch in (jit.PARALLEL, jit.SERIAL):  # both compilations of every kernel (jit.Kernel)
            clone._use_dispatch(dispatch)
            for _ in range(2):
                if clone.state.n == 0:
                    clone._emit_carry = 8.0  # make sure there are particles to compile with
                clone.step()
            if clone._nbrs is not None and clone.state.n:  # fire.exposure's kernel takes the default
                n = clone.state.n
                fire.local_max_density(clone.state.rho, n, clone._nbrs.offsets, clone._nbrs.indices,
                                       np.empty(n), dispatch=dispatch)
            clone.size()
    except SimulationError:
        pass
    finally:
        notice.cancel()
    _WARMED.add(key)
    jit.mark_compiled(key)
    return time.perf_counter() - start
