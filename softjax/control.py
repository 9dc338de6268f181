"""Reduced-order feedback with a full-order stability certificate, and an unknown-input observer (paper §III,
eqs. 17-20).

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
expectation). We therefore certify a chosen rate g_c < g_ol (default 0.5 g_ol) as a *constraint* and optimise
the reduced loop's performance inside it: L is the certified gain closest (Frobenius, scaled) to the LQR gain of
the ROM (weights on marker positions, marker velocities and pressures). If the LQR gain is already certified it
is kept.

**Observer (eq. 17).** Discrete time at the control period h: the ROM (zero-order hold) augmented with an unknown
generalized force w in the reduced equations (the reduction error and nonlinearity, eq. 17's omega, modelled
as slowly varying): xi = (x_r, w), xi+ = A_a xi + B_a u + F (y - y0 - C_a xi). F from an ISS-type LMI: a
discrete bounded-real-lemma bound gamma on the gain from (drift of w, measurement noise) to the estimation error,
with all observer poles inside radius rho. The estimated w is cancelled in the control (offset-free pose
holding): u = u_ref - L (x_hat - x_ref) - B_v^+ (w_hat - w_ref), where (x_ref, w_ref) is the observer's fixed
point at the target equilibrium (so the target is an exact equilibrium of the closed loop).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import SoftjaxError
from .linalg import SparseSolver

__all__ = [
    "ControlError", "InfeasibleLMI", "energy_matrices", "max_energy_coupling", "choose_energy_coupling",
    "open_loop_rate", "reduced_certificate", "certified_gain", "direct_certificate_lmi", "lqr_gain",
    "design_observer", "Controller", "synthesize", "load_controller", "closed_loop_rightmost",
    "sampled_closed_loop_eigenvalues", "ExtendedCertificate", "extended_certificate", "certify_gain",
    "full_order_certificate", "reduced_certificate_value",
]


class ControlError(SoftjaxError):
    """Controller synthesis failed (bad dimensions, unsuitable model)."""


class InfeasibleLMI(ControlError):
    """An LMI had no solution (the message names which and why)."""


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
    s = SparseSolver(solver)
    try:
        f1 = s.factorize(A11, positive_definite=True)
    except Exception:
        raise ControlError(f"(1+e) D - e M is not positive definite for e = {e:g}: the energy certificate needs "
                           f"e < {max_energy_coupling(lin):.4g} (alpha = {lin.alpha:g})") from None
    f2 = SparseSolver(solver).factorize((2 * e * K).tocsc(), positive_definite=True)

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
        f = SparseSolver(solver).factorize(R, positive_definite=True)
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


def _solve(prob, what):
    import cvxpy as cp

    opts = {"CLARABEL": dict(tol_feas=1e-7, tol_gap_abs=1e-7, tol_gap_rel=1e-7), "SCS": dict(eps=1e-7, max_iters=20000)}
    last = None
    for solver in ("CLARABEL", "SCS"):
        try:
            prob.solve(solver=solver, **opts[solver])
        except (cp.error.SolverError, Exception) as exc:  # noqa: BLE001 — try the fallback solver
            last = exc
            continue
        if prob.status in ("optimal", "optimal_inaccurate"):
            return solver
        last = prob.status
    raise InfeasibleLMI(f"{what}: no solution (solver status {last}); relax the requested rate or weights")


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
    solver = _solve(prob, "certified gain LMI")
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
    _solve(prob, "direct certificate LMI")
    Lt = np.asarray(x.value).reshape(m, r)
    return Lt / np.outer(cert.s_g, cert.s_phi), float(prob.value)


# --------------------------------------------------------------------------------------------- LQR + observer
def lqr_gain(rom, *, position_scale: float = 1e-3, input_scale=None, velocity_scale: float | None = None,
             input_weight: float = 1.0):
    """Continuous LQR gain of the ROM: cost  sum |y_i|^2 / position_scale^2 + |y_i'|^2 / velocity_scale^2
    + input_weight * sum (u_j / input_scale_j)^2  (marker displacements y in m, pressures u in Pa)."""
    A, B, C = rom.A, rom.B, rom.C
    k = rom.k
    m = B.shape[1]
    Cd = C[:, k:]  # markers depend on d_r only
    w1 = float(np.sqrt(max(np.min(np.abs(np.linalg.eigvals(A))) ** 2, 1e-12)))
    vs = velocity_scale or position_scale * w1
    Q = np.zeros((2 * k, 2 * k))
    Q[:k, :k] = Cd.T @ Cd / vs**2
    Q[k:, k:] = Cd.T @ Cd / position_scale**2
    Q = 0.5 * (Q + Q.T) + 1e-9 * np.trace(Q) / (2 * k) * np.eye(2 * k)
    us = np.ones(m) if input_scale is None else np.broadcast_to(np.asarray(input_scale, dtype=np.float64), (m,))
    Rm = input_weight * np.diag(1.0 / us**2)
    X = sla.solve_continuous_are(A, B, Q, Rm)
    return np.linalg.solve(Rm, B.T @ X)


def _augmented(rom, h):
    """ZOH discretization at h of x_r' = A x_r + B u + E w, w' = 0 (E: w acts as a force on the v_r equations)."""
    r, k, m = rom.r, rom.k, rom.B.shape[1]
    E = np.vstack([np.eye(k), np.zeros((k, k))])
    na = r + k
    Ac = np.zeros((na + m, na + m))
    Ac[:r, :r] = rom.A
    Ac[:r, r:na] = E
    Ac[:r, na:] = rom.B
    Ed = sla.expm(Ac * h)
    Aa, Ba = Ed[:na, :na], Ed[:na, na:]
    Ca = np.hstack([rom.C, np.zeros((rom.C.shape[0], k))])
    return Aa, Ba, Ca, E


def design_observer(rom, h: float, *, rho: float | None = None, noise: float = 1e-4, drift: float | None = None,
                    u_scale: float = 40e3, observer_rate: float = 5.0):
    """Observer gain F (na x p) for xi = (x_r, w), predictor form xi+ = A_a xi + B_a u + F (y - C_a xi).

    LMIs (cvxpy + Clarabel) in P > 0, Y = P F: pole radius rho ([[rho P, P A_e], [A_e^T P, rho P]] > 0) and the
    discrete bounded-real lemma for e+ = A_e e + [Bd*drift, -F*noise] (delta, nu), z = x_r-error, gamma
    minimised. ``noise``: marker noise level (m); ``drift``: per-step change of w relative to the force of a
    cavity at ``u_scale`` Pa (default 1 % per 0.1 s); ``rho`` (default exp(-observer_rate h)). Returns (F, info)."""
    import cvxpy as cp

    Aa, Ba, Ca, _ = _augmented(rom, h)
    na, p, r, k = Aa.shape[0], Ca.shape[0], rom.r, rom.k
    # diagonal state scaling from the static response to full pressure and its force
    Bv = rom.B[:k]
    xs = np.abs(np.linalg.solve(rom.A, rom.B)).max(axis=1) * u_scale
    wr = np.sqrt(np.max(np.abs(np.linalg.eigvals(rom.A))) * np.min(np.abs(np.linalg.eigvals(rom.A))))
    ws = np.abs(Bv).max(axis=1) * u_scale
    sc = np.concatenate([np.maximum(xs, 1e-12 * xs.max()), np.maximum(ws, 1e-12 * ws.max())])
    sc[:k] = np.maximum(sc[:k], sc[k:r] * wr)
    Ts = np.diag(sc)
    Ti = np.diag(1 / sc)
    A_ = Ti @ Aa @ Ts
    C_ = Ca @ Ts
    ys = np.abs(C_).max()
    C_ = C_ / ys
    nz = noise / ys
    dr = 0.01 * (h / 0.1) if drift is None else drift  # in units of the scaled w (force of one actuator-scale)
    Bd = np.zeros((na, k))
    Bd[r:, :] = np.eye(k) * dr
    if rho is None:
        rho = float(np.exp(-observer_rate * h))
    Pv = cp.Variable((na, na), symmetric=True)
    Y = cp.Variable((na, p))
    g = cp.Variable(nonneg=True)
    PA = Pv @ A_ - Y @ C_
    Cz = np.hstack([np.eye(r), np.zeros((r, k))])
    Z = lambda a, b: np.zeros((a, b))  # noqa: E731
    brl = cp.bmat([
        [Pv, PA, Pv @ Bd, -Y * nz, Z(na, r)],
        [PA.T, Pv, Z(na, k), Z(na, p), Cz.T],
        [(Pv @ Bd).T, Z(k, na), g * np.eye(k), Z(k, p), Z(k, r)],
        [(-Y * nz).T, Z(p, na), Z(p, k), g * np.eye(p), Z(p, r)],
        [Z(r, na), Cz, Z(r, k), Z(r, p), g * np.eye(r)],
    ])
    pole = cp.bmat([[rho * Pv, PA], [PA.T, rho * Pv]])
    eps = 1e-7
    cons = [Pv >> np.eye(na), 0.5 * (brl + brl.T) >> eps * np.eye(brl.shape[0]),
            0.5 * (pole + pole.T) >> eps * np.eye(2 * na)]
    prob = cp.Problem(cp.Minimize(g), cons)
    t0 = time.perf_counter()
    solver = _solve(prob, f"observer LMI (pole radius {rho:.3g})")
    F_ = np.linalg.solve(Pv.value, Y.value)
    F = Ts @ F_ / ys
    eig = np.abs(np.linalg.eigvals(Aa - F @ Ca))
    if eig.max() >= 1:
        raise InfeasibleLMI(f"observer LMI returned an unstable error system (max |eig| = {eig.max():.6f})")
    return F, {"gamma": float(g.value), "rho": rho, "max_abs_eig": float(eig.max()),
               "seconds": time.perf_counter() - t0, "solver": solver}


# --------------------------------------------------------------------------------------------- controller
@dataclasses.dataclass(eq=False)
class Controller:
    """Discrete observer-based controller (eqs. 17-18) at period h; pressures z = clip(z0 + u, 0, z_max).

    State: xi_hat = (x_r_hat, w_hat). Per sample (marker positions y, (markers, 3), in m):
    u = u_ref - L (x_hat - x_ref) - B_v^+ (w_hat - w_ref); z = clip(z0 + u); xi_hat+ = A_a xi_hat + B_a (z - z0)
    + F (y - y0 - C_a xi_hat). ``reference(t) -> (u_ref, xi_ref)`` with xi_ref = (x_ref, w_ref), usually
    :meth:`steady_state` of the target (default: hold the linearization point)."""

    L: np.ndarray
    F: np.ndarray
    Aa: np.ndarray
    Ba: np.ndarray
    Ca: np.ndarray
    y0: np.ndarray
    z0: np.ndarray
    z_max: np.ndarray
    h: float
    Bv_pinv: np.ndarray
    rom: object = None
    info: dict = dataclasses.field(default_factory=dict)
    disturbance_compensation: bool = False
    P_d: np.ndarray | None = None  # reduced part of the certificate's Lyapunov matrix (physical units)

    def __post_init__(self):
        self.reset()

    @property
    def r(self) -> int:
        return self.L.shape[1]

    def __getstate__(self):  # picklable (stage cache): drop the run-time reference callable and logs
        d = self.__dict__.copy()
        d.update(reference=None, _z=None, _next=0.0, log_t=[], log_z=[], log_xi=[])
        return d

    def reset(self, xi0=None, reference=None):
        self.xi = np.zeros(self.Aa.shape[0]) if xi0 is None else np.array(xi0, dtype=np.float64)
        self.reference = reference
        self._next = 0.0
        self._z = None
        self.log_t, self.log_z, self.log_xi = [], [], []

    def control(self, t, y):
        """One sample: returns the pressures z (Pa) and updates the observer."""
        r = self.r
        if self.reference is not None:
            u_ref, xi_ref = self.reference(t)
        else:
            u_ref, xi_ref = np.zeros(len(self.z0)), np.zeros(self.Aa.shape[0])
        u = u_ref - self.L @ (self.xi[:r] - xi_ref[:r])
        if self.disturbance_compensation:
            u = u - self.Bv_pinv @ (self.xi[r:] - xi_ref[r:])
        z = np.clip(self.z0 + u, 0.0, self.z_max)
        ua = z - self.z0
        yt = np.asarray(y, dtype=np.float64).reshape(-1) - self.y0
        self.xi = self.Aa @ self.xi + self.Ba @ ua + self.F @ (yt - self.Ca @ self.xi)
        self.log_t.append(float(t))
        self.log_z.append(z)
        self.log_xi.append(self.xi.copy())
        return z

    def feedback(self):
        """Callable for ``Simulator.run(feedback=...)``: samples every h, holds z in between."""

        def fb(t, y):
            if self._z is None or t >= self._next - 1e-9 * self.h:
                self._z = self.control(t, y)
                self._next = t + self.h
            return self._z

        return fb

    def steady_state(self, u, y):
        """Observer fixed point xi* for constant input u (= z - z0, Pa) and measured marker positions y (m):
        (I - A_a + F C_a) xi* = B_a u + F (y - y0). Used as reference: a plant equilibrium (u, y) is then an
        exact equilibrium of plant + observer + controller (u = u_ref at xi = xi*)."""
        na = self.Aa.shape[0]
        yt = np.asarray(y, dtype=np.float64).reshape(-1) - self.y0
        return np.linalg.solve(np.eye(na) - self.Aa + self.F @ self.Ca, self.Ba @ np.asarray(u) + self.F @ yt)

    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = dict(L=self.L, F=self.F, Aa=self.Aa, Ba=self.Ba, Ca=self.Ca, y0=self.y0, z0=self.z0,
                      z_max=self.z_max, h=self.h, Bv_pinv=self.Bv_pinv,
                      disturbance_compensation=self.disturbance_compensation)
        if self.P_d is not None:
            arrays["P_d"] = self.P_d
        for k, v in self.info.items():
            if isinstance(v, (int, float, np.floating, np.integer, bool)):
                arrays[f"info_{k}"] = v
        if self.rom is not None:
            for k, v in self.rom._arrays().items():
                arrays[f"rom_{k}"] = v
        np.savez(path, **arrays)
        return path


def load_controller(path) -> Controller:
    """Read a controller written by :meth:`Controller.save` (``softjax synthesize``)."""
    from .rom import load_rom

    path = Path(path)
    if not path.exists():
        raise ControlError(f"{path}: controller file not found")
    with np.load(path, allow_pickle=False) as f:
        raw = {k: f[k] for k in f.files}
    missing = [k for k in ("L", "F", "Aa", "Ba", "Ca", "y0", "z0", "z_max", "h") if k not in raw]
    if missing:
        raise ControlError(f"{path}: not a softjax controller file (missing {', '.join(missing)})")
    rom = None
    if "rom_A" in raw:
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "rom.npz"
            np.savez(p, **{k[4:]: v for k, v in raw.items() if k.startswith("rom_")})
            rom = load_rom(p)
    info = {k[5:]: v.item() for k, v in raw.items() if k.startswith("info_")}
    return Controller(L=raw["L"], F=raw["F"], Aa=raw["Aa"], Ba=raw["Ba"], Ca=raw["Ca"], y0=raw["y0"],
                      z0=raw["z0"], z_max=raw["z_max"], h=float(raw["h"]), Bv_pinv=raw["Bv_pinv"], rom=rom,
                      info=info, disturbance_compensation=bool(raw.get("disturbance_compensation", False)),
                      P_d=raw.get("P_d"))


def synthesize(lin, rom, *, dt: float = 0.01, e: float | None = None, rate_fraction: float = 0.5,
               z_max=None, position_scale: float | None = None, input_weight: float = 100.0, noise: float = 1e-4,
               rho: float | None = None, solver: str = "auto", verbose: bool = True) -> Controller:
    """Certified reduced feedback L, observer F and the discrete controller (module docstring).

    ``rate_fraction``: certified decay rate as a fraction of the open-loop bound g_ol (0 < f < 1).
    ``z_max``: pressure limits (Pa) for saturation and the LQR input scale (default: 40 kPa).
    ``position_scale`` (m): the LQR's marker-error scale (Bryson), default a quarter of the largest static tip
    motion one cavity gives at its z_max on this linearization (6.7 mm on arm_coarse), so the weights follow
    the robot's workspace rather than a fixed length."""
    t_all = time.perf_counter()
    if rom.projection != "galerkin":
        raise ControlError("the certificate uses x_r = blkdiag(M T, M T)^T x: reduce with projection='galerkin'")
    m = lin.H.shape[0]
    if rom.B.shape[1] != m or rom.basis.shape[0] != lin.n:
        raise ControlError(f"ROM ({rom.basis.shape[0]} DOFs, {rom.B.shape[1]} inputs) does not belong to this "
                           f"linearization ({lin.n} DOFs, {m} inputs)")
    if not 0 < rate_fraction < 1:
        raise ControlError(f"rate_fraction must be in (0, 1), got {rate_fraction}")
    z_max = np.full(m, 40e3) if z_max is None else np.broadcast_to(np.asarray(z_max, dtype=np.float64), (m,))
    info = {}
    if position_scale is None:
        from .experiments import _static_gain, _tip_index

        i = _tip_index(list(lin.marker_names))
        G = _static_gain(lin)[3 * i:3 * i + 3] * z_max[None, :]
        position_scale = 0.25 * float(np.linalg.norm(G, axis=0).max())
    if not position_scale > 0:
        raise ControlError(f"position_scale must be > 0 m, got {position_scale}")
    info["position_scale_m"] = float(position_scale)
    t0 = time.perf_counter()
    if e is None:
        from .modes import lowest_modes

        f, _ = lowest_modes(lin.K, lin.M, k=min(8, lin.n - 1), solver=solver)
        e, g_pred = choose_energy_coupling(lin, 2 * np.pi * f)
        info["rate_predicted"] = g_pred
    g_ol = open_loop_rate(lin, e, solver=solver)
    if not g_ol > 0:
        raise ControlError(f"open-loop energy rate {g_ol:g} <= 0 for e = {e:g}: the energy function does not certify "
                           "the open loop (damping too small or unstable linearization)")
    rate = rate_fraction * g_ol
    info.update(e=e, open_loop_rate=g_ol, certified_rate=rate, seconds_open_loop_rate=time.perf_counter() - t0)
    if verbose:
        print(f"  energy coupling e = {e:.4g}, open-loop certified rate {g_ol:.4f} 1/s, certifying {rate:.4f} 1/s")
    cert = extended_certificate(lin, rom, e, rate, solver=solver)
    info["seconds_certificate_data"] = cert.seconds
    t0 = time.perf_counter()
    w = float(input_weight)
    for attempt in range(8):
        L = lqr_gain(rom, position_scale=position_scale, input_scale=z_max, input_weight=w)
        ok, margin, Pd = certify_gain(cert, rom, L)
        if ok:
            break
        if verbose:
            print(f"  LQR gain with input weight {w:g} not certified (margin {margin:.2e}); weight x10")
        w *= 10.0
    else:
        raise InfeasibleLMI(f"no certifiable LQR gain up to input weight {w:g}: the reduction couples too strongly to "
                            "the neglected states for this basis (try a larger r or a smaller rate_fraction)")
    info.update(seconds_gain=time.perf_counter() - t0, input_weight=w, certificate_margin=margin,
                lyapunov_reduced_norm=float(np.linalg.norm(Pd)))
    rom_cl = np.linalg.eigvals(rom.A - rom.B @ L)
    info["rom_closed_loop_rate"] = float(-rom_cl.real.max())
    info["rom_open_loop_rate"] = float(-np.linalg.eigvals(rom.A).real.max())
    if verbose:
        print(f"  LQR gain (input weight {w:g}) certified for the full order at {rate:.4f} 1/s (LMI margin "
              f"{margin:.2e}); ROM decay {info['rom_open_loop_rate']:.3f} -> {info['rom_closed_loop_rate']:.3f} 1/s")
    F, oinfo = design_observer(rom, dt, rho=rho, noise=noise, u_scale=float(np.max(z_max)))
    info.update(observer_gamma=oinfo["gamma"], observer_rho=oinfo["rho"], observer_max_abs_eig=oinfo["max_abs_eig"],
                seconds_observer=oinfo["seconds"])
    Aa, Ba, Ca, _ = _augmented(rom, dt)
    Bv = rom.B[: rom.k]
    info["seconds_total"] = time.perf_counter() - t_all
    return Controller(L=L, F=F, Aa=Aa, Ba=Ba, Ca=Ca, y0=np.asarray(rom.y0), z0=np.asarray(rom.z0), z_max=z_max,
                      h=float(dt), Bv_pinv=np.linalg.pinv(Bv), rom=rom, info=info, P_d=Pd)


