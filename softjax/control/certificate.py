"""Full-order stability certificate of a reduced feedback (paper §III, eqs. 19-20): the extended energy
V = x^T P x, P = P_e + Phi P_d Phi^T, of the full-order state x = (v, d) (A of eq. 9) and the exact reduction of
the 2n x 2n decay condition A_cl^T P + P A_cl + 2 g P <= 0 for u = -L Phi^T x to a small LMI (size m + r for
P_d = 0, the paper's form; m + r + r/2 with P_d), the gain LMIs solved on it, and dense full-order checks for
small models. The derivation follows.

**Certificate (eqs. 19-20).** For x = (v, d) and A of eq. 9, the extended energy (the authors' toolbox)

    P_e = [[(1+e) M, e M], [e M, (1+e) K + e D]],   0 < e,  (1+e) D - e M > 0   (e < a/(1-a) for D = aM + bK)

satisfies A^T P_e + P_e A = Q0 = blkdiag(-2(1+e) D + 2e M, -2e K) < 0: V = x^T P_e x decays at least at the
open-loop rate g_ol = min eig of the pencil (-Q0, 2 P_e). With the reduced feedback u = -L x_r, x_r = Phi^T x
(Phi = blkdiag(W, W), W = M T the Galerkin test basis), G = P_e B, the full-order closed loop
A_cl = A - B L Phi^T satisfies V' <= -2 g V for all x iff

    Q(g) - G L Phi^T - Phi L^T G^T <= 0,     Q(g) = Q0 + 2 g P_e                                  (LMI, 2n x 2n)

**Exact reduction** (:func:`reduced_certificate`). Let g < g_ol, so R = -Q(g) > 0, and U = [G, Phi] (2n x k,
k = m + r, full column rank), X(L) = [[0, L], [L^T, 0]]. Then G L Phi^T + Phi L^T G^T = U X(L) U^T and

    R + U X U^T >= 0  <=>  S^-1 + X(L) >= 0,     S = U^T R^-1 U   (k x k).

Proof: congruence with R^-1/2 gives I + Wt X Wt^T >= 0, Wt = R^-1/2 U. On the orthogonal complement of
range(Wt) the form is the identity, and range(Wt) is invariant, so the condition is I + R_w X R_w^T >= 0 for the
thin QR Wt = Q_w R_w, i.e. (congruence with R_w^-1) (R_w^T R_w)^-1 + X >= 0, and R_w^T R_w = Wt^T Wt = S.  (The
same holds with strict inequalities.) So the 2n x 2n LMI is equivalent to a (m + r) x (m + r) LMI whose data S
needs one sparse Cholesky factorization of R (2n x 2n) and k solves. For g >= g_ol, Q(g) is not negative
definite; feedback through r states cannot move the ~n eigenvalues of the pencil (-Q0, 2P_e) that accumulate at
e/(1+e+...) (high-frequency modes), so the certified rate saturates near the open-loop bound (the issue's
expectation): the rate is a constraint chosen below g_ol (:func:`softjax.control.design.synthesize`).
:func:`extended_certificate` applies the same lemma to P = P_e + Phi P_d Phi^T.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..linalg import as_solver
from .errors import ControlError, InfeasibleLMI
from .lmi import solve_lmi

__all__ = [
    "energy_matrices", "max_energy_coupling", "choose_energy_coupling", "open_loop_rate", "ReducedCertificate",
    "reduced_certificate", "certified_gain", "direct_certificate_lmi", "ExtendedCertificate", "extended_certificate",
    "certify_gain", "full_order_certificate", "reduced_certificate_value",
]


# --------------------------------------------------------------------------------------------- energy function
def energy_matrices(lin, e: float):
    """(P_e, Q0) of the certificate (sparse 2n x 2n, state x = (v, d)): P_e A + A^T P_e = Q0."""
    M, K, D = lin.M.tocsr(), lin.K.tocsr(), lin.D.tocsr()
    P = sp.bmat([[(1 + e) * M, e * M], [e * M, (1 + e) * K + e * D]], format="csc")
    Q0 = sp.block_diag([-2 * (1 + e) * D + 2 * e * M, -2 * e * K], format="csc")
    return P, Q0


def max_energy_coupling(lin) -> float:
    """Upper bound of e: (1+e) D - e M > 0. For D = aM + bK: a/(1-a) (inf for a >= 1)."""
    a = float(lin.alpha)
    return np.inf if a >= 1 else a / (1 - a)


def _mode_rate(w, e, a, b):
    """Open-loop certified rate of one Rayleigh mode (natural frequency w): min eig of (-Q0, 2P_e), 2 x 2."""
    w = np.asarray(w, dtype=np.float64)
    d = a + b * w * w
    p11, p12, p22 = 1 + e, e, (1 + e) * w * w + e * d
    q11, q22 = 2 * (1 + e) * d - 2 * e, 2 * e * w * w  # -Q0
    # det(-Q0 - 2 g P) = 0: (q11 - 2g p11)(q22 - 2g p22) - 4 g^2 p12^2 = 0, smallest root
    A2 = 4 * (p11 * p22 - p12 * p12)
    B2 = -2 * (q11 * p22 + q22 * p11)
    C2 = q11 * q22
    disc = np.sqrt(np.maximum(B2 * B2 - 4 * A2 * C2, 0.0))
    return (-B2 - disc) / (2 * A2)


def choose_energy_coupling(lin, omegas) -> tuple[float, float]:
    """e maximising the open-loop certified rate for Rayleigh damping, from the lowest natural frequencies
    ``omegas`` (rad/s) and, conservatively, every frequency above them. Returns (e, predicted rate)."""
    a, b = float(lin.alpha), float(lin.beta)
    emax = max_energy_coupling(lin)
    emax = 20.0 if not np.isfinite(emax) else emax
    omegas = np.asarray(omegas, dtype=np.float64)
    above = omegas.max() * np.logspace(0, 6, 400)
    grid = np.concatenate([omegas, above])
    best = (None, -np.inf)
    for e in emax * np.linspace(0.02, 0.98, 49):
        g = float(np.min(_mode_rate(grid, e, a, b)))
        if g > best[1]:
            best = (float(e), g)
    return best


def _block_inverse(lin, e, solver="auto"):
    """Operator (-Q0)^-1 (block diagonal, two SPD factorizations)."""
    n = lin.n
    M, K, D = lin.M.tocsc(), lin.K.tocsc(), lin.D.tocsc()
    A11 = (2 * (1 + e) * D - 2 * e * M).tocsc()
    try:
        f1 = as_solver(solver).factorize(A11, positive_definite=True)
    except Exception:
        raise ControlError(f"(1+e) D - e M is not positive definite for e = {e:g}: the energy certificate needs "
                           f"e < {max_energy_coupling(lin):.4g} (alpha = {lin.alpha:g})") from None
    f2 = as_solver(solver).factorize((2 * e * K).tocsc(), positive_definite=True)

    def mv(x):
        x = np.asarray(x).reshape(-1)
        return np.concatenate([f1.solve(x[:n]), f2.solve(x[n:])])

    return spla.LinearOperator((2 * n, 2 * n), matvec=mv, dtype=np.float64)


def open_loop_rate(lin, e: float, *, k: int = 4, solver: str = "auto") -> float:
    """g_ol: smallest eigenvalue of the pencil (-Q0, 2 P_e) — the decay rate V = x^T P_e x certifies without
    feedback (shift-invert Lanczos at 0; dense below 2n = 800)."""
    P, Q0 = energy_matrices(lin, e)
    if 2 * lin.n <= 800:
        w = sla.eigh(-Q0.toarray(), 2 * P.toarray(), eigvals_only=True)
        return float(w[0])
    w = spla.eigsh(-Q0, k=k, M=2 * P, sigma=0.0, which="LM", OPinv=_block_inverse(lin, e, solver),
                   tol=1e-10, return_eigenvectors=False)
    return float(np.min(w))


# --------------------------------------------------------------------------------------------- certificate LMI
def _U(lin, test_basis, e):
    """U = [G, Phi]: G = P_e B = [(1+e) H^T; e H^T] (no M solve), Phi = blkdiag(W, W)."""
    Ht = lin.H.T.toarray() if sp.issparse(lin.H) else np.asarray(lin.H).T
    W = np.asarray(test_basis)
    kk = W.shape[1]
    n = lin.n
    G = np.vstack([(1 + e) * Ht, e * Ht])
    Phi = np.zeros((2 * n, 2 * kk))
    Phi[:n, :kk] = W
    Phi[n:, kk:] = W
    return G, Phi


@dataclasses.dataclass
class ReducedCertificate:
    """S^-1 + X(L) >= 0 in scaled form: St^-1 + X(diag(sg) L diag(sp)) >= 0, St = S / (s s^T) (unit diagonal)."""

    S_scaled_inv: np.ndarray
    s_g: np.ndarray
    s_phi: np.ndarray
    rate: float
    e: float
    seconds: float

    def margin(self, L) -> float:
        """Smallest eigenvalue of the scaled certificate matrix for gain L (>= 0: certified)."""
        Lt = self.s_g[:, None] * np.asarray(L) * self.s_phi[None, :]
        m = len(self.s_g)
        X = np.zeros_like(self.S_scaled_inv)
        X[:m, m:] = Lt
        X[m:, :m] = Lt.T
        return float(np.linalg.eigvalsh(self.S_scaled_inv + X)[0])


def _certificate_gram(lin, e: float, rate: float, U, solver: str = "auto"):
    """S = U^T (-Q0 - 2 g P_e)^-1 U (symmetrized), one sparse Cholesky; shared by both certificate forms."""
    P, Q0 = energy_matrices(lin, e)
    R = (-Q0 - 2 * rate * P).tocsc()
    try:
        f = as_solver(solver).factorize(R, positive_definite=True)
    except Exception:
        raise InfeasibleLMI(f"certificate: -Q0 - 2 g P_e is not positive definite for g = {rate:g} 1/s: the "
                            "requested certified decay rate is not below the open-loop bound") from None
    S = U.T @ f.solve(U)
    S = 0.5 * (S + S.T)
    if np.any(np.diag(S) <= 0):
        raise ControlError("certificate: an input or reduced coordinate has no effect (zero column in [P_e B, Phi])")
    return S, P


def reduced_certificate(lin, test_basis, e: float, rate: float, *, solver: str = "auto") -> ReducedCertificate:
    """Data S = U^T (-Q0 - 2 g P_e)^-1 U of the exact (m + r)-size certificate LMI (module docstring)."""
    t0 = time.perf_counter()
    G, Phi = _U(lin, test_basis, e)
    S, _ = _certificate_gram(lin, e, rate, np.hstack([G, Phi]), solver)
    s = np.sqrt(np.diag(S))
    St = S / np.outer(s, s)
    w, V = np.linalg.eigh(St)
    if w[0] <= 1e-12 * w[-1]:
        raise ControlError("certificate: [P_e B, Phi] is (numerically) rank deficient — two actuators or basis "
                           f"vectors act identically (cond = {w[-1] / max(w[0], 1e-300):.2e})")
    Sinv = (V / w) @ V.T
    m = G.shape[1]
    # X(L) scaled: diag(1/s) ... the LMI S^-1 + X >= 0 <=> diag(s) (S^-1 + X) diag(s) = St^-1 + diag(s) X diag(s)
    return ReducedCertificate(0.5 * (Sinv + Sinv.T), s[:m], s[m:], float(rate), float(e), time.perf_counter() - t0)


def certified_gain(cert: ReducedCertificate, L_des, *, margin: float = 1e-6) -> tuple[np.ndarray, dict]:
    """Gain closest to ``L_des`` (scaled Frobenius norm) with St^-1 + X(L) >= margin I (cvxpy + Clarabel)."""
    import cvxpy as cp

    L_des = np.asarray(L_des, dtype=np.float64)
    m, r = len(cert.s_g), len(cert.s_phi)
    if L_des.shape != (m, r):
        raise ControlError(f"gain must be {m} x {r} (inputs x reduced states), got {L_des.shape}")
    Ltd = cert.s_g[:, None] * L_des * cert.s_phi[None, :]
    m0 = cert.margin(L_des)
    if m0 >= margin:
        return L_des, {"projected": False, "margin": m0, "distance": 0.0, "solver": None}
    Lt = cp.Variable((m, r))
    Z = cp.bmat([[np.zeros((m, m)), Lt], [Lt.T, np.zeros((r, r))]])
    Sinv = cert.S_scaled_inv
    con = [0.5 * ((Sinv + Z) + (Sinv + Z).T) >> margin * np.eye(m + r)]
    prob = cp.Problem(cp.Minimize(cp.norm(Lt - Ltd, "fro")), con)
    solver = solve_lmi(prob, "certified gain LMI")
    L = np.asarray(Lt.value) / cert.s_g[:, None] / cert.s_phi[None, :]
    return L, {"projected": True, "margin": cert.margin(L), "distance": float(prob.value),
               "relative_distance": float(prob.value / max(np.linalg.norm(Ltd), 1e-300)), "solver": solver}


def _affine(C0, mats, x):
    """C0 + sum_k x[k] mats[k] as a cvxpy expression (fast canonicalization: one sparse coefficient matrix)."""
    import cvxpy as cp

    n = C0.shape[0]
    Mcoef = sp.csr_matrix(np.stack([Mk.reshape(-1) for Mk in mats], axis=1))
    return C0 + cp.reshape(Mcoef @ x, (n, n), order="C")


def direct_certificate_lmi(lin, test_basis, e: float, rate: float, L_des, *, cert=None):
    """The same problem with the full 2n x 2n LMI (dense; small models only, for verification):
    min ||L - L_des|| (same scaling) s.t. Q0 + 2 g P_e - G L Phi^T - Phi L^T G^T <= 0."""
    import cvxpy as cp

    if 2 * lin.n > 600:
        raise ControlError(f"direct full-order LMI refused for 2n = {2 * lin.n} > 600 (use reduced_certificate)")
    cert = cert or reduced_certificate(lin, test_basis, e, rate)
    P, Q0 = energy_matrices(lin, e)
    Qg = (Q0 + 2 * rate * P).toarray()
    G, Phi = _U(lin, test_basis, e)
    m, r = G.shape[1], Phi.shape[1]
    dq = 1.0 / np.sqrt(np.abs(np.diag(Qg)))  # congruence scaling: N <= 0 <=> diag(dq) N diag(dq) <= 0
    Qg = dq[:, None] * Qg * dq[None, :]
    G, Phi = dq[:, None] * G, dq[:, None] * Phi
    sc = 1.0
    mats = []
    for i in range(m):
        for j in range(r):
            c = 1.0 / (cert.s_g[i] * cert.s_phi[j])
            O = np.outer(G[:, i], Phi[:, j]) * c
            mats.append(-(O + O.T) / sc)
    x = cp.Variable(m * r)
    N = _affine(Qg / sc, mats, x)
    Ltd = (cert.s_g[:, None] * np.asarray(L_des) * cert.s_phi[None, :]).reshape(-1)
    prob = cp.Problem(cp.Minimize(cp.norm(x - Ltd)), [0.5 * (N + N.T) << 0])
    solve_lmi(prob, "direct certificate LMI")
    Lt = np.asarray(x.value).reshape(m, r)
    return Lt / np.outer(cert.s_g, cert.s_phi), float(prob.value)


# --------------------------------------------------------------------------------------------- extended certificate
@dataclasses.dataclass
class ExtendedCertificate:
    """Data of the exact reduced LMI for V = x^T (P_e + Phi P_d Phi^T) x (see :func:`extended_certificate`)."""

    V: np.ndarray  # eigenvectors of the scaled S' with positive eigenvalues (m + r + k, q)
    w: np.ndarray  # those eigenvalues: the LMI is diag(1/w) + V^T X' V >= 0 (exact also if U' is rank deficient)
    s: np.ndarray  # scaling of U' = [G, Phi, Xi]
    Pinv_r: np.ndarray  # (Phi^T P_e^-1 Phi)^-1, scaled by s_phi
    m: int
    r: int
    rate: float
    e: float
    seconds: float


def extended_certificate(lin, rom, e: float, rate: float, *, solver: str = "auto") -> ExtendedCertificate:
    """S' = U'^T (-Q0 - 2 g P_e)^-1 U' with U' = [G, Phi, Xi], Xi = [D T; K T], and (Phi^T P_e^-1 Phi)^-1.

    With P = P_e + Phi P_d Phi^T (the energy plus a quadratic form of the reduced coordinates, eq. 20) and
    A_cl = A - B L Phi^T, Phi^T A = -E1 Xi^T + E2 E1^T Phi^T (E1, E2: the v_r and d_r rows), Phi^T B = B_r, so
    A_cl^T P + P A_cl + 2 g P = Q(g) - U' X'(L, P_d) U'^T with
    X' = [[0, L, 0], [L^T, -Om, P_d E1], [0, E1^T P_d, 0]],  Om = P_d (E2 E1^T - B_r L) + (.)^T P_d + 2 g P_d.
    By the lemma of the module docstring the 2n x 2n condition <= 0 is equivalent to S'^-1 + X' >= 0, and
    P > 0 to (Phi^T P_e^-1 Phi)^-1 + P_d > 0. Both are LMIs in P_d for a given L (size m + r + k and r).
    If U' is rank deficient (Wt = R^-1/2 U' = Y Sig V^T, thin SVD with Sig > 0), the same argument on range(Wt)
    gives Sig^-2 + V^T X' V >= 0, with V, Sig^2 the eigenpairs of S' = Wt^T Wt: that is the form used."""
    t0 = time.perf_counter()
    T, W = rom.basis, rom.test_basis
    G, Phi = _U(lin, W, e)
    Xi = np.vstack([lin.D @ T, lin.K @ T])
    S, P = _certificate_gram(lin, e, rate, np.hstack([G, Phi, Xi]), solver)
    s = np.sqrt(np.diag(S))
    St = S / np.outer(s, s)
    w, V = np.linalg.eigh(0.5 * (St + St.T))
    keep = w > 1e-12 * w[-1]  # U' may be rank deficient (e.g. Xi lies in range(Phi) for a modal basis)
    Vp, wp = V[:, keep], w[keep]
    m, r = G.shape[1], Phi.shape[1]
    sp_ = s[m:m + r]
    Gp = Phi.T @ _energy_solve(lin, e, solver)(Phi)
    Gp = 0.5 * (Gp + Gp.T) / np.outer(sp_, sp_)
    Pr = np.linalg.inv(Gp)
    return ExtendedCertificate(Vp, wp, s, 0.5 * (Pr + Pr.T), m, r, float(rate), float(e), time.perf_counter() - t0)


def _energy_solve(lin, e: float, solver="auto"):
    """X -> P_e^-1 X (X: (2n,) or (2n, k)) by block elimination on n x n factors: with a = 1+e,
    P_e = [[a M, e M], [e M, C]], C = (1+e) K + e D, the Schur complement S = C - (e^2/a) M gives
    y2 = S^-1 (f2 - (e/a) f1), y1 = M^-1 f1 / a - (e/a) y2 (two n x n factorizations instead of one 2n x 2n,
    ~2x faster on arm_paper). Raises NotPositiveDefinite where P_e is not positive definite."""
    n, a = lin.n, 1.0 + e
    M = lin.M.tocsc()
    Sm = ((1 + e) * lin.K + e * lin.D - (e * e / a) * M).tocsc()
    fs = as_solver(solver).factorize(Sm, positive_definite=True)
    fm = as_solver(solver).factorize(M, positive_definite=True)

    def solve(X):
        X = np.asarray(X, dtype=np.float64)
        f1, f2 = X[:n], X[n:]
        y2 = fs.solve(f2 - (e / a) * f1)
        return np.concatenate([fm.solve(f1) / a - (e / a) * y2, y2], axis=0)

    return solve


def _extended_lmi(cert: ExtendedCertificate, rom, L, Pd):
    """Scaled certificate matrix St'^-1 + diag(s) X' diag(s) as a cvxpy expression (Pd in scaled coordinates)."""
    import cvxpy as cp

    m, r, k = cert.m, cert.r, cert.r // 2
    s_g, s_p, s_x = cert.s[:m], cert.s[m:m + r], cert.s[m + r:]
    # physical P_d = diag(1/s_p) Pd diag(1/s_p) so that Phi P_d Phi^T scales like the scaled columns
    Dp = np.diag(1 / s_p)
    Pphys = Dp @ Pd @ Dp
    E1 = np.vstack([np.eye(k), np.zeros((k, k))])
    E2 = np.vstack([np.zeros((k, k)), np.eye(k)])
    Acl_r = E2 @ E1.T - rom.B @ L  # (Phi^T A_cl restricted to Phi) without the Xi part
    Om = Pphys @ Acl_r + Acl_r.T @ Pphys + 2 * cert.rate * Pphys
    Lt = s_g[:, None] * L * s_p[None, :]
    X12 = Lt
    X22 = -np.diag(s_p) @ Om @ np.diag(s_p)
    X23 = np.diag(s_p) @ Pphys @ E1 @ np.diag(s_x)
    Z = np.zeros
    X = cp.bmat([[Z((m, m)), X12, Z((m, k))], [X12.T, X22, X23], [Z((k, m)), X23.T, Z((k, k))]])
    M_ = np.diag(1.0 / cert.w) + cert.V.T @ X @ cert.V
    return 0.5 * (M_ + M_.T), Pd


def certify_gain(cert: ExtendedCertificate, rom, L, *, margin: float = 1e-7):
    """Find P_d with S'^-1 + X'(L, P_d) >= margin I and P > 0 (maximising the smallest eigenvalue t, bounded by 1).
    Returns (certified: bool, t, P_d physical or None)."""
    import cvxpy as cp

    r = cert.r
    Pd = cp.Variable((r, r), symmetric=True)
    t = cp.Variable()
    Mx, _ = _extended_lmi(cert, rom, np.asarray(L, dtype=np.float64), Pd)
    nm = Mx.shape[0]
    cons = [Mx >> t * np.eye(nm), cert.Pinv_r + Pd >> margin * np.eye(r), t <= 1.0, cp.norm(Pd, "fro") <= 1e8]
    prob = cp.Problem(cp.Maximize(t), cons)
    try:
        solve_lmi(prob, "gain certificate LMI")
    except InfeasibleLMI:
        return False, -np.inf, None
    tv = float(t.value)
    s_p = cert.s[cert.m:cert.m + r]
    P_phys = np.asarray(Pd.value) / np.outer(s_p, s_p)
    return tv >= margin, tv, P_phys


def full_order_certificate(lin, rom, e: float, rate: float, L, P_d) -> tuple[float, float]:
    """Independent dense check of the extended certificate (small models only): (max eig of the congruence-scaled
    A_cl^T P + P A_cl + 2 g P, min eig of the scaled P) for P = P_e + Phi P_d Phi^T; certified iff (<= 0, > 0)."""
    n = lin.n
    if 2 * n > 3000:
        raise ControlError(f"dense full-order check refused for 2n = {2 * n} > 3000")
    A, B, _ = lin.dense_state_space(max_n=1500)
    P, _ = energy_matrices(lin, e)
    _, Phi = _U(lin, rom.test_basis, e)
    Pm = P.toarray() + Phi @ np.asarray(P_d) @ Phi.T
    Acl = A - B @ np.asarray(L) @ Phi.T
    N = Acl.T @ Pm + Pm @ Acl + 2 * rate * Pm
    dn = 1.0 / np.sqrt(np.abs(np.diag(N)))
    dp = 1.0 / np.sqrt(np.abs(np.diag(Pm)))
    return (float(np.linalg.eigvalsh(0.5 * (N + N.T) * np.outer(dn, dn)).max()),
            float(np.linalg.eigvalsh(0.5 * (Pm + Pm.T) * np.outer(dp, dp)).min()))


def reduced_certificate_value(cert: "ExtendedCertificate", rom, L, P_d) -> float:
    """Smallest eigenvalue of the reduced extended certificate matrix for a given (L, physical P_d)."""
    import cvxpy as cp

    s_p = cert.s[cert.m:cert.m + cert.r]
    Mx, _ = _extended_lmi(cert, rom, np.asarray(L, dtype=np.float64), cp.Constant(np.outer(s_p, s_p) * P_d))
    return float(np.linalg.eigvalsh(Mx.value).min())
