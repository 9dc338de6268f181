"""Sparse linear algebra on the host: one :class:`Solver` protocol, three implementations.

* :class:`SparseSolver` ``("auto" | "cholmod" | "superlu")``: CHOLMOD LL^T through scikit-sparse (symbolic analyses
  kept for the last 8 sparsity patterns, LU fallback for matrices that are not positive definite), or SuperLU;
* :class:`NoGilSolver`: CHOLMOD through ctypes, whose solves release the GIL (host callbacks of several JAX
  devices run side by side) and solve row blocks in place;
* :func:`superlu`: a one-off LU;
* :class:`FactorRegistry` + :func:`sparse_solve_functions`: the JAX bridge, ``factorize(values) -> token`` and
  ``solve(values, token, b)`` as differentiable JAX functions whose host callbacks run these solvers.

Every ``solver=`` argument in softjax takes a name or any object implementing :class:`Solver`
(:func:`as_solver`). This is the only code that runs inside JAX host callbacks: NumPy and CHOLMOD, never JAX.
"""

from ._callbacks import FactorRegistry, sparse_solve_functions
from ._cholmod_ctypes import NoGilSolver, NoGilSparse
from ._direct import (
    HAVE_CHOLMOD,
    Factorization,
    NotPositiveDefinite,
    Solver,
    SparseSolver,
    as_solver,
    factor_threads,
    factorize,
    superlu,
)

__all__ = ["HAVE_CHOLMOD", "FactorRegistry", "Factorization", "NoGilSolver", "NoGilSparse", "NotPositiveDefinite", "Solver",
           "SparseSolver", "as_solver", "factor_threads", "factorize", "sparse_solve_functions", "superlu"]
