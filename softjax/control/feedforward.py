"""Dynamic feedforward: the pressure schedule from a reduced model's inverse dynamics (issue 17; the paper's §III-B
uses inverse statics only).

The model is the controller's ROM (eq. 12) with the static correction of modal truncation (mode-acceleration
method): y = y0 + C x_r + D u with D = G - C (-A^-1 B), G the full-order static gain C_d K^-1 H^T, so the model's
static response is the full-order one and its dynamics the ROM's. Inputs are piecewise linear between the samples
of a uniform grid (the pressure schedules' ``"linear"`` interpolation), discretized exactly (first-order hold,
:meth:`ReducedModel.discretize(h, "foh") <softjax.rom.ReducedModel.discretize>`); the trajectory starts at rest in the
equilibrium of its first input. :func:`inverse_dynamics` solves, over the whole horizon (non-causal), the QP

    min  sum_k |(y_k[rows] - target_k) / s|^2 + reg sum_k |z_k / z_max|^2 + smooth sum_k |(z_{k+1} - z_k) / z_max|^2
    s.t. 0 <= z_k <= z_max

(cvxpy + Clarabel) with s the largest tip displacement one cavity gives at max_pressure: for a slow reference
the bounded inverse statics of :func:`softjax.experiments.inverse_statics` at every sample (same reg, same scaling;
tested), so the dynamic schedule differs from the quasi-static one only by what the dynamics need. With
``exact=True`` the tracking is an equality constraint instead (then an exact active-set polish of the
equality-constrained least squares, so a reachable reference is tracked on the model to round-off); if the reference
is not reachable within the bounds it falls back to the penalty and ``info["mode"]`` says so.

:func:`iterated_feedforward` goes one step further: iterative learning on the *full-order* model (eq. 1) — the
reduced feedforward of targets shifted by the full-order model's own tracking error, repeated — so that the schedule
tracks on the nonlinear model, not only on its ROMs (the ROMs' creep and linearization errors removed).
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import SoftjaxError
from .errors import ControlError

__all__ = ["inverse_dynamics", "feedforward_model", "iterated_feedforward"]


def feedforward_model(rom, h: float, static_gain=None):
    """(Ad, B0, B1, C, D, S) of the feedforward model: the FOH discretization of ``rom`` at step h, its output map
    C, the static correction D = G - C S (zero without ``static_gain`` G, (p, m) m/Pa) and S = -A^-1 B (the
    reduced equilibrium state per input)."""
    d = rom.discretize(h, "foh")
    S = -np.linalg.solve(rom.A, rom.B)
    C = np.asarray(rom.C, dtype=np.float64)
    D = np.zeros((C.shape[0], rom.B.shape[1])) if static_gain is None else np.asarray(static_gain) - C @ S
    return d.Ad, d.B0, d.B1, C, D, S


def _lifted(Ad, B0, B1, C, D, S, T):
    """Psi (T, p, T, m): y_k - y0 = sum_j Psi[k, :, j, :] u_j for the FOH recursion from x_0 = S u_0."""
    p, m = C.shape[0], B0.shape[1]
    P = np.empty((T, p, Ad.shape[0]))
    P[0] = C
    for n in range(1, T):
        P[n] = P[n - 1] @ Ad
    Q0, Q1 = P @ B0, P @ B1  # (T, p, m): C Ad^n B0, C Ad^n B1
    Tn = Q1.copy()
    Tn[1:] += Q0[:-1]
    Tn[0] += D
    Psi = np.zeros((T, p, T, m))
    for n in range(T - 1):  # columns j >= 1: Toeplitz in k - j
        j = np.arange(1, T - n)
        Psi[j + n, :, j, :] = Tn[n]
    Psi[:, :, 0, :] = P @ S  # column j = 0: the initial equilibrium x_0 = S u_0 ...
    Psi[1:, :, 0, :] += Q0[:-1]  # ... and its B0 term
    Psi[0, :, 0, :] += D
    return Psi


def inverse_dynamics(rom, times, targets, *, z_max, rows, static_gain=None, reg: float = 1e-4,
                     smooth: float = 0.0, exact: bool = False, scale: float | None = None, verbose: bool = False):
    """Pressures Z (T, m) Pa on the uniform grid ``times`` (s) whose feedforward model (module docstring) puts the
    outputs ``rows`` (indices into the flattened marker vector, e.g. the tip's x and y) at ``targets`` (T, len(rows))
    m, model frame. ``scale`` (m): the tracking error's scale s (default: the largest |G[rows] z_max| entry).
    Returns (Z, info) with info: mode ("exact" or "least-squares"), max_error_m (the model's own tracking error),
    Y (T, p) the model's predicted marker positions, X (T, r) its reduced states, seconds."""
    import cvxpy as cp
    import scipy.sparse as sp

    t0 = time.perf_counter()
    if not (reg >= 0 and smooth >= 0 and reg + smooth > 0):
        raise ControlError(f"inverse dynamics: reg ({reg}) and smooth ({smooth}) must be >= 0, not both 0")
    times = np.asarray(times, dtype=np.float64)
    targets = np.atleast_2d(np.asarray(targets, dtype=np.float64))
    rows = np.asarray(rows, dtype=int).reshape(-1)
    T, m = len(times), rom.B.shape[1]
    if T < 2:
        raise ControlError("inverse dynamics: need at least two time samples")
    h = float(times[1] - times[0])
    if not h > 0 or np.max(np.abs(np.diff(times) - h)) > 1e-9 * max(1.0, abs(times[-1])):
        raise ControlError("inverse dynamics: the time grid must be uniform and increasing")
    if targets.shape != (T, len(rows)):
        raise ControlError(f"inverse dynamics: targets have shape {targets.shape}, expected {(T, len(rows))}")
    if not np.all(np.isfinite(targets)):
        raise ControlError("inverse dynamics: non-finite targets")
    zm = np.broadcast_to(np.asarray(z_max, dtype=np.float64), (m,))
    if not np.all(zm > 0):
        raise ControlError("inverse dynamics: max_pressure must be > 0 for every cavity")
    Ad, B0, B1, C, D, S = feedforward_model(rom, h, static_gain)
    z0, y0 = np.asarray(rom.z0, dtype=np.float64), np.asarray(rom.y0, dtype=np.float64).reshape(-1)
    Psi = _lifted(Ad, B0, B1, C[rows], D[rows], S, T)
    pr = len(rows)
    # scaled unknowns v = z / z_max in [0, 1]; tracking in mm: A v = b
    A = (Psi * zm[None, None, None, :]).reshape(T * pr, T * m) * 1e3
    b = 1e3 * (targets - y0[rows][None, :] + np.einsum("kpjm,m->kp", Psi, z0)).reshape(-1)
    n = T * m
    Dlt = sp.kron(sp.diags([-np.ones(T - 1), np.ones(T - 1)], [0, 1], shape=(T - 1, T)), sp.eye(m)).tocsr()
    H = 2 * (reg * sp.eye(n) + smooth * (Dlt.T @ Dlt))  # objective 1/2 v^T H v
    v = cp.Variable(n)
    reg_obj = reg * cp.sum_squares(v) + smooth * cp.sum_squares(Dlt @ v)
    if scale is None:
        scale = float(np.max(np.abs((C[rows] @ S + D[rows]) * zm[None, :])))
    if not scale > 0:
        raise ControlError("inverse dynamics: the tracked outputs do not respond to the pressures")
    mode, prob = "exact", None
    if exact:
        prob = cp.Problem(cp.Minimize(reg_obj), [A @ v == b, v >= 0, v <= 1])
        try:
            prob.solve(solver=cp.CLARABEL, verbose=verbose)
        except cp.error.SolverError:
            prob = None
    if prob is None or prob.status not in ("optimal", "optimal_inaccurate"):
        mode = "least-squares"
        w = 1.0 / (1e3 * scale)  # A, b are in mm
        prob = cp.Problem(cp.Minimize(cp.sum_squares(w * (A @ v - b)) + reg_obj), [v >= 0, v <= 1])
        prob.solve(solver=cp.CLARABEL, verbose=verbose)
        if prob.status not in ("optimal", "optimal_inaccurate"):
            raise ControlError(f"inverse dynamics: the QP solver failed ({prob.status})")
        x = np.clip(np.asarray(v.value, dtype=np.float64), 0.0, 1.0)  # interior point: objective to ~1e-9
    else:
        x = _polish(np.clip(np.asarray(v.value, dtype=np.float64), 0.0, 1.0), A, b, H)
    Z = x.reshape(T, m) * zm[None, :]
    U = Z - z0[None, :]
    X = np.empty((T, Ad.shape[0]))
    X[0] = S @ U[0]
    for k in range(T - 1):
        X[k + 1] = Ad @ X[k] + B0 @ U[k] + B1 @ U[k + 1]
    Y = y0[None, :] + X @ C.T + U @ D.T
    err = float(np.max(np.abs(Y[:, rows] - targets)))
    info = {"mode": mode, "max_error_m": err, "Y": Y, "X": X, "seconds": time.perf_counter() - t0,
            "saturated_fraction": float(np.mean((x <= 1e-9) | (x >= 1 - 1e-9)))}
    return Z, info


def _polish(x, A, b, H, tol: float = 1e-7):
    """Exact solution of the equality-constrained QP on the interior-point solution's active set: bounds within
    ``tol`` of 0 or 1 held there, the rest from the KKT system. Kept only if it stays within the bounds."""
    import scipy.linalg as sla
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    lo, hi = x <= tol, x >= 1 - tol
    fixed = lo | hi
    xf = np.where(hi, 1.0, 0.0)
    free = ~fixed
    if not free.any():
        return x
    Af = A[:, free]
    rhs_eq = b - A[:, fixed] @ xf[fixed]
    Hc = sp.csr_matrix(H)
    Hff = Hc[free][:, free]
    g = Hc[free][:, fixed] @ xf[fixed]
    # independent rows of the equality (rank-deficient when outputs repeat)
    _, r_, piv = sla.qr(Af.T, mode="economic", pivoting=True)
    rank = int(np.sum(np.abs(np.diag(r_)) > 1e-12 * max(1.0, abs(r_[0, 0]))))
    keep = np.sort(piv[:rank])
    Ak, bk = Af[keep], rhs_eq[keep]
    K = sp.bmat([[Hff, sp.csr_matrix(Ak.T)], [sp.csr_matrix(Ak), None]]).tocsc()
    sol = spla.spsolve(K, np.concatenate([-g, bk]))
    xn = x.copy()
    xn[free] = sol[:free.sum()]
    xn[fixed] = xf[fixed]
    if np.all(xn >= -1e-12) and np.all(xn <= 1 + 1e-12):
        return np.clip(xn, 0.0, 1.0)
    return x


def iterated_feedforward(feedforward, simulate, targets, *, tip_row: int, axes=(0, 1), times=None,
                         after: float = 0.0, iterations: int = 8, tol: float = 2e-4, gain: float = 1.0,
                         lowpass_hz: float | None = None):
    """Iterative learning control on the model: P_0 = targets, z_k = feedforward(P_k), y_k = simulate(z_k),
    P_{k+1} = P_k + gain (targets - y_k,tip) on ``axes`` — the reduced (or any approximate) inverse ``feedforward``
    corrected by the full-order model's own tracking error, so that the schedule tracks on that model.

    ``feedforward(P) -> (Z (T, m) Pa, Y, info)`` (e.g. :meth:`Controller.dynamic_feedforward` on fixed times);
    ``simulate(Z) -> Y (T, p) m``, the model's markers on the same samples (``tip_row``: the tip marker's index).
    The error is max_t |targets - y_tip|(axes) over samples at ``times >= after`` (all if ``times`` is None). Stops
    at ``iterations`` feedforward + simulation pairs, at an error <= ``tol`` (m), when the error grows past twice
    the best, or after two rounds without a better iterate (the approximate inverse too far off for learning:
    e.g. a linearization at rest used far from rest). ``lowpass_hz``: the learning's Q-filter — each round's
    error correction passes a zero-phase 2nd-order Butterworth low-pass (scipy ``filtfilt``; needs uniform
    ``times``), so that the rounds do not learn corrections near the grid's Nyquist frequency, which the linear
    interpolation between samples turns into kinks that ring the arm's higher modes between the samples. A round
    whose simulation fails (:class:`~softjax.errors.SoftjaxError`: e.g. a learnt schedule drives the model past a
    limit point) ends the learning with the best iterate so far (``info["failed"]`` says why); a failing first
    round raises.

    Returns the best iterate's (Z, Y (its simulated markers), info) with info["max_error_m"] (the best),
    info["history_m"] (every iterate's), info["iterations"] (pairs run), info["best"] (its index) and the seconds of
    the feedforward solves and the simulations."""
    targets = np.atleast_2d(np.asarray(targets, dtype=np.float64))
    if not np.all(np.isfinite(targets)):
        raise ControlError("iterated feedforward: non-finite targets")
    if iterations < 1 or not gain > 0:
        raise ControlError(f"iterated feedforward: iterations must be >= 1 and gain > 0, got {iterations}, {gain}")
    ax = list(axes)
    mask = np.ones(len(targets), bool) if times is None else np.asarray(times, dtype=np.float64) >= after - 1e-12
    if not mask.any():
        raise ControlError(f"iterated feedforward: no sample at or after t = {after} s")
    smooth = None
    if lowpass_hz is not None:
        from scipy.signal import butter, filtfilt

        if times is None:
            raise ControlError("iterated feedforward: lowpass_hz needs the sample times")
        dts = np.diff(np.asarray(times, dtype=np.float64))
        if len(dts) < 12 or np.ptp(dts) > 1e-9 * dts.mean():
            raise ControlError("iterated feedforward: lowpass_hz needs >= 13 uniform samples")
        wn = 2.0 * float(lowpass_hz) * dts.mean()
        if not 0 < wn < 1:
            raise ControlError(f"iterated feedforward: lowpass_hz {lowpass_hz} must lie in (0, Nyquist)")
        b, a = butter(2, wn)
        smooth = lambda e: filtfilt(b, a, e, axis=0)  # noqa: E731
    P = targets.copy()
    best, hist, t_ff, t_sim, failed = None, [], 0.0, 0.0, None
    for k in range(iterations):
        t0 = time.perf_counter()
        Z, _, _ = feedforward(P)
        t1 = time.perf_counter()
        try:
            Y = np.asarray(simulate(Z), dtype=np.float64)
        except SoftjaxError as exc:
            if best is None:
                raise
            failed = f"round {k}: {exc}"
            break
        t2 = time.perf_counter()
        t_ff, t_sim = t_ff + t1 - t0, t_sim + t2 - t1
        if Y.shape[0] != len(targets) or not np.all(np.isfinite(Y)):
            raise ControlError("iterated feedforward: the simulation returned the wrong shape or non-finite markers")
        e = targets - Y[:, 3 * tip_row:3 * tip_row + 3]
        err = float(np.max(np.linalg.norm(e[mask][:, ax], axis=1)))
        hist.append(err)
        if best is None or err < best[0]:
            best = (err, k, Z, Y)
        if err <= tol or err > 2.0 * best[0] or k - best[1] >= 2:
            break  # converged, diverging, or two rounds without a better iterate
        P[:, ax] = P[:, ax] + gain * (e[:, ax] if smooth is None else smooth(e[:, ax]))
    err, k, Z, Y = best
    info = {"max_error_m": err, "history_m": hist, "iterations": len(hist), "best": k,
            "feedforward_seconds": t_ff, "simulation_seconds": t_sim, "seconds": t_ff + t_sim}
    if failed:
        info["failed"] = failed
    return Z, Y, info