# --------------------------------------------------------------------------------------------- verification
def _a_inverse(lin, solver="auto"):
    """A^-1 (x) for A of eq. 9: A [v; d] = [f1; f2] <=> v = f2, d = -K^-1 (M f1 + D f2)."""
    n = lin.n
    Kf = SparseSolver(solver).factorize(lin.K.tocsc())
    M, D = lin.M.tocsr(), lin.D.tocsr()

    def ainv(f):
        f = np.asarray(f)
        f1, f2 = f[:n], f[n:]
        return np.concatenate([f2, -Kf.solve(M @ f1 + D @ f2)])

    return ainv


def _plant_static(lin, solver="auto"):
    """(A^-1 as a function, B dense (2n x m), A^-1 B) for A, B of eq. 9: one K and one M factorization."""
    n = lin.n
    Ht = lin.H.T.toarray() if sp.issparse(lin.H) else np.asarray(lin.H).T
    ainv = _a_inverse(lin, solver)
    Mf = SparseSolver(solver).factorize(lin.M.tocsc())
    B = np.vstack([Mf.solve(Ht), np.zeros((n, Ht.shape[1]))])
    AiB = np.column_stack([ainv(B[:, j]) for j in range(B.shape[1])])
    return ainv, B, AiB


def closed_loop_rightmost(lin, rom, L, *, k: int = 20, solver: str = "auto") -> np.ndarray:
    """Eigenvalues of the full-order state-feedback loop A - B L Phi^T closest to 0 (= the rightmost for
    Rayleigh-damped structures): shift-invert Arnoldi with the Woodbury identity (only K is factorized).
    Dense for 2n <= 1200."""
    n = lin.n
    Phi_W = rom.test_basis
    kk = Phi_W.shape[1]
    if 2 * n <= 1200:
        A, B, _ = lin.dense_state_space()
        Phi = np.zeros((2 * n, 2 * kk))
        Phi[:n, :kk] = Phi_W
        Phi[n:, kk:] = Phi_W
        return np.linalg.eigvals(A - B @ L @ Phi.T)
    ainv, B, AiB = _plant_static(lin, solver)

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
    fp = SparseSolver(solver).factorize(P.tocsc(), positive_definite=True)
    m, r = G.shape[1], Phi.shape[1]
    sp_ = s[m:m + r]
    Gp = Phi.T @ fp.solve(Phi)
    Gp = 0.5 * (Gp + Gp.T) / np.outer(sp_, sp_)
    Pr = np.linalg.inv(Gp)
    return ExtendedCertificate(Vp, wp, s, 0.5 * (Pr + Pr.T), m, r, float(rate), float(e), time.perf_counter() - t0)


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
        _solve(prob, "gain certificate LMI")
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
