"""Full-order closed-loop analysis of the certified controller (paper §III, eqs. 9 and 17-20): the eigenvalues of
the continuous state-feedback loop A - B L Phi^T nearest 0 (:func:`closed_loop_rightmost`, to compare with the
certified decay rate of eqs. 19-20) and of the sampled-data loop plant + observer + controller nearest z = 1
(:func:`sampled_closed_loop_eigenvalues`), dense for small models and by shift-invert Arnoldi with the Woodbury
identity otherwise (only K is factorized; A and B of eq. 9).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..linalg import as_solver
from .controller import Controller

__all__ = ["closed_loop_rightmost", "sampled_closed_loop_eigenvalues"]


# --------------------------------------------------------------------------------------------- verification
def _a_inverse(lin, solver="auto", K_factor=None):
    """A^-1 (x) for A of eq. 9: A [v; d] = [f1; f2] <=> v = f2, d = -K^-1 (M f1 + D f2)."""
    n = lin.n
    Kf = K_factor if K_factor is not None else as_solver(solver).factorize(lin.K.tocsc())
    M, D = lin.M.tocsr(), lin.D.tocsr()

    def ainv(f):
        f = np.asarray(f)
        f1, f2 = f[:n], f[n:]
        return np.concatenate([f2, -Kf.solve(M @ f1 + D @ f2)])

    return ainv


def _plant_static(lin, solver="auto", K_factor=None):
    """(A^-1 as a function, B dense (2n x m), A^-1 B) for A, B of eq. 9: one K and one M factorization."""
    n = lin.n
    Ht = lin.H.T.toarray() if sp.issparse(lin.H) else np.asarray(lin.H).T
    ainv = _a_inverse(lin, solver, K_factor)
    Mf = as_solver(solver).factorize(lin.M.tocsc())
    B = np.vstack([Mf.solve(Ht), np.zeros((n, Ht.shape[1]))])
    AiB = np.column_stack([ainv(B[:, j]) for j in range(B.shape[1])])
    return ainv, B, AiB


def closed_loop_rightmost(lin, rom, L, *, k: int = 20, solver: str = "auto", K_factor=None) -> np.ndarray:
    """Eigenvalues of the full-order state-feedback loop A - B L Phi^T closest to 0 (= the rightmost for
    Rayleigh-damped structures): shift-invert Arnoldi with the Woodbury identity (only K is factorized;
    ``K_factor``: a factorization of lin.K to reuse). Dense for 2n <= 1200."""
    n = lin.n
    Phi_W = rom.test_basis
    kk = Phi_W.shape[1]
    if 2 * n <= 1200:
        A, B, _ = lin.dense_state_space()
        Phi = np.zeros((2 * n, 2 * kk))
        Phi[:n, :kk] = Phi_W
        Phi[n:, kk:] = Phi_W
        return np.linalg.eigvals(A - B @ L @ Phi.T)
    ainv, B, AiB = _plant_static(lin, solver, K_factor)

    def phit(x):
        return np.concatenate([Phi_W.T @ x[:n], Phi_W.T @ x[n:]])

    PhiAiB = np.column_stack([phit(AiB[:, j]) for j in range(AiB.shape[1])])  # r x m
    small = np.eye(L.shape[0]) - L @ PhiAiB  # (A - B L Phi^T)^-1 = A^-1 + A^-1 B (I - L Phi^T A^-1 B)^-1 L Phi^T A^-1
    lu = sla.lu_factor(small)

    def mv(x):
        y = ainv(np.asarray(x).reshape(-1))
        return y + AiB @ sla.lu_solve(lu, L @ phit(y))

    op = spla.LinearOperator((2 * n, 2 * n), matvec=mv, dtype=np.float64)
    nu = spla.eigs(op, k=k, which="LM", tol=1e-10, return_eigenvectors=False)
    return 1.0 / nu


def sampled_closed_loop_eigenvalues(lin, ctrl: Controller, *, k: int = 20, solver: str = "auto") -> np.ndarray:
    """Eigenvalues z of the full-order sampled-data loop (plant: trapezoidal rule over one control period h with
    the input held, x+ = Phi x + Gamma u; controller and observer as implemented, no saturation) nearest to
    z = 1, i.e. the slow ones: shift-invert Arnoldi on (J - I)^-1 using (Phi - I)^-1 = (hA)^-1 - I/2 and
    (Phi - I)^-1 Gamma = A^-1 B (only K is factorized). Dense for 2n <= 1200 (all eigenvalues)."""
    n, h = lin.n, ctrl.h
    N = -np.hstack([ctrl.L, ctrl.Bv_pinv if ctrl.disturbance_compensation else np.zeros_like(ctrl.Bv_pinv)])
    C = lin.C.toarray() if 2 * n <= 1200 else lin.C.tocsr()
    O = ctrl.Aa + ctrl.Ba @ N - ctrl.F @ ctrl.Ca
    if 2 * n <= 1200:
        A, B, Cd = lin.dense_state_space()
        I = np.eye(2 * n)
        lu = sla.lu_factor(I - 0.5 * h * A)
        Phi = sla.lu_solve(lu, I + 0.5 * h * A)
        Gam = sla.lu_solve(lu, h * B)
        J = np.block([[Phi, Gam @ N], [ctrl.F @ Cd, O]])
        return np.linalg.eigvals(J)
    ainv, B, AiB = _plant_static(lin, solver)
    CAiB = np.asarray(C @ AiB)
    na = O.shape[0]
    Sm = O - np.eye(na) - ctrl.F @ CAiB @ N
    lu = sla.lu_factor(Sm)

    def pinv_f(f):  # (Phi - I)^-1 f
        return ainv(f) / h - 0.5 * f

    def mv(x):
        x = np.asarray(x).reshape(-1)
        f, g = x[: 2 * n], x[2 * n:]
        pf = pinv_f(f)
        b = sla.lu_solve(lu, g - ctrl.F @ (C @ pf))
        a = pf - AiB @ (N @ b)
        return np.concatenate([a, b])

    op = spla.LinearOperator((2 * n + na, 2 * n + na), matvec=mv, dtype=np.float64)
    nu = spla.eigs(op, k=k, which="LM", tol=1e-10, return_eigenvectors=False)
    return 1.0 + 1.0 / nu
