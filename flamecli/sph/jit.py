"""Compiling kernels: every per-particle kernel exists twice, serial and parallel.

Starting numba's thread team costs more than the whole work of a small flame (the default
flame has about 1,250 particles), so :class:`Kernel` runs the serial compilation below a
:class:`Dispatch`'s ``parallel_min`` points and the parallel one above.  The dispatch is
passed, never global: a :class:`~flamecli.solver.Simulation` owns one and hands it to its
kernels and plugins (its warm-up runs a throwaway copy under :data:`PARALLEL` and
:data:`SERIAL` to compile both).  Every ``prange`` iteration writes only its own row, so
the two compilations give bit-identical results: determinism does not depend on the
thread count or on the threshold.
"""
from __future__ import annotations

import sys
import types
from dataclasses import dataclass

import numba as nb

_PAR = dict(cache=True, parallel=True, fastmath=False)
_SER = dict(cache=True, fastmath=False)


@dataclass(frozen=True)
class Dispatch:
    """Which compilation of a :class:`Kernel` runs: the parallel one for inputs of at least
    ``parallel_min`` points, else the serial one.  Immutable; passed to each call."""

    #: Below this many points starting the thread team costs more than the work of a small
    #: flame (measured: docs/speed.md).
    parallel_min: int = 8000

    def parallel(self, points: int) -> bool:
        return points >= self.parallel_min


DEFAULT = Dispatch()
PARALLEL = Dispatch(parallel_min=0)  # always the parallel compilation
SERIAL = Dispatch(parallel_min=sys.maxsize)  # always the serial compilation


class Kernel:
    """One kernel compiled twice, serial and parallel, from the same source; a call runs the
    parallel one where ``dispatch.parallel(len(args[size_arg]))`` (the first argument by
    default; ``dispatch`` a keyword, :data:`DEFAULT` when omitted).  Every iteration of every
    ``prange`` writes only its own row, so both give bit-identical results."""

    def __init__(self, fn, size_arg: int = 0):
        self.size_arg = size_arg
        # numba's cache is keyed by the function's qualified name, not by its flags: the
        # two compilations need two names or they overwrite each other's cache entries
        self.serial = nb.njit(**_SER)(_renamed(fn, "_serial"))
        self.parallel = nb.njit(**_PAR)(_renamed(fn, "_parallel"))
        self.__doc__ = fn.__doc__
        self.__name__ = fn.__name__

    def __call__(self, *args, dispatch: Dispatch = DEFAULT):
        if dispatch.parallel(args[self.size_arg].shape[0]):
            return self.parallel(*args)
        return self.serial(*args)


def _renamed(fn, suffix):
    copy = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + suffix, fn.__defaults__,
                              fn.__closure__)
    copy.__qualname__ = fn.__qualname__ + suffix
    return copy


def kernel(fn=None, *, size_arg: int = 0):
    """Decorator: ``@kernel`` or ``@kernel(size_arg=1)``."""
    if fn is None:
        return lambda f: Kernel(f, size_arg)
    return Kernel(fn, size_arg)


# --------------------------------------------------------------------------- the compile notice
def _warm_marker(key) -> "Path":
    """A marker in numba's cache folder for one combination of plugins and stages, keyed also
    by the sources' modification times (numba recompiles when a source changes, so the marker
    must change with it)."""
    import hashlib
    from pathlib import Path

    import numba

    here = Path(__file__).resolve().parent
    sources = []
    top = here.parent  # flamecli/: its modules, its packages and the plugins beside it
    packages = [top, *sorted(p.parent for p in top.glob("*/__init__.py"))]
    packages += [top.parent / "plugins", *sorted(p.parent for p in top.parent.glob("plugins/*/__init__.py"))]
    for package in packages:
        cached = {p.name.split(".")[0] for p in (package / "__pycache__").glob("*.nbi")}  # modules with kernels
        sources += sorted(p for p in package.glob("*.py") if p.stem in cached or numba.config.CACHE_DIR)
    stamp = repr((key, [(p.name, p.stat().st_mtime_ns) for p in sources]))
    folder = Path(numba.config.CACHE_DIR) if numba.config.CACHE_DIR else here / "__pycache__"
    name = f".flamecli-warm-{hashlib.sha1(stamp.encode()).hexdigest()[:16]}"
    return folder / name


def compiled_before(key) -> bool:
    """Whether this combination's kernels were compiled into numba's cache before: then the
    warm-up only loads them, and the compile notice stays quiet."""
    try:
        return _warm_marker(key).exists()
    except OSError:
        return False


def mark_compiled(key) -> None:
    try:
        marker = _warm_marker(key)
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.touch()
    except OSError:  # a read-only install: the notice then shows each time, which is harmless
        pass
