"""Sparse direct factorizations: CHOLMOD (scikit-sparse) when available, SuperLU otherwise (the Solver protocol).

``SparseSolver`` keeps CHOLMOD's symbolic analysis for a fixed sparsity pattern and refactors
numerically (``Factor.cholesky``), so repeated Newton steps pay only the numeric factorization.
If the matrix is not positive definite (indefinite tangent under large deformation), LL^T fails
and the solver falls back to LU (SuperLU) and reports ``method == "superlu"``.
"""

from __future__ import annotations

import warnings
from typing import Protocol, runtime_checkable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import FactorizationError

__all__ = ["HAVE_CHOLMOD", "Factorization", "NotPositiveDefinite", "Solver", "SparseSolver", "as_solver", "factorize",
           "factor_threads", "superlu"]

try:  # pragma: no cover - depends on the machine
    from sksparse import cholmod as _cholmod

    HAVE_CHOLMOD = True
except Exception:  # ImportError or a broken shared library
    _cholmod = None
    HAVE_CHOLMOD = False


def factor_threads():
    """Context raising the thread count of the BLAS that CHOLMOD links (the system OpenBLAS) only while
    factorizing: supernodal Cholesky is BLAS-3 and ~2x faster on 2 threads, whereas small BLAS calls
    elsewhere are much slower threaded, so OPENBLAS_NUM_THREADS stays 1 for everything else.
    Thread count: $SOFTJAX_FACTOR_THREADS or all cores."""
    import contextlib
    import os

    n = int(os.environ.get("SOFTJAX_FACTOR_THREADS", os.cpu_count() or 1))
    global _BLAS_CTL
    if _BLAS_CTL is None:
        try:
            from threadpoolctl import ThreadpoolController

            ctl = ThreadpoolController()
            libs = [lib for lib in ctl.lib_controllers
                    if lib.internal_api == "openblas" and "site-packages" not in lib.filepath
                    and ".libs" not in lib.filepath]
            _BLAS_CTL = ctl.select(filepath=[lib.filepath for lib in libs]) if libs else False
        except Exception:  # threadpoolctl missing or unable to inspect
            _BLAS_CTL = False
    if not _BLAS_CTL or n <= 1:
        return contextlib.nullcontext()
    return _BLAS_CTL.limit(limits=n)


_BLAS_CTL = None


class NotPositiveDefinite(FactorizationError):
    """Cholesky failed: the matrix is not (numerically) positive definite."""


class Factorization:
    """A factorized sparse matrix A (n x n): ``solve(b)`` for vectors (n,) or blocks (n, k), ``solve_rows(B)`` for
    right-hand sides as the rows of a (k, n) array, ``logdet()`` where the method knows it (CHOLMOD)."""

    def __init__(self, method: str, solve, n: int, logdet=None, solve_rows=None):
        self.method = method
        self._solve = solve
        self.n = n
        self._logdet = logdet
        self._solve_rows = solve_rows

    def solve(self, b):
        b = np.asarray(b, dtype=np.float64)
        x = self._solve(b)
        return np.asarray(x).reshape(b.shape)

    __call__ = solve

    def solve_many(self, B):
        """Columns of B (n, k) -> A^-1 B (n, k)."""
        return self.solve(B)

    def solve_rows(self, B):
        """Rows of B (k, n) -> rows of the solutions (k, n) (in place and GIL-free for the ctypes CHOLMOD)."""
        B = np.asarray(B, dtype=np.float64)
        if self._solve_rows is not None:
            return self._solve_rows(B)
        return np.ascontiguousarray(self.solve(B.T).T)

    def logdet(self) -> float:
        """log det A (CHOLMOD factorizations only)."""
        if self._logdet is None:
            raise FactorizationError(f"log-determinant not available from a {self.method} factorization")
        return float(self._logdet())

    def as_operator(self) -> spla.LinearOperator:
        return spla.LinearOperator((self.n, self.n), matvec=self.solve, matmat=self.solve, dtype=np.float64)


@runtime_checkable
class Solver(Protocol):
    """What every sparse solver of softjax provides: ``factorize(A, positive_definite=False) -> Factorization``.
    With ``positive_definite=True`` a failed LL^T raises :class:`NotPositiveDefinite` instead of falling back to
    LU. Implementations: :class:`SparseSolver` ("auto", "cholmod", "superlu") and
    :class:`~softjax.linalg.NoGilSolver` (CHOLMOD through ctypes, GIL-free solves); pass one wherever a
    ``solver=`` argument is taken (a name is resolved by :func:`as_solver`)."""

    method: str

    def factorize(self, A, *, positive_definite: bool = False) -> Factorization: ...


