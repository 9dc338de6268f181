"""Proper orthogonal decomposition of snapshot matrices (paper eqs. 13-15).

S = U Sigma V^T (eq. 14) is computed by a one-pass *streaming* (incremental) SVD over blocks of columns
(sequential Karhunen-Loeve, Levy & Lindenbaum 2000; Brand 2002): for each block B the current basis is
extended by the orthonormalized part of B outside it and the small core matrix [[Sigma, U^T B], [0, R]] is
re-diagonalized. Memory is O(n (max_rank + block)), never n x N, so a chunked HDF5 file of 10^5-10^6 columns on
the 37k-DOF arm streams through. The result is exact (to round-off) while the snapshot rank stays <= max_rank;
otherwise each update drops singular values below the max_rank-th, and the bound on what was dropped is
reported (``discarded_energy``). ||S||_F^2 is accumulated exactly, so captured energy fractions are exact.

Inner product: ``"euclidean"`` (default: the paper's SVD of S itself, eq. 14) or ``"mass"`` (x^T M y, the
kinetic-energy norm: POD of L^T S with M = L L^T, basis T = L^-T U, M-orthonormal). The default follows the
paper; ``"mass"`` weighs DOFs by the material they carry instead of by mesh density.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Iterable

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from .errors import SoftjaxError
from .linalg import HAVE_CHOLMOD
from .snapshots import SnapshotFile

__all__ = ["POD", "pod", "pod_from_file", "streaming_svd"]


def _orth_against(U, B, scale):
    """B = U P + Q R with Q orthonormal and orthogonal to U: classical Gram-Schmidt twice (CGS2), then a thin
    SVD of the remainder keeping only directions above round-off (``scale`` * 1e-13): a plain QR would return
    arbitrary columns for a remainder of low rank, not orthogonal to U, which corrupts the update."""
    if U is None or U.shape[1] == 0:
        P = np.zeros((0, B.shape[1]))
        Rres = B
    else:
        P = U.T @ B
        Rres = B - U @ P
        P2 = U.T @ Rres
        Rres = Rres - U @ P2
        P = P + P2
    Uq, sq, Vt = np.linalg.svd(Rres, full_matrices=False)
    keep = sq > 1e-13 * scale
    Q = Uq[:, keep]
    if U is not None and U.shape[1] and Q.shape[1]:
        Q = Q - U @ (U.T @ Q)  # one more pass: Q stays orthogonal to U to round-off
        Q, Rq = np.linalg.qr(Q)
        R = Rq @ (sq[keep, None] * Vt[keep])
    else:
        R = sq[keep, None] * Vt[keep]
    return P, Q, R


def streaming_svd(blocks: Iterable[np.ndarray], max_rank: int = 200, *, rtol: float = 1e-13):
    """Left singular vectors and singular values of the column concatenation of ``blocks`` (each n x b).

    Returns (U (n, k), s (k,), frobenius_sq, discarded_sq, n_columns); k <= max_rank. ``discarded_sq`` is the sum
    of squares of the singular values dropped by truncations (0 when the rank never exceeded max_rank).
    """
    U = s = None
    fro = 0.0
    dropped = 0.0
    ncols = 0
    for B in blocks:
        B = np.asarray(B, dtype=np.float64)
        if B.ndim == 1:
            B = B[:, None]
        if not np.all(np.isfinite(B)):
            raise SoftjaxError(f"snapshot block (columns {ncols}..{ncols + B.shape[1] - 1}) has NaN/inf values")
        ncols += B.shape[1]
        fro += float(np.sum(B * B))
        scale = float(np.linalg.norm(B)) + (float(s[0]) if s is not None and s.size else 0.0)
        if U is None:
            P, Q, R = _orth_against(None, B, scale)
            core = R
            basis = Q
        else:
            P, Q, R = _orth_against(U, B, scale)
            k, b = U.shape[1], B.shape[1]
            core = np.zeros((k + Q.shape[1], k + b))
            core[:k, :k] = np.diag(s)
            core[:k, k:] = P
            core[k:, k:] = R
            basis = np.hstack([U, Q])
        Uc, sc, _ = np.linalg.svd(core, full_matrices=False)
        keep = sc > rtol * max(sc[0] if sc.size else 0.0, 1e-300)
        keep[max_rank:] = False
        dropped += float(np.sum(sc[~keep] ** 2))
        U = basis @ Uc[:, keep]
        s = sc[keep]
    if U is None:
        raise SoftjaxError("no snapshot columns")
    return U, s, fro, dropped, ncols


@dataclasses.dataclass
class POD:
    """A POD basis: ``basis`` (n, k) orthonormal in ``inner_product``, singular values (k,), energy bookkeeping."""

    basis: np.ndarray
    singular_values: np.ndarray
    frobenius_sq: float
    discarded_sq: float
    n_snapshots: int
    inner_product: str = "euclidean"
    quantity: str = "acceleration"

    def energy_fraction(self, k: int | None = None) -> np.ndarray | float:
        """Captured fraction sum_{i<=k} sigma_i^2 / ||S||_F^2 (cumulative array if k is None)."""
        c = np.cumsum(self.singular_values**2) / self.frobenius_sq
        return c if k is None else float(c[k - 1])

    def sigma_fraction(self, k: int) -> float:
        """sum_{i<=k} sigma_i / sum_i sigma_i over the computed singular values (the paper's "71.4 % of Sigma"
        reads as this; a lower bound of nothing in general, exact when no singular value was truncated)."""
        return float(np.sum(self.singular_values[:k]) / np.sum(self.singular_values))

    def rank_for(self, tolerance: float) -> int:
        """Smallest k with 1 - energy_fraction(k) <= tolerance."""
        c = self.energy_fraction()
        idx = np.nonzero(1.0 - c <= tolerance)[0]
        if idx.size == 0:
            raise SoftjaxError(
                f"energy tolerance {tolerance:g} not reached by the {len(c)} computed POD vectors "
                f"(captured {c[-1]:.6f}); raise max_rank"
            )
        return int(idx[0] + 1)

    def truncated(self, k: int) -> np.ndarray:
        if not 1 <= k <= self.basis.shape[1]:
            raise SoftjaxError(f"POD rank {k} outside [1, {self.basis.shape[1]}] (computed vectors)")
        return self.basis[:, :k]

    def save(self, path):
        np.savez(path, basis=self.basis, singular_values=self.singular_values, frobenius_sq=self.frobenius_sq,
                 discarded_sq=self.discarded_sq, n_snapshots=self.n_snapshots, inner_product=self.inner_product,
                 quantity=self.quantity)


class _MassWeight:
    """M = P^T L L^T P (CHOLMOD, or dense Cholesky for small n): forward x -> L^T P x, back y -> P^T L^-T y."""

    def __init__(self, M: sp.spmatrix):
        M = sp.csc_matrix(M)
        self.n = M.shape[0]
        if HAVE_CHOLMOD:
            from sksparse.cholmod import cholesky

            f = cholesky(M, ordering_method="nesdis", mode="simplicial")
            self._f = f
            self._Lt = f.L().T.tocsr()
            self._dense = None
        elif self.n <= 6000:
            self._dense = sla.cholesky(M.toarray(), lower=True)
            self._f = None
        else:
            raise SoftjaxError("mass-weighted POD on more than 6000 DOFs needs CHOLMOD (pip install 'softjax[cholmod]')")

    def forward(self, B):
        if self._dense is not None:
            return self._dense.T @ B
        return self._Lt @ self._f.apply_P(B)

    def back(self, Y):
        if self._dense is not None:
            return sla.solve_triangular(self._dense.T, Y, lower=False)
        return self._f.apply_Pt(self._f.solve_Lt(Y, use_LDLt_decomposition=False))


def pod(snapshots, *, max_rank: int = 200, block: int = 256, inner_product: str = "euclidean", M=None,
        quantity: str = "acceleration") -> POD:
    """POD of a snapshot matrix (n, N) or an iterable of column blocks (eqs. 13-15)."""
    if inner_product not in ("euclidean", "mass"):
        raise SoftjaxError(f"inner product must be 'euclidean' or 'mass', got {inner_product!r}")
    if isinstance(snapshots, np.ndarray):
        S = snapshots
        if S.ndim != 2:
            raise SoftjaxError(f"snapshot matrix must be 2-D (n, N), got shape {S.shape}")
        blocks = (S[:, i : i + block] for i in range(0, S.shape[1], block))
    else:
        blocks = iter(snapshots)
    W = None
    if inner_product == "mass":
        if M is None:
            raise SoftjaxError("mass-weighted POD needs the mass matrix M")
        W = _MassWeight(M)
        blocks = (W.forward(np.asarray(B, dtype=np.float64)) for B in blocks)
    U, s, fro, dropped, N = streaming_svd(blocks, max_rank)
    if W is not None:
        U = W.back(U)
    return POD(U, s, fro, dropped, N, inner_product, quantity)


def pod_from_file(path, quantity: str = "acceleration", *, max_rank: int = 200, block: int = 512,
                  inner_product: str = "euclidean", M=None, allow_incomplete: bool = False) -> POD:
    """Stream a snapshot file of :func:`softjax.generate_snapshots` through :func:`pod`, ``block`` columns at a time."""
    path = Path(path)
    with SnapshotFile(path) as f:
        if not f.complete and not allow_incomplete:
            raise SoftjaxError(f"{path}: snapshot job not finished ({int(f.done.sum())}/{f.n_schedules} schedules); "
                               "rerun the snapshots command to resume it, or pass allow_incomplete")
        if quantity not in f.quantities:
            raise SoftjaxError(f"{path}: no {quantity!r} snapshots (file has {', '.join(f.quantities)})")
        ds = f.dataset(quantity)
        done = f.done
        S = f.snapshots_per_schedule
        cols = np.concatenate([np.arange(j * S, (j + 1) * S) for j in np.nonzero(done)[0]]) if done.any() else []
        if len(cols) == 0:
            raise SoftjaxError(f"{path}: no finished schedules")
        cols = np.asarray(cols)

        def blocks():
            for i in range(0, len(cols), block):
                c = cols[i : i + block]
                yield ds[:, c[0] : c[-1] + 1] if np.all(np.diff(c) == 1) else ds[:, c]

        return pod(blocks(), max_rank=max_rank, inner_product=inner_product, M=M, quantity=quantity)
