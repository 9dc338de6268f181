"""Lowest generalized eigenpairs K phi = omega^2 M phi (shift-invert Lanczos, CHOLMOD factor of K)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import SoftjaxError
from .linalg import as_solver

__all__ = ["lowest_modes", "modal_damping_ratios"]


def lowest_modes(K: sp.spmatrix, M: sp.spmatrix, k: int = 6, *, sigma: float = 0.0, solver: str = "auto",
                 factor=None):
    """(frequencies_hz (k,), shapes (n, k) M-orthonormal), ascending.

    Shift-invert around ``sigma`` (rad^2/s^2): eigsh with OPinv = (K - sigma M)^-1 factorized once; ``factor``: a
    factorization of K - sigma M already at hand (``solver.factorize``), reused instead of a new one.
    """
    n = K.shape[0]
    if k < 1 or k >= n:
        raise SoftjaxError(f"number of modes must be in [1, {n - 1}], got {k}")
    if n <= 400:
        import scipy.linalg as sla

        w, v = sla.eigh(K.toarray(), M.toarray())
        w, v = w[:k], v[:, :k]
    else:
        f = factor if factor is not None else as_solver(solver).factorize((K - sigma * M).tocsc())
        w, v = spla.eigsh(K, k=k, M=M, sigma=sigma, which="LM", OPinv=f.as_operator(), tol=1e-10)
        order = np.argsort(w)
        w, v = w[order], v[:, order]
    if np.any(w < -1e-8 * max(1.0, abs(w).max())):
        raise SoftjaxError(
            f"negative stiffness eigenvalue {w.min():.3g}: the equilibrium is unstable (buckled) or under-constrained"
        )
    freqs = np.sqrt(np.clip(w, 0.0, None)) / (2 * np.pi)
    return freqs, v


def modal_damping_ratios(freqs_hz, alpha: float, beta: float) -> np.ndarray:
    """Rayleigh modal damping zeta_i = alpha / (2 omega_i) + beta omega_i / 2."""
    w = 2 * np.pi * np.asarray(freqs_hz)
    return alpha / (2 * w) + beta * w / 2
