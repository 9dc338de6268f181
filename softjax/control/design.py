"""Design of the certified reduced-order controller (paper §III, eqs. 17-20): :func:`synthesize` picks the
energy coupling e and certifies a decay rate g_c < g_ol (default 0.5 g_ol, eqs. 19-20,
:mod:`softjax.control.certificate`) as a *constraint*, then optimises the reduced loop's performance inside it:
L is the ROM's LQR gain (:func:`lqr_gain`; weights on marker positions, marker velocities and pressures), the
input weight raised until the extended certificate accepts L. The observer (eq. 17, :func:`design_observer`)
runs in discrete time at the control period h on the ROM (zero-order hold) augmented with an unknown generalized
force w in the reduced equations (the reduction error and nonlinearity, eq. 17's omega, modelled as slowly
varying): xi = (x_r, w), xi+ = A_a xi + B_a u + F (y - y0 - C_a xi), with F from an ISS-type LMI — a discrete
bounded-real-lemma bound gamma on the gain from (drift of w, measurement noise) to the estimation error, all
observer poles inside radius rho. The estimated w is cancelled in the control (offset-free pose holding,
eq. 18): u = u_ref - L (x_hat - x_ref) - B_v^+ (w_hat - w_ref), where (x_ref, w_ref) is the observer's fixed
point at the target equilibrium (so the target is an exact equilibrium of the closed loop); the result is a
:class:`~softjax.control.controller.Controller`.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg as sla

from ..modes import lowest_modes
from ..robot import tip_marker
from .certificate import certify_gain, choose_energy_coupling, extended_certificate, open_loop_rate
from .controller import Controller
from .errors import ControlError, InfeasibleLMI
from .lmi import solve_lmi

__all__ = ["lqr_gain", "design_observer", "synthesize"]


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
    solver = solve_lmi(prob, f"observer LMI (pole radius {rho:.3g})")
    F_ = np.linalg.solve(Pv.value, Y.value)
    F = Ts @ F_ / ys
    eig = np.abs(np.linalg.eigvals(Aa - F @ Ca))
    if eig.max() >= 1:
        raise InfeasibleLMI(f"observer LMI returned an unstable error system (max |eig| = {eig.max():.6f})")
    return F, {"gamma": float(g.value), "rho": rho, "max_abs_eig": float(eig.max()),
               "seconds": time.perf_counter() - t0, "solver": solver}


# --------------------------------------------------------------------------------------------- synthesis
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
        i = list(lin.marker_names).index(tip_marker(lin.marker_names))
        G = lin.static_gain()[3 * i:3 * i + 3] * z_max[None, :]
        position_scale = 0.25 * float(np.linalg.norm(G, axis=0).max())
    if not position_scale > 0:
        raise ControlError(f"position_scale must be > 0 m, got {position_scale}")
    info["position_scale_m"] = float(position_scale)
    t0 = time.perf_counter()
    if e is None:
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
