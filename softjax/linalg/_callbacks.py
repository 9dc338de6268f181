"""The JAX side of the host's sparse solves: matrices on a fixed pattern factorized by CHOLMOD/SuperLU through
``jax.pure_callback``, addressed by integer tokens, with a custom VJP:

    x = S^-1 b:   b_bar = S^-1 x_bar  (same factorization, S symmetric),   S_bar_ij = -b_bar_i x_j on the pattern

so the adjoint reuses the forward factorization and never forms a Jacobian. Under ``jax.vmap`` the callback
receives the whole batch and does one multi-right-hand-side solve. The callbacks run NumPy/CHOLMOD only (never
JAX): nothing in them can wait for an XLA computation.
"""

from __future__ import annotations

import itertools
import threading

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import SoftjaxError
from ._direct import as_solver

__all__ = ["FactorRegistry", "sparse_solve_functions"]


class FactorRegistry:
    """Host-side factorizations addressed by integer tokens.

    Keeps the ``capacity`` most recently used factorizations; the matrix values of up to 8x as many tokens
    are kept so that an evicted factorization (e.g. the forward pass's, needed again by the backward pass
    after many other solves) is recomputed instead of failing. Both are also bounded by ``memory`` (bytes, default
    2 GiB each): a factorization is counted as ``FACTOR_BYTES_PER_VALUE_BYTE`` x its matrix values' bytes, so large
    models keep fewer (P2 arm_coarse: 11 factorizations and 55 value arrays, where 16 and 128 could hold ~8 GB; the P1
    arms keep 16 and 128).
    """

    # a CHOLMOD factorization's memory over its matrix values' bytes: the RSS growth per cached factorization less
    # its kept values, P2 arm_coarse 0.16 GB per 39 MB of values (4.1x), P1 arm_paper 50 MB per 10.6 MB (4.7x)
    FACTOR_BYTES_PER_VALUE_BYTE = 5.0

    def __init__(self, pattern, solver="auto", capacity=16, memory: float = 2 * 2**30):
        value_bytes = 8 * max(int(pattern.nnz), 1)
        self.pattern = pattern
        self.capacity = max(2, min(int(capacity), int(memory // (self.FACTOR_BYTES_PER_VALUE_BYTE * value_bytes))))
        self.data_capacity = max(2 * self.capacity, min(8 * self.capacity, int(memory // value_bytes)))
        self.solver = as_solver(solver)
        self._factors: dict[int, object] = {}
        self._data: dict[int, tuple] = {}
        self._counter = itertools.count(1)
        self._lock = threading.Lock()
        self.factorizations = 0

    def _touch(self, store, tok):
        store[tok] = store.pop(tok)

    def _factor(self, tok):
        f = self._factors.get(tok)
        if f is None:
            entry = self._data.get(tok)
            if entry is None:
                raise SoftjaxError(f"factorization token {tok} is unknown or expired")
            f = self.solver.factorize(self.pattern.symmetric_csc(entry[1]))
            self.factorizations += 1
            self._factors[tok] = f
            while len(self._factors) > self.capacity:
                self._factors.pop(next(iter(self._factors)))
        else:
            self._touch(self._factors, tok)
        return f

    def factorize(self, data: np.ndarray) -> np.int32:
        data = np.array(data, dtype=np.float64, copy=True)
        key = (hash(data[:: max(1, data.size // 4096)].tobytes()), float(data.sum()))
        with self._lock:
            for tok, (k, ref) in self._data.items():
                if k == key and np.array_equal(ref, data):
                    self._touch(self._data, tok)
                    self._factor(tok)
                    return np.int32(tok)
            tok = next(self._counter)
            self._data[tok] = (key, data)
            while len(self._data) > self.data_capacity:
                old = next(iter(self._data))
                self._data.pop(old)
                self._factors.pop(old, None)
            self._factor(tok)
        return np.int32(tok)

    def factor(self, tok):
        """The factorization behind a token (recomputed if it was evicted)."""
        with self._lock:
            return self._factor(int(tok))

    def solve(self, tok, b):
        return self.factor(tok).solve(b)


def sparse_solve_functions(registry: FactorRegistry, n: int, rows, cols):
    """(factorize(data) -> token, solve(data, token, b) -> S^-1 b) as JAX functions with custom VJP."""

    def host_factorize(data):
        data = np.asarray(data)
        if data.ndim == 1:
            return registry.factorize(data)
        return np.array([registry.factorize(d) for d in data.reshape(-1, data.shape[-1])],
                        dtype=np.int32).reshape(data.shape[:-1])

    def host_solve(tok, b):
        tok, b = np.asarray(tok), np.asarray(b, dtype=np.float64)
        if b.ndim == 1:
            return registry.solve(tok, b)
        flat_t, flat_b = tok.reshape(-1), b.reshape(-1, n)
        out = np.empty_like(flat_b)
        for t in np.unique(flat_t):  # one multi-RHS solve per distinct matrix
            sel = np.where(flat_t == t)[0]
            out[sel] = registry.solve(t, flat_b[sel].T).T
        return out.reshape(b.shape)

    @jax.custom_vjp
    def factorize(data):  # an integer handle: no derivative (the gradient flows through ``solve``)
        return jax.pure_callback(host_factorize, jax.ShapeDtypeStruct((), jnp.int32), data,
                                 vmap_method="broadcast_all")

    factorize.defvjp(lambda data: (factorize(data), data), lambda data, _: (jnp.zeros_like(data),))

    def _solve_cb(tok, b):
        return jax.pure_callback(host_solve, jax.ShapeDtypeStruct(b.shape[-1:], jnp.float64), tok, b,
                                 vmap_method="broadcast_all")

    @jax.custom_vjp
    def solve(data, tok, b):
        return _solve_cb(tok, b)

    def fwd(data, tok, b):
        x = _solve_cb(tok, b)
        return x, (tok, x)

    def bwd(res, xbar):
        tok, x = res
        bbar = _solve_cb(tok, xbar)
        dbar = -bbar[rows] * x[cols]
        return dbar, None, bbar

    solve.defvjp(fwd, bwd)
    return factorize, solve
