"""CHOLMOD through ``ctypes``: factorizations whose solves and sparse products release the GIL.

scikit-sparse's ``solve_A`` holds the GIL for the whole solve, so host callbacks of several JAX devices (one per
batch shard in :mod:`softjax.snapshots`) would run one after the other. Foreign calls through ``ctypes`` release
it. :class:`NoGilSolver` implements the same :class:`~softjax.linalg.Solver` protocol as :class:`~softjax.linalg.SparseSolver` (LL^T only; matrices that are not
positive definite fall back to it); its factorizations also solve row blocks in place (``solve_rows``:
``cholmod_solve2`` with the workspace kept per thread), and :class:`NoGilSparse` multiplies row blocks by a sparse
matrix (``cholmod_sdmult``). The struct layouts are those of CHOLMOD 3-5 (checked with ``cholmod_version``; any
other version, or ``SOFTJAX_NOGIL_CHOLMOD=0``, disables this module's path: ``available()`` is False).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import threading

import numpy as np
import scipy.sparse as sp

from ..errors import FactorizationError
from ._direct import Factorization, SparseSolver, factor_threads

__all__ = ["NoGilSolver", "NoGilSparse"]

log = logging.getLogger("softjax.linalg")


class _CSparse(ctypes.Structure):
    _fields_ = [("nrow", ctypes.c_size_t), ("ncol", ctypes.c_size_t), ("nzmax", ctypes.c_size_t),
                ("p", ctypes.c_void_p), ("i", ctypes.c_void_p), ("nz", ctypes.c_void_p), ("x", ctypes.c_void_p),
                ("z", ctypes.c_void_p), ("stype", ctypes.c_int), ("itype", ctypes.c_int), ("xtype", ctypes.c_int),
                ("dtype", ctypes.c_int), ("sorted", ctypes.c_int), ("packed", ctypes.c_int)]


class _CDense(ctypes.Structure):
    _fields_ = [("nrow", ctypes.c_size_t), ("ncol", ctypes.c_size_t), ("nzmax", ctypes.c_size_t),
                ("d", ctypes.c_size_t), ("x", ctypes.c_void_p), ("z", ctypes.c_void_p), ("xtype", ctypes.c_int),
                ("dtype", ctypes.c_int)]


class _CFactorHead(ctypes.Structure):  # the first fields of cholmod_factor (stable across CHOLMOD versions)
    _fields_ = [("n", ctypes.c_size_t), ("minor", ctypes.c_size_t)]


_CHOLMOD_REAL, _CHOLMOD_DOUBLE, _CHOLMOD_A = 1, 0, 0
_COMMON_BYTES = 1 << 16  # cholmod_common is ~2.7 kB in CHOLMOD 3; generous for later versions
_cholmod_lib = None
_cholmod_tls = threading.local()


def _cholmod():
    """libcholmod through ctypes (foreign calls release the GIL), or None if it cannot be loaded."""
    global _cholmod_lib
    if _cholmod_lib is None:
        _cholmod_lib = False
        if os.environ.get("SOFTJAX_NOGIL_CHOLMOD", "1") != "0":
            try:
                name = ctypes.util.find_library("cholmod") or "libcholmod.so"
                lib = ctypes.CDLL(name)
                ver = (ctypes.c_int * 3)()
                lib.cholmod_version.argtypes = [ctypes.POINTER(ctypes.c_int)]
                lib.cholmod_version(ver)
                if not 3 <= ver[0] <= 5:  # the struct layouts below are those of CHOLMOD 3-5
                    log.info("libcholmod %d.%d.%d: GIL-free solves disabled", *ver)
                    return None
                vp, P = ctypes.c_void_p, ctypes.POINTER
                lib.cholmod_start.argtypes = [vp]
                lib.cholmod_analyze.argtypes = [P(_CSparse), vp]
                lib.cholmod_analyze.restype = vp
                lib.cholmod_factorize.argtypes = [P(_CSparse), vp, vp]
                lib.cholmod_solve.argtypes = [ctypes.c_int, vp, P(_CDense), vp]
                lib.cholmod_solve.restype = P(_CDense)
                lib.cholmod_solve2.argtypes = [ctypes.c_int, vp, P(_CDense), vp, P(P(_CDense)), vp, P(vp), P(vp),
                                               vp]
                lib.cholmod_solve2.restype = ctypes.c_int
                dbl2 = ctypes.c_double * 2
                lib.cholmod_sdmult.argtypes = [P(_CSparse), ctypes.c_int, dbl2, dbl2, P(_CDense), P(_CDense), vp]
                lib.cholmod_sdmult.restype = ctypes.c_int
                lib.cholmod_free_dense.argtypes = [P(P(_CDense)), vp]
                lib.cholmod_free_factor.argtypes = [P(vp), vp]
                _cholmod_lib = lib
            except (OSError, AttributeError):
                _cholmod_lib = False
    return _cholmod_lib or None


def _common():
    """A cholmod_common per thread (CHOLMOD's workspace and statistics are not thread-safe)."""
    c = getattr(_cholmod_tls, "common", None)
    if c is None:
        c = ctypes.create_string_buffer(_COMMON_BYTES)
        _cholmod().cholmod_start(c)
        _cholmod_tls.common = c
    return c


class _NoGilFactor:
    """A CHOLMOD LL^T factor owned through ctypes; ``solve`` releases the GIL for the whole solve."""

    def __init__(self, A: sp.csc_matrix):
        lib = _cholmod()
        A = sp.csc_matrix(A)
        A.sort_indices()
        self.n = A.shape[0]
        self._keep = (np.ascontiguousarray(A.indptr, dtype=np.int32), np.ascontiguousarray(A.indices, dtype=np.int32),
                      np.ascontiguousarray(A.data, dtype=np.float64))
        p, i, x = self._keep
        # stype = 1: the upper triangle is used (the pattern stores both)
        s = _CSparse(self.n, self.n, x.size, p.ctypes.data, i.ctypes.data, None, x.ctypes.data, None, 1, 0,
                     _CHOLMOD_REAL, _CHOLMOD_DOUBLE, 1, 1)
        c = _common()
        self._L = lib.cholmod_analyze(ctypes.byref(s), c)
        if not self._L:
            raise FactorizationError("CHOLMOD analysis failed")
        with factor_threads():
            lib.cholmod_factorize(ctypes.byref(s), self._L, c)
        self._keep = None
        if _CFactorHead.from_address(self._L).minor < self.n:
            self._free()
            raise FactorizationError("CHOLMOD LL^T failed (matrix not positive definite)")

    def _free(self):
        lib = _cholmod()
        if getattr(self, "_L", None) and lib is not None:
            L = ctypes.c_void_p(self._L)
            lib.cholmod_free_factor(ctypes.byref(L), _common())
            self._L = None

    def __del__(self):
        try:
            self._free()
        except Exception:  # pragma: no cover - interpreter shutdown
            pass

    def solve(self, b):
        lib = _cholmod()
        b = np.asarray(b, dtype=np.float64)
        B = np.asfortranarray(b.reshape(self.n, -1))
        k = B.shape[1]
        d = _CDense(self.n, k, self.n * k, self.n, B.ctypes.data, None, _CHOLMOD_REAL, _CHOLMOD_DOUBLE)
        c = _common()
        X = lib.cholmod_solve(_CHOLMOD_A, self._L, ctypes.byref(d), c)
        if not X:
            raise FactorizationError("CHOLMOD solve failed")
        try:
            view = np.ctypeslib.as_array(ctypes.cast(X.contents.x, ctypes.POINTER(ctypes.c_double)), shape=(k, self.n))
            out = view.T.copy()
        finally:
            lib.cholmod_free_dense(ctypes.byref(X), c)
        return out.reshape(b.shape)


    def solve_rows(self, b):
        """Right-hand sides as the rows of a C-ordered (k, n) array (= CHOLMOD's column-major n x k, read in
        place) -> solutions (k, n), written by ``cholmod_solve2`` straight into the returned array; the solve's
        workspace is kept per thread. No copies and no GIL for the whole solve."""
        lib = _cholmod()
        b = np.ascontiguousarray(b, dtype=np.float64)
        k = b.shape[0]
        if b.ndim != 2 or b.shape[1] != self.n:
            raise ValueError(f"right-hand sides must be (k, {self.n}), got {b.shape}")
        out = np.empty_like(b)
        B = _CDense(self.n, k, self.n * k, self.n, b.ctypes.data, None, _CHOLMOD_REAL, _CHOLMOD_DOUBLE)
        X = _CDense(self.n, k, self.n * k, self.n, out.ctypes.data, None, _CHOLMOD_REAL, _CHOLMOD_DOUBLE)
        Xp = ctypes.pointer(X)
        c = _common()
        ws = getattr(_cholmod_tls, "ws", None)
        if ws is None:
            ws = _cholmod_tls.ws = (ctypes.c_void_p(), ctypes.c_void_p())  # Y, E: CHOLMOD-owned, reused
        ok = lib.cholmod_solve2(_CHOLMOD_A, self._L, ctypes.byref(B), None, ctypes.byref(Xp), None,
                                ctypes.byref(ws[0]), ctypes.byref(ws[1]), c)
        if not ok:
            raise FactorizationError("CHOLMOD solve failed")
        if ctypes.addressof(Xp.contents) != ctypes.addressof(X):  # pragma: no cover - CHOLMOD reallocated X
            raise FactorizationError("CHOLMOD did not reuse the output array")
        return out


class NoGilSparse:
    """A sparse matrix for CHOLMOD's ``sdmult`` (Y = A X) through ctypes: GIL-free products with row blocks."""

    def __init__(self, A):
        A = sp.csc_matrix(A, dtype=np.float64, copy=True)
        A.eliminate_zeros()
        A.sort_indices()
        self.n = A.shape[0]
        self._keep = (np.ascontiguousarray(A.indptr, dtype=np.int32), np.ascontiguousarray(A.indices, dtype=np.int32),
                      np.ascontiguousarray(A.data, dtype=np.float64))
        p, i, x = self._keep
        # stype = 0: both triangles stored (a plain loop over the columns)
        self._A = _CSparse(A.shape[0], A.shape[1], x.size, p.ctypes.data, i.ctypes.data, None, x.ctypes.data, None,
                           0, 0, _CHOLMOD_REAL, _CHOLMOD_DOUBLE, 1, 1)
        self.nnz = int(x.size)

    def matmul_rows(self, X):
        """Rows of a C-ordered (k, n) array -> (k, n) products A x_i."""
        X = np.ascontiguousarray(X, dtype=np.float64)
        k = X.shape[0]
        Y = np.empty_like(X)
        dx = _CDense(self.n, k, self.n * k, self.n, X.ctypes.data, None, _CHOLMOD_REAL, _CHOLMOD_DOUBLE)
        dy = _CDense(self.n, k, self.n * k, self.n, Y.ctypes.data, None, _CHOLMOD_REAL, _CHOLMOD_DOUBLE)
        one, zero = (ctypes.c_double * 2)(1.0, 0.0), (ctypes.c_double * 2)(0.0, 0.0)
        if not _cholmod().cholmod_sdmult(ctypes.byref(self._A), 0, one, zero, ctypes.byref(dx), ctypes.byref(dy),
                                         _common()):
            raise FactorizationError("CHOLMOD sparse-dense product failed")
        return Y


class NoGilSolver:
    """Drop-in for :class:`softjax.linalg.SparseSolver` whose factorizations solve without holding the GIL
    (CHOLMOD through ctypes); matrices that are not positive definite fall back to ``SparseSolver``."""

    method = "cholmod-ctypes"

    def __init__(self):
        self._fallback = SparseSolver("auto")

    @staticmethod
    def available() -> bool:
        return _cholmod() is not None

    def factorize(self, A, *, positive_definite: bool = False):
        try:
            f = _NoGilFactor(A)
        except FactorizationError:
            return self._fallback.factorize(A, positive_definite=positive_definite)
        return Factorization(self.method, f.solve, f.n, solve_rows=f.solve_rows)
