"""The particle state: one struct-of-arrays store that grows geometrically and compacts
in place, so the step does not reallocate every time particles are emitted or deleted.

Live particles are always ``[0, n)``; arrays beyond ``n`` are spare capacity.  The views
``positions``, ``velocities``, ... cover the live particles only.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .jit import DEFAULT, Dispatch, kernel

FIELDS_VEC = ("x", "v", "x_prev")
FIELDS_SCALAR = ("T", "rho", "k")


class ParticleState:
    """Fluid (flame) particles.  ``x`` positions (m), ``v`` velocities (m/s), ``x_prev``
    positions at the start of the step, ``T`` temperature (K), ``rho`` SPH density
    (kg/m^3), ``k`` thermal conductivity (W/(m K)).  All particles share one mass."""

    def __init__(self, capacity: int = 1024):
        self.n = 0
        self._cap = 0
        self._arrays: dict[str, np.ndarray] = {}
        self._scratch = np.zeros(0)  # permute's gather buffer, grown on demand
        self.reallocations = 0
        self._allocate(max(16, int(capacity)))

    # ---------------------------------------------------------------- storage
    def _allocate(self, capacity: int) -> None:
        new: dict[str, np.ndarray] = {}
        for name in FIELDS_VEC:
            new[name] = np.zeros((capacity, 3))
        for name in FIELDS_SCALAR:
            new[name] = np.zeros(capacity)
        for name, old in self._arrays.items():
            new[name][: self.n] = old[: self.n]
        self._arrays = new
        self._cap = capacity
        self.reallocations += 1

    @property
    def capacity(self) -> int:
        return self._cap

    def reserve(self, n_total: int) -> None:
        if n_total > self._cap:
            self._allocate(max(n_total, 2 * self._cap))

    def __getattr__(self, name: str) -> np.ndarray:
        arrays = self.__dict__.get("_arrays")
        if arrays is not None and name in arrays:
            return arrays[name][: self.__dict__["n"]]
        raise AttributeError(name)

    # readable aliases for the API
    @property
    def positions(self) -> np.ndarray:
        return self.x

    @property
    def velocities(self) -> np.ndarray:
        return self.v

    @property
    def temperatures(self) -> np.ndarray:
        return self.T

    @property
    def densities(self) -> np.ndarray:
        return self.rho

    # ---------------------------------------------------------------- growth
    def append(self, x: np.ndarray, v: np.ndarray, T: float | np.ndarray, k: float) -> slice:
        m = len(x)
        self.reserve(self.n + m)
        s = slice(self.n, self.n + m)
        a = self._arrays
        a["x"][s] = x
        a["x_prev"][s] = x
        a["v"][s] = v
        a["T"][s] = T
        a["k"][s] = k
        a["rho"][s] = 0.0
        self.n += m
        return s

    def compact(self, keep: np.ndarray) -> int:
        """Keep the live particles where ``keep`` is true, preserving their order (so runs
        stay deterministic).  Returns the number removed."""
        idx = np.flatnonzero(keep)
        removed = self.n - len(idx)
        if removed:
            for arr in self._arrays.values():  # in place, by one compiled loop (was arr[idx]: a fresh array a field)
                if arr.ndim == 1:  # a loop per width, as in permute
                    compact_column(idx, arr)
                elif arr.shape[1] == 3:
                    compact_rows3(idx, arr)
                else:
                    compact_rows(idx, arr.reshape(arr.shape[0], -1))
            self.n = len(idx)
        return removed

    def permute(self, order: np.ndarray, dispatch: Dispatch = DEFAULT, skip: tuple[str, ...] = ()) -> None:
        """Reorder the live particles: particle ``i`` becomes the old ``order[i]``.

        Every step, in the solver's reorder stage: each array is gathered by one compiled loop
        into a kept buffer and copied back in place (so views of the arrays stay valid), where
        NumPy's ``arr[order]`` allocated a fresh array per field (docs/speed.md).  ``skip``:
        arrays left as they are, which the caller recomputes itself (the solver's reorder
        predicts ``x_prev`` again from the permuted ``x``)."""
        n = self.n
        order = np.asarray(order)
        if order.shape != (n,):
            raise ValueError(f"order has shape {order.shape}, not ({n},)")
        unknown = set(skip) - set(self._arrays)
        if unknown:
            raise ValueError(f"unknown fields {sorted(unknown)}; the state has {list(self._arrays)}")
        if self._scratch.shape[0] < 3 * n:
            self._scratch = np.empty(3 * self._cap)
        for name, arr in self._arrays.items():
            if name in skip:
                continue
            # a kernel per width (3 and 1: every field today), whose row copy LLVM unrolls;
            # the generic one's loop over a width known only at run time measured 1.2 against
            # 0.6 ms for the reorder's five fields at 98k (docs/speed.md, eighth round)
            if arr.ndim == 1:
                gather_column(order, arr, self._scratch[:n], dispatch=dispatch)
            elif arr.shape[1] == 3:
                gather_rows3(order, arr, self._scratch[: 3 * n].reshape(n, 3), dispatch=dispatch)
            else:
                rows = arr.reshape(arr.shape[0], -1)
                scratch = self._scratch[: n * rows.shape[1]].reshape(n, rows.shape[1])
                gather_rows(order, rows, scratch, dispatch=dispatch)

    def as_dict(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name).copy() for name in self._arrays}


@kernel
def gather_rows(order, rows, scratch):
    """``rows[:n] = rows[order]`` through ``scratch`` (``n = len(order)``, a permutation of
    ``range(n)``): a gather, so bit-identical to NumPy's for any thread count."""
    n = order.shape[0]
    width = rows.shape[1]
    for i in nb.prange(n):
        src = order[i]
        for a in range(width):
            scratch[i, a] = rows[src, a]
    for i in nb.prange(n):
        for a in range(width):
            rows[i, a] = scratch[i, a]