def superlu(A: sp.spmatrix) -> Factorization:
    """LU factorization (SuperLU, COLAMD ordering): for indefinite or unsymmetric matrices."""
    try:
        lu = spla.splu(sp.csc_matrix(A), permc_spec="COLAMD")
    except RuntimeError as exc:
        raise FactorizationError(f"SuperLU failed: {exc} (singular matrix: missing boundary conditions?)") from None
    return Factorization("superlu", lu.solve, A.shape[0])


class SparseSolver:
    """Factorizes matrices, reusing CHOLMOD's symbolic analysis for every sparsity pattern it has seen (the last
    ``max_patterns``; one solver passed through a computation that factorizes several matrices of a few patterns
    again and again, e.g. the scheduled family's points, analyses each pattern once).

    ``method``: "auto" (CHOLMOD if installed, else SuperLU), "cholmod", or "superlu".
    ``positive_definite``: if True, LL^T failure raises :class:`NotPositiveDefinite` instead of
    falling back to LU (Newton uses this to detect indefinite tangents).
    """

    def __init__(self, method: str = "auto", *, max_patterns: int = 8):
        if method == "auto":
            method = "cholmod" if HAVE_CHOLMOD else "superlu"
        if method == "cholmod" and not HAVE_CHOLMOD:
            raise FactorizationError(
                "CHOLMOD requested but scikit-sparse is not installed (pip install 'softjax[cholmod]', "
                "needs libsuitesparse-dev)"
            )
        if method not in ("cholmod", "superlu"):
            raise ValueError(f"unknown factorization method {method!r}")
        self.method = method
        self.max_patterns = int(max_patterns)
        self._symbolic = {}  # pattern key -> CHOLMOD symbolic factor, oldest first

    @staticmethod
    def _pattern_key(A: sp.csc_matrix):
        """The sparsity pattern (shape, indptr, indices), hashed: a symbolic factor is valid for exactly one."""
        import zlib

        return (A.shape, A.nnz, zlib.crc32(np.ascontiguousarray(A.indptr).data),
                zlib.crc32(np.ascontiguousarray(A.indices).data))

    def factorize(self, A: sp.spmatrix, *, positive_definite: bool = False) -> Factorization:
        A = sp.csc_matrix(A)
        n = A.shape[0]
        if self.method == "superlu":
            return superlu(A)
        key = self._pattern_key(A)
        with warnings.catch_warnings():
            warnings.simplefilter("error", getattr(_cholmod, "CholmodWarning", Warning))
            try:
                symbolic = self._symbolic.pop(key, None)
                if symbolic is None:
                    # nested dissection gave the least fill on the arm (5.4M vs 5.6M nnz(L) for AMD)
                    symbolic = _cholmod.analyze(A, mode="supernodal", ordering_method="nesdis")
                self._symbolic[key] = symbolic  # most recently used last
                while len(self._symbolic) > self.max_patterns:
                    self._symbolic.pop(next(iter(self._symbolic)))
                with factor_threads():
                    f = symbolic.cholesky(A)
                return Factorization("cholmod", f.solve_A, n, logdet=f.logdet)
            except (_cholmod.CholmodNotPositiveDefiniteError, _cholmod.CholmodError, Warning) as exc:
                if positive_definite:
                    raise NotPositiveDefinite(f"CHOLMOD LL^T failed: {exc}") from None
        return superlu(A)


def factorize(A: sp.spmatrix, method: str | Solver = "auto") -> Factorization:
    """One-off factorization (Cholesky if possible, LU fallback)."""
    return as_solver(method).factorize(A)


def as_solver(solver: str | Solver = "auto") -> Solver:
    """A :class:`Solver` from a name ("auto", "cholmod", "superlu", "cholmod-nogil") or a solver object
    (returned as it is: strategies are passed as objects)."""
    if isinstance(solver, str):
        if solver == "cholmod-nogil":
            from ._cholmod_ctypes import NoGilSolver  # here: that module imports this one

            return NoGilSolver()
        return SparseSolver(solver)
    if not hasattr(solver, "factorize"):
        raise TypeError(f"solver must be a name or an object with factorize(A), got {solver!r}")
    return solver