@kernel
def gather_rows3(order, rows, scratch):
    """:func:`gather_rows` for rows of three (positions, velocities)."""
    n = order.shape[0]
    for i in nb.prange(n):
        src = np.uint64(order[i])  # unsigned: no wrap-around checks
        scratch[i, 0] = rows[src, 0]
        scratch[i, 1] = rows[src, 1]
        scratch[i, 2] = rows[src, 2]
    for i in nb.prange(n):
        rows[i, 0] = scratch[i, 0]
        rows[i, 1] = scratch[i, 1]
        rows[i, 2] = scratch[i, 2]


@kernel
def gather_column(order, column, scratch):
    """:func:`gather_rows` for a scalar field."""
    n = order.shape[0]
    for i in nb.prange(n):
        scratch[i] = column[np.uint64(order[i])]
    for i in nb.prange(n):
        column[i] = scratch[i]


@nb.njit(cache=True)
def compact_rows(idx, rows):
    """``rows[:m] = rows[idx]`` in place (``m = len(idx)``, ``idx`` ascending, so a row is read
    before it is overwritten), from the first row that moves: a copy, so bit-identical to
    NumPy's fancy indexing.  Serial: each row may read one that an earlier one moved from."""
    m = idx.shape[0]
    width = rows.shape[1]
    first = 0
    while first < m and idx[first] == first:
        first += 1
    for i in range(first, m):
        src = np.uint64(idx[i])  # unsigned: no wrap-around checks
        for a in range(width):
            rows[i, a] = rows[src, a]


@nb.njit(cache=True)
def compact_rows3(idx, rows):
    """:func:`compact_rows` for rows of three (positions, velocities)."""
    m = idx.shape[0]
    first = 0
    while first < m and idx[first] == first:
        first += 1
    for i in range(first, m):
        src = np.uint64(idx[i])
        rows[i, 0] = rows[src, 0]
        rows[i, 1] = rows[src, 1]
        rows[i, 2] = rows[src, 2]


@nb.njit(cache=True)
def compact_column(idx, column):
    """:func:`compact_rows` for a scalar field."""
    m = idx.shape[0]
    first = 0
    while first < m and idx[first] == first:
        first += 1
    for i in range(first, m):
        column[i] = column[np.uint64(idx[i])]
