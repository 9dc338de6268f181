"""Fit Rayleigh alpha, beta and Young's modulus to marker recordings by gradient descent through the simulator.

Loss: mean over all visible (frame, marker) pairs of |R y_meas + t - y_sim(t_frame + offset)|^2, in mm^2, summed
over recordings jointly. y_sim by default from :class:`softjax.ReducedRollout`: the linearized model about q0(E)
under gravity (E acts through q0, K and H) projected on the lowest modes + static actuation shapes, discretized
exactly (ZOH), Hermite-interpolated at the frame times with the marker velocities; the basis is rebuilt at the
estimate between rounds. ``simulator="linear"`` / ``"nonlinear"``: the full-order rollouts (linear interpolation).
Gaps (NaN) are masked out, never interpolated.

Variable projection: for every simulation the rigid transform (R, t) of each recording is the closed-form Kabsch
optimum, held constant under differentiation (envelope theorem), so the optimizer sees only the physical
parameters (log space, bounds) and optionally the time offsets. Optimizer: optax L-BFGS directions
(``scale_by_lbfgs``) in coordinates whitened by the Gauss-Newton matrix at the start, weak-Wolfe line search in
Python on one compiled value_and_grad (default), or optax Adam.

Uncertainty: Gauss-Newton / Fisher approximation at the optimum, Cov = s^2 (J^T J)^-1 with s^2 = SSR / (N - P)
and J the residual Jacobian over *all* fitted quantities (physical columns by central differences of the
simulation, geometric columns by central differences of the residuals), so the transform's uncertainty is
accounted for. Standard errors are delta-method (p * sd(log p)); the correlation matrix is reported and pairs with
|rho| > 0.95 are flagged as not separately identifiable.
"""

from __future__ import annotations

import dataclasses
import hashlib
import pickle
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from softjax.errors import SoftjaxError
from softjax.rollout import LinearRollout, NonlinearRollout, ReducedRollout, RolloutParams
from softjax.schedule import PressureSchedule

from .recordings import MarkerRecording
from .registration import estimate_frame_and_offset, kabsch, rotation_matrix, rotation_vector

__all__ = ["Recording", "FitResult", "fit_parameters", "PARAMETERS"]

PARAMETERS = ("alpha", "beta", "young_modulus")
_FIELD = {"alpha": "alpha", "beta": "beta", "young_modulus": "young_modulus"}


@dataclasses.dataclass
class Recording:
    """One experiment: markers (mocap clock and frame) and the pressure log (its own clock)."""

    markers: MarkerRecording
    pressures: PressureSchedule
    name: str = "recording"


@dataclasses.dataclass
class FitResult:
    values: dict
    std: dict
    correlation: np.ndarray
    names: list
    rmse_m: float
    max_error_m: float
    iterations: int
    converged: bool
    transforms: list  # per recording: dict(R, t, rotation_deg, translation_m, method)
    time_offsets: list
    offset_method: str
    damping_ratio_mode1: float | None
    frequency_mode1_hz: float | None
    not_identifiable: list
    history: list
    seconds: float
    initial: dict
    simulator: str = "reduced"
    rounds: list = dataclasses.field(default_factory=list)  # per basis round: iterations so far, parameters
    reduction_check_m: float | None = None  # reduced model: max marker change with twice the modes
    timings: dict = dataclasses.field(default_factory=dict)  # seconds per phase
    at_bounds: list = dataclasses.field(default_factory=list)  # parameters that ended on a bound (not converged)
    presearch: list = dataclasses.field(default_factory=list)  # (E, rms of the frame/offset fit) of the E grid
    simulated: list = dataclasses.field(default_factory=list, repr=False)  # per recording (F, k, 3) model frame
    measured: list = dataclasses.field(default_factory=list, repr=False)  # registered measurements (F, k, 3)
    times: list = dataclasses.field(default_factory=list, repr=False)

    def to_json(self) -> dict:
        """The contract's identify JSON (section 4) plus details."""
        out = {k: float(v) for k, v in self.values.items()}
        out.update({"std": {k: float(v) for k, v in self.std.items()}, "rmse_m": self.rmse_m,
                    "max_error_m": self.max_error_m, "iterations": self.iterations, "converged": self.converged})
        out["correlation"] = {f"{a},{b}": float(self.correlation[i, j]) for i, a in enumerate(self.names)
                              for j, b in enumerate(self.names) if j > i}
        out["not_identifiable"] = self.not_identifiable
        out["time_offsets_s"] = [float(x) for x in self.time_offsets]
        out["time_offset_method"] = self.offset_method
        out["frame"] = [{"rotation_deg": list(map(float, T["rotation_deg"])),
                         "translation_m": list(map(float, T["translation_m"])), "method": T["method"]}
                        for T in self.transforms]
        out["damping_ratio_mode1"] = self.damping_ratio_mode1
        out["frequency_mode1_hz"] = self.frequency_mode1_hz
        out["initial"] = {k: float(v) for k, v in self.initial.items()}
        out["young_modulus_presearch"] = [[float(e), float(r)] for e, r in self.presearch]
        out["seconds"] = self.seconds
        out["simulator"] = self.simulator
        out["basis_rounds"] = self.rounds
        out["reduction_check_m"] = self.reduction_check_m
        out["timings_s"] = self.timings
        out["at_bounds"] = self.at_bounds
        return out


def _at_times(Y, Yd, times, dt, T):
    """Simulated markers at ``times`` (pressure clock) from the step grid: cubic Hermite with the marker velocities
    ``Yd`` when given (error O(dt^4)), else linear interpolation."""
    s = jnp.asarray(times) / dt
    k0 = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, T - 1)
    w = (s - k0.astype(s.dtype))[:, None, None]
    if Yd is None:
        return (1 - w) * Y[k0] + w * Y[k0 + 1]
    w2, w3 = w * w, w * w * w
    return ((2 * w3 - 3 * w2 + 1) * Y[k0] + (w3 - 2 * w2 + w) * dt * Yd[k0]
            + (3 * w2 - 2 * w3) * Y[k0 + 1] + (w3 - w2) * dt * Yd[k0 + 1])


def _signature(recs, settings) -> str:
    h = hashlib.sha256(repr(settings).encode())
    for r in recs:
        h.update(np.ascontiguousarray(r.markers.positions).tobytes())
        h.update(np.ascontiguousarray(r.pressures.values).tobytes())
    return h.hexdigest()[:16]


class _NoDecrease(SoftjaxError):
    """The line search found no decrease of the loss: the optimizer stops (fit reported not converged)."""


def fit_parameters(model, recordings, *, fit=PARAMETERS, initial: dict | None = None, dt: float = 0.01,
                   integrator: str = "trapezoidal", simulator: str = "reduced", frame: str = "auto",
                   time_offset="auto", fit_time_offset: bool | None = None, max_offset: float = 0.5,
                   optimizer: str = "lbfgs", max_iter: int = 60, learning_rate: float = 0.05, gtol: float = 1e-6,
                   ftol: float = 1e-7, bounds: dict | None = None, checkpoint=None, progress: bool = True,
                   compute_std: bool = True, n_modes: int = 16, max_rounds: int = 4,
                   round_rtol: float = 1e-3) -> FitResult:
    """Fit ``fit`` (subset of alpha, beta, young_modulus) to ``recordings`` (list of :class:`Recording`).

    ``initial``: starting values (default: the robot's). ``frame``: "auto" or "fit" (the closed-form optimal rigid
    transform per recording, translation only when the markers are collinear), or "fixed" (identity: the mocap
    frame is the model frame).
    ``time_offset``: "auto" (grid search with the initial parameters), a number (s; pressure clock = marker clock
    + offset), per recording a list; ``fit_time_offset`` refines it in the fit (default: when "auto"). ``checkpoint``: file for the
    optimizer state; rerunning the same fit resumes from it.

    ``simulator``: "reduced" (default: the linearized model projected on the ``n_modes`` lowest modes + static
    actuation shapes, exact ZOH discretization, so the fitted damping carries no time-step error; the basis is
    rebuilt at the estimate after each round until the parameters move by less than ``round_rtol``), "linear"
    (full-order linearized model, ``integrator`` with step ``dt``) or "nonlinear" (full-order eq. 1).
    """
    t_start = time.perf_counter()
    timings = {}

    def lap(name, _t=[t_start]):
        now = time.perf_counter()
        timings[name] = timings.get(name, 0.0) + now - _t[0]
        _t[0] = now
    if fit_time_offset is None:  # an estimated offset is refined in the fit (the grid search used wrong parameters)
        fit_time_offset = isinstance(time_offset, str) and time_offset == "auto"
    fit = [f.strip() for f in (fit.split(",") if isinstance(fit, str) else fit)]
    bad = [f for f in fit if f not in PARAMETERS]
    if bad or not fit:
        raise SoftjaxError(f"cannot fit {bad or fit}; choose from {', '.join(PARAMETERS)}")
    recordings = list(recordings)
    if not recordings:
        raise SoftjaxError("no recordings to fit")
    robot = getattr(model, "robot", None)
    if robot is None:
        raise SoftjaxError("the model has no robot description (use FEModel.from_robot)")
    p0 = {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta, "young_modulus": robot.young_modulus}
    p0.update(initial or {})
    p_user = dict(p0)
    for k, v in p0.items():
        if not (np.isfinite(v) and v > 0):
            raise SoftjaxError(f"initial {k} = {v!r} must be positive (parameters are fitted in log space)")
    lo_hi = {k: (p0[k] / 10.0, p0[k] * 10.0) for k in PARAMETERS}
    lo_hi.update(bounds or {})
    offs = time_offset if isinstance(time_offset, (list, tuple)) else [time_offset] * len(recordings)
    if len(offs) != len(recordings):
        raise SoftjaxError(f"{len(offs)} time offsets for {len(recordings)} recordings")
    recs = []
    for r, off in zip(recordings, offs):
        mk = r.markers.select(model.marker_names)
        recs.append(Recording(mk, r.pressures, r.name))
        if list(r.pressures.actuator_names) != list(model.cavity_names):
            raise SoftjaxError(f"{r.name}: pressure log actuators {list(r.pressures.actuator_names)} differ from the "
                               f"robot's {model.cavity_names}")
        if not np.any(mk.visible):
            raise SoftjaxError(f"{r.name}: no marker is visible in any frame (nothing to fit)")
        # the log must cover the marker span (on the pressure clock, within the offset search): a zero-order hold
        # past its end would silently hold the last pressures
        slack, shift = (max_offset, 0.0) if off == "auto" else (0.0, float(off))
        t_mk = mk.times[np.any(mk.visible, axis=1)]
        t_log = r.pressures.times
        if t_log[-1] < t_mk[-1] + shift - slack - 1e-9 or t_log[0] > t_mk[0] + shift + slack + 1e-9:
            raise SoftjaxError(f"{r.name}: the pressure log ({t_log[0]:.3g}-{t_log[-1]:.3g} s) does not cover the "
                               f"markers ({t_mk[0]:.3g}-{t_mk[-1]:.3g} s on their clock"
                               + (f", +{shift:g} s offset" if shift else "") + ")")
    reduced = simulator == "reduced"
    if reduced:
        ro = ReducedRollout(model, dt, reference=RolloutParams(p0["young_modulus"], robot.poisson_ratio,
                                                               robot.density, p0["alpha"], p0["beta"]),
                            n_modes=n_modes)
    else:
        Roll = {"linear": LinearRollout, "nonlinear": NonlinearRollout}.get(simulator)
        if Roll is None:
            raise SoftjaxError(f"unknown simulator {simulator!r} (reduced, linear, nonlinear)")
        ro = Roll(model, dt, integrator)

    def params_of(phys: dict) -> RolloutParams:
        return RolloutParams(phys["young_modulus"], robot.poisson_ratio, robot.density, phys["alpha"], phys["beta"])

    # ---- time grids, inputs, masks
    data = []
    for r, off in zip(recs, offs):
        t_end = r.markers.times[-1] + (max_offset if off == "auto" else float(off)) + 2 * dt
        T = int(np.ceil(max(t_end, dt) / dt))
        if reduced:  # zero-order hold of the step average (exact when the log's steps fall on the grid)
            sub = (np.arange(T + 1)[:, None] + (np.arange(8) + 0.5)[None, :] / 8) * dt
            Z = r.pressures.sample(sub.reshape(-1)).reshape(T + 1, 8, -1).mean(axis=1)
            Z[0] = r.pressures.sample(np.zeros(1))[0]  # the initial equilibrium is under the pressures at t = 0
        else:
            Z = r.pressures.sample(np.arange(T + 1) * dt)
        data.append({"Z": jnp.asarray(Z), "T": T})

    basis = [ro.V if reduced else None]  # the current reduced basis (rebuilt between rounds)

    def simulate(phys, V=None):
        """Per recording (markers on the step grid, marker velocities or None)."""
        p = params_of(phys)
        if reduced:
            return [ro(p, d["Z"], rates=True, basis=basis[0] if V is None else V) for d in data]
        return [(ro(p, d["Z"]), None) for d in data]

    simulate_j = jax.jit(simulate)

    # ---- coarse global start for E (when fitted): on a lightly damped arm the loss is multimodal in E (the
    # ringing's phase drifts with the frequency), and from a start off by ~2x the optimizer settles where the
    # damping is maxed out to hide the phase error (measured: beta on its x10 bound); also the offset and frame
    # estimates are biased by a wrong stiffness. So grid-search E over x/÷ 3 (with the offset/frame estimate at
    # each value) and start from the best
    lap("setup (reduced basis)" if reduced else "setup")
    presearch = []
    if "young_modulus" in fit:
        best = None
        for fac in (1 / 3, 1 / 2, 1 / 1.4, 1.0, 1.4, 2.0, 3.0):
            trial = dict(p0, young_modulus=p0["young_modulus"] * fac)
            sim = simulate_j(trial, basis[0])
            Ys = [np.asarray(y) for y, _ in sim]
            tot = 0.0
            for r, Y, off in zip(recs, Ys, offs):
                m = r.markers
                tot += estimate_frame_and_offset(m.times, m.positions, Y, dt, max_offset=max_offset,
                                                 offset=None if off == "auto" else float(off),
                                                 rigid=frame != "fixed")[3] ** 2
            presearch.append((trial["young_modulus"], float(np.sqrt(tot / len(recs)))))
            if best is None or tot < best[0]:
                best = (tot, trial["young_modulus"], Ys, sim)
        p0["young_modulus"] = best[1]
        if not (bounds and "young_modulus" in bounds):
            lo_hi["young_modulus"] = (best[1] / 10.0, best[1] * 10.0)
        Y0, sim0 = best[2], best[3]
    else:
        sim0 = simulate_j(p0, basis[0])
        Y0 = [np.asarray(y) for y, _ in sim0]

    lap("start values (E grid, frame, offset)")
    # ---- initial frame and offset from the simulation with the (pre-searched) initial parameters
    geo0, taus, methods = [], [], []
    for r, d, Y, off in zip(recs, data, Y0, offs):
        m = r.markers
        if frame == "fixed" or frame == "fit":
            R, t = np.eye(3), np.zeros(3)
            tau = 0.0 if off == "auto" else float(off)
            if off == "auto":
                _, _, tau, _, _ = estimate_frame_and_offset(m.times, m.positions, Y, dt, max_offset=max_offset)
            method = "identity (fixed)" if frame == "fixed" else "closed-form optimum at every evaluation"
        elif frame == "auto":
            R, t, tau, _, method = estimate_frame_and_offset(m.times, m.positions, Y, dt, max_offset=max_offset,
                                                             offset=None if off == "auto" else float(off))
            method += ", then the closed-form optimum at every evaluation"
        else:
            raise SoftjaxError(f"unknown frame option {frame!r} (auto, fit, fixed)")
        geo0.append((rotation_vector(R), t, tau))
        taus.append(tau)
        methods.append(method)
        vis = m.visible
        s = m.times + tau
        inside = (s >= 0) & (s <= d["T"] * dt - dt)
        d["mask"] = jnp.asarray((vis & inside[:, None]).astype(np.float64))
        d["meas"] = jnp.asarray(np.nan_to_num(m.positions))
        d["times"] = jnp.asarray(m.times)
    offset_method = ("given" if all(o != "auto" for o in offs) else "grid search on the initial simulation") + (
        ", then fitted" if fit_time_offset else "")
    n_total = float(sum(float(d["mask"].sum()) for d in data) * 3)
    if n_total < len(fit) + 7:
        raise SoftjaxError("too few visible marker samples in the recordings for this fit")
    rot_fit = frame != "fixed"
    can_rot = [not m.startswith("translation") for m in methods]

    # ---- parameter vector
    nphys = len(fit)
    ngeo = 7 if fit_time_offset else 6
    theta0 = np.zeros(nphys + ngeo * len(recs))
    for i, (w, t, tau) in enumerate(geo0):
        j = nphys + ngeo * i
        theta0[j:j + 3] = w
        theta0[j + 3:j + 6] = t / 1e-3
        if fit_time_offset:
            theta0[j + 6] = 0.0
    geo_mask = np.ones(len(theta0))
    for i in range(len(recs)):
        j = nphys + ngeo * i
        if not rot_fit or not can_rot[i]:
            geo_mask[j:j + 3] = 0.0
        if not rot_fit:
            geo_mask[j + 3:j + 6] = 0.0
    lo = np.full(len(theta0), -np.inf)
    hi = np.full(len(theta0), np.inf)
    for i, k in enumerate(fit):
        lo[i], hi[i] = np.log(lo_hi[k][0] / p0[k]), np.log(lo_hi[k][1] / p0[k])

    def phys_of(theta):
        ph = {k: jnp.asarray(p0[k], jnp.float64) for k in PARAMETERS}
        for i, k in enumerate(fit):
            ph[k] = p0[k] * jnp.exp(theta[i])
        return ph

    def residuals_from(Ys, theta):
        out = []
        for i, (d, (Y, Yd)) in enumerate(zip(data, Ys)):
            j = nphys + ngeo * i
            g = theta[j:j + ngeo]
            R = rotation_matrix(g[:3])
            t = g[3:6] * 1e-3
            tau = taus[i] + (g[6] * 1e-2 if fit_time_offset else 0.0)
            ys = _at_times(Y, Yd, d["times"] + tau, dt, d["T"])
            ym = d["meas"] @ R.T + t
            out.append(((ym - ys) * d["mask"][:, :, None]).reshape(-1))
        return jnp.concatenate(out)

    # ---- variable projection: the optimizer sees only the physical parameters (and the time offsets); the rigid
    # transform of each recording is the closed-form (Kabsch) optimum for the current simulation, held constant
    # under differentiation (envelope theorem: the gradient of the minimum is the partial gradient at the minimiser)
    opt_idx = list(range(nphys)) + ([nphys + ngeo * i + 6 for i in range(len(recs))] if fit_time_offset else [])
    opt_idx = np.asarray(opt_idx, dtype=int)
    lo_o, hi_o = jnp.asarray(lo[opt_idx]), jnp.asarray(hi[opt_idx])

    def full_theta(th_opt, frames):
        th = jnp.asarray(theta0).at[opt_idx].set(th_opt)
        for i, (w, t) in enumerate(frames):
            j = nphys + ngeo * i
            th = th.at[j:j + 3].set(w).at[j + 3:j + 6].set(t / 1e-3)
        return th

    def best_frames(Ys, th_opt):
        """Per recording (rotation vector, translation) minimising the loss for the simulation ``Ys``."""
        th = jnp.asarray(theta0).at[opt_idx].set(th_opt)
        out = []
        for i, (d, (Y, Yd)) in enumerate(zip(data, Ys)):
            j = nphys + ngeo * i
            tau = taus[i] + (th[j + 6] * 1e-2 if fit_time_offset else 0.0)
            Q = jax.lax.stop_gradient(_at_times(Y, Yd, d["times"] + tau, dt, d["T"]))
            w = d["mask"][:, :, None]
            P = d["meas"]
            if not rot_fit:
                out.append((th[j:j + 3], th[j + 3:j + 6] * 1e-3))
                continue
            if not can_rot[i]:
                W = jnp.sum(w)
                out.append((jnp.zeros(3), jnp.sum(w * (Q - P), (0, 1)) / W))
                continue
            R, t = kabsch(P.reshape(-1, 3), Q.reshape(-1, 3), d["mask"].reshape(-1))
            out.append((rotation_vector(R), t))
        return out

    def loss_mm2(th_opt, V=None):
        th_opt = jnp.clip(th_opt, lo_o, hi_o)  # bounds enforced inside the loss: line-search trials never leave them
        Ys = simulate(phys_of(th_opt), V)
        r = residuals_from(Ys, full_theta(th_opt, best_frames(Ys, th_opt)))
        return jnp.sum(r**2) / n_total * 1e6  # mean squared marker error, mm^2

    th_start = jnp.asarray(theta0)[opt_idx]  # the initial loss from the start simulation (no extra compilation)
    r_start = residuals_from(sim0, full_theta(th_start, best_frames(sim0, th_start)))
    L0 = float(jnp.sum(r_start**2) / n_total * 1e6)
    if not np.isfinite(L0) or L0 <= 0:
        raise SoftjaxError(f"initial loss is {L0!r}: check the recordings and the initial parameters")

    # ---- preconditioning: alpha and beta (and E with the offset) are strongly correlated, so the optimizer works
    # in whitened coordinates phi, theta = theta_start + S phi with S S^T = (J^T J)^-1 from the Gauss-Newton matrix
    # at the start (J by central differences, frames re-fitted): the loss Hessian in phi is ~ I
    def vp_residuals(th):
        sim = simulate_j(phys_of(th), basis[0])
        return residuals_from(sim, full_theta(th, best_frames(sim, th)))

    cols = []
    for i in range(len(opt_idx)):
        e = jnp.zeros(len(opt_idx)).at[i].set(1e-3)
        cols.append((vp_residuals(th_start + e) - vp_residuals(th_start - e)) / 2e-3)
    Jst = np.stack([np.asarray(c) for c in cols], 1)
    Hgn = Jst.T @ Jst
    Hgn = Hgn + 1e-12 * np.trace(Hgn) * np.eye(len(Hgn))
    w_h, Q_h = np.linalg.eigh(Hgn)
    # scaled so that the normalised loss below has unit Hessian in phi: loss ~ |r|^2 / |r_start|^2
    S_pre = jnp.asarray(Q_h / np.sqrt(np.clip(w_h, 1e-300, None)) * np.sqrt(float(jnp.sum(r_start**2)) / 2.0))

    def to_theta(phi):
        return jnp.clip(th_start + S_pre @ phi, lo_o, hi_o)

    def loss(phi, V=None):  # normalised: O(1) at the start, so that the first L-BFGS trial step is moderate
        return loss_mm2(to_theta(phi), V) / L0

    # ---- optimizer (with checkpoint / resume)
    import optax

    vg_j = jax.jit(jax.value_and_grad(loss))  # the one compiled evaluation (the line search runs in Python)
    if optimizer == "lbfgs":
        opt = optax.scale_by_lbfgs()  # optax's L-BFGS direction; weak-Wolfe line search on the compiled loss below
    elif optimizer == "adam":
        opt = optax.adam(learning_rate)
    else:
        raise SoftjaxError(f"unknown optimizer {optimizer!r} (lbfgs, adam)")
    opt_update = jax.jit(opt.update)

    def evaluate(th, V):
        v, g = vg_j(th, V)
        return float(v), g

    def _step(theta, state, V, value, grad):
        """One optimizer iteration from (theta, value, grad): returns (theta, state, value, grad) at the new point."""
        if optimizer == "adam":
            upd, state = opt_update(grad, state, theta)
            th = theta - upd
            v, g = evaluate(th, V)
            return th, state, v, g
        upd, state = opt_update(grad, state, theta)
        d = -upd  # descent direction
        slope = float(jnp.vdot(grad, d))
        if not slope < 0:  # memory gave an ascent direction: restart from steepest descent
            d, slope = -grad, -float(jnp.vdot(grad, grad))
        t, lo_t, hi_t = 1.0, 0.0, np.inf
        best = None
        for _ in range(30):  # weak Wolfe (Armijo c1 = 1e-4, curvature c2 = 0.9) by bisection / doubling
            th = theta + t * d
            v, g = evaluate(th, V)
            if np.isfinite(v) and (best is None or v < best[1]):
                best = (th, v, g)
            if not np.isfinite(v) or v > value + 1e-4 * t * slope:
                hi_t = t
            elif float(jnp.vdot(g, d)) < 0.9 * slope:
                lo_t = t
            else:
                return th, state, v, g
            t = 0.5 * (lo_t + hi_t) if np.isfinite(hi_t) else 2.0 * t
        if best is None or best[1] > value:
            raise _NoDecrease(f"the line search found no decrease of the loss from {value * L0:.6g} mm^2")
        return best[0], state, best[1], best[2]

    settings = (tuple(fit), dt, integrator, simulator, frame, str(offs), fit_time_offset, optimizer, tuple(
        sorted(p0.items())), n_modes if reduced else None)
    sig = _signature(recs, settings)
    theta = jnp.zeros(len(opt_idx))  # phi: whitened coordinates (see to_theta)

    def fresh_state(th):
        with jax.numpy_dtype_promotion("standard"):
            st = opt.init(th)
            # optax's init and update disagree on some counters' dtypes under x64: cast to what update returns so
            # that the jitted update is compiled once, not twice
            out = jax.eval_shape(opt.update, th, st, th)[1]
        return jax.tree_util.tree_map(lambda x, o: jnp.asarray(x, o.dtype), st, out)

    state = fresh_state(theta)
    history, it0, rnd, ref = [], 0, 1, None  # ref: the parameters the current basis was built at
    ck = Path(checkpoint) if checkpoint else None
    if ck is not None and ck.exists():
        try:
            saved = pickle.loads(ck.read_bytes())
        except Exception:
            saved = None
        if saved and saved.get("signature") == sig:
            theta, state, history, it0 = jnp.asarray(saved["theta"]), saved["state"], saved["history"], saved["it"]
            rnd, ref = saved.get("round", 1), saved.get("basis_at")
            if reduced and ref is not None:
                basis[0] = jnp.asarray(ro.basis_at(params_of(ref)))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=max_iter, initial=it0, desc="identify", unit="it", leave=False)
    converged = False
    it = it0
    small = 0
    stopped = ""  # why the optimizer stopped early (a line search without decrease), if it did
    rounds = []  # (round, iterations, parameters at its end)

    def save_checkpoint():
        if ck is None:
            return
        ck.parent.mkdir(parents=True, exist_ok=True)
        tmp = ck.with_suffix(ck.suffix + ".tmp")
        tmp.write_bytes(pickle.dumps({"signature": sig, "theta": np.asarray(theta), "state": state,
                                      "history": history, "it": it, "round": rnd, "basis_at": ref}))
        tmp.replace(ck)

    while True:
        round_done = False
        value, grad = evaluate(theta, basis[0])  # the loss changes with the basis: re-evaluate at each round start
        while it < max_iter:
            it += 1
            try:
                with jax.numpy_dtype_promotion("standard"):  # optax's L-BFGS mixes int32/int64 counters under x64
                    new, state, new_value, grad = _step(theta, state, basis[0], value, grad)
            except _NoDecrease as e:  # stalled: end the fit here, reported as not converged
                stopped = str(e)
                history.append({"iteration": it, "round": rnd, "stopped": stopped})
                break
            if not np.isfinite(new_value):
                raise SoftjaxError(f"loss became non-finite at iteration {it} (parameters "
                                   f"{ {k: float(v) for k, v in phys_of(to_theta(new)).items()} })")
            if not np.all(np.isfinite(np.asarray(grad))):
                raise SoftjaxError(f"non-finite gradient at iteration {it}: {np.asarray(grad)}")
            gn = float(jnp.max(jnp.abs(grad)))
            rel = abs(value - new_value) / max(abs(new_value), 1e-300)
            small = small + 1 if rel < ftol else 0
            theta, value = new, new_value
            history.append({"iteration": it, "round": rnd, "loss_mm2": value * L0, "grad_inf": gn,
                            "elapsed_s": time.perf_counter() - t_start,
                            **{k: float(v) for k, v in phys_of(to_theta(theta)).items() if k in fit}})
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{value * L0:.4g} mm2", round=rnd, refresh=False)
            save_checkpoint()
            if gn <= gtol * (1.0 + value) or small >= 2:
                round_done = True
                break
        cur = {k: float(v) for k, v in phys_of(to_theta(theta)).items()}
        th_now = np.asarray(to_theta(theta))
        at_bounds = [k for i, k in enumerate(fit) if th_now[i] <= lo[i] + 1e-9 or th_now[i] >= hi[i] - 1e-9]
        if at_bounds:  # the loss is flat outside the bounds: a "converged" fit there is no minimum
            round_done = False
        rounds.append({"round": rnd, "iterations": it, **{k: cur[k] for k in fit}})
        if not reduced:
            converged = round_done and not stopped
            break
        moved = ref is None or max(abs(cur[k] / ref[k] - 1) for k in fit) > round_rtol
        if round_done and not moved:
            converged = True
            break
        if it >= max_iter or rnd >= max_rounds or at_bounds or stopped:
            converged = False
            break
        # next round: the reduced basis at the current estimate, a fresh L-BFGS memory
        ref, rnd, small = cur, rnd + 1, 0
        basis[0] = jnp.asarray(ro.basis_at(params_of(cur)))
        state = fresh_state(theta)
        save_checkpoint()
    if bar is not None:
        bar.close()
    if at_bounds:
        import warnings

        warnings.warn(f"identification stopped at the bounds of {', '.join(at_bounds)} (x/÷ 10 of the start unless "
                      "given): the fit is not converged; check the recordings, units and starting values",
                      stacklevel=2)

    lap("optimization")
    # ---- results at theta (with the frames at their closed-form optimum)
    theta = jax.jit(lambda th, V: full_theta(th, best_frames(simulate(phys_of(th), V), th)))(to_theta(theta),
                                                                                            basis[0])
    theta_np = np.asarray(theta)
    phys = {k: float(v) for k, v in phys_of(theta).items()}
    Ys = simulate_j(phys, basis[0])
    r = np.asarray(residuals_from(Ys, theta))
    rr = r.reshape(-1, 3)
    nrm = np.linalg.norm(rr, axis=1)
    maskall = np.concatenate([np.asarray(d["mask"]).reshape(-1) for d in data]) > 0
    rmse = float(np.sqrt(np.mean(nrm[maskall] ** 2)))
    maxe = float(nrm[maskall].max())
    std = {k: float("nan") for k in fit}
    corr = np.full((nphys, nphys), np.nan)
    if compute_std:
        active = np.nonzero(np.concatenate([np.ones(nphys), geo_mask[nphys:]]))[0]
        cols = []
        h = 1e-3
        for i in range(nphys):
            e = np.zeros_like(theta_np)
            e[i] = h
            rp = np.asarray(residuals_from(simulate_j({k: float(v) for k, v in phys_of(theta_np + e).items()},
                                                      basis[0]), theta_np + e))
            rm = np.asarray(residuals_from(simulate_j({k: float(v) for k, v in phys_of(theta_np - e).items()},
                                                      basis[0]), theta_np - e))
            cols.append((rp - rm) / (2 * h))
        geo_idx = [a for a in active if a >= nphys]
        gcols = []  # geometric columns: central differences of the residuals (no re-simulation)
        res_j = jax.jit(residuals_from)
        for a in geo_idx:
            e = np.zeros_like(theta_np)
            e[a] = 1e-4
            gcols.append((np.asarray(res_j(Ys, jnp.asarray(theta_np + e)))
                          - np.asarray(res_j(Ys, jnp.asarray(theta_np - e)))) / 2e-4)
        Jg = np.stack(gcols, 1) if gcols else np.zeros((len(r), 0))
        J = np.hstack([np.stack(cols, 1), Jg])[maskall.repeat(3)]
        N, P = J.shape
        s2 = float(np.sum(r[maskall.repeat(3)] ** 2) / max(N - P, 1))
        try:
            cov = s2 * np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            cov = np.full((P, P), np.inf)
        sd = np.sqrt(np.clip(np.diag(cov)[:nphys], 0, None))
        std = {k: phys[k] * sd[i] for i, k in enumerate(fit)}
        c = cov[:nphys, :nphys]
        corr = c / np.outer(sd, sd)
    flags = [f"{a},{b}" for i, a in enumerate(fit) for j, b in enumerate(fit) if j > i and abs(corr[i, j]) > 0.95]
    transforms, offsets_out, meas_reg = [], [], []
    for i, d in enumerate(data):
        j = nphys + ngeo * i
        w = theta_np[j:j + 3]
        R = np.asarray(rotation_matrix(jnp.asarray(w)))
        t = theta_np[j + 3:j + 6] * 1e-3
        transforms.append({"R": R, "t": t, "rotation_deg": np.degrees(w), "translation_m": t, "method": methods[i]})
        offsets_out.append(taus[i] + (theta_np[j + 6] * 1e-2 if fit_time_offset else 0.0))
        m = recs[i].markers.positions @ R.T + t
        meas_reg.append(m)
    lap("standard errors")
    # dominant (lowest) mode and its Rayleigh damping ratio at the fitted values
    zeta = f1 = None
    try:
        import softjax as sj

        mat = sj.Material(phys["young_modulus"], robot.poisson_ratio, robot.density)
        eq = sj.solve_equilibrium(model, mat)
        lin = sj.linearize(model, eq.u, None, mat, alpha=phys["alpha"], beta=phys["beta"])
        f, _ = sj.lowest_modes(lin.K, lin.M, 1)
        f1 = float(f[0])
        zeta = float(sj.modal_damping_ratios(f, phys["alpha"], phys["beta"])[0])
    except SoftjaxError:
        pass
    lap("modes")
    sims = [np.asarray(_at_times(Y, Yd, d["times"] + tau, dt, d["T"])) for d, (Y, Yd), tau in zip(data, Ys, offsets_out)]
    # truncation check of the reduced model: the same simulation with twice the modes in the basis
    reduction_check = None
    if reduced:
        n_saved = ro.n_modes
        ro.n_modes = 2 * n_modes
        try:
            V2 = ro.basis_at(params_of(phys))
        finally:
            ro.n_modes = n_saved
        Y2 = simulate_j(phys, jnp.asarray(V2))
        reduction_check = max(float(np.max(np.abs(np.asarray(a[0]) - np.asarray(Y))))
                              for a, (Y, _) in zip(Y2, Ys))
    lap("reduction check")
    return FitResult(values={k: phys[k] for k in PARAMETERS}, std=std, correlation=corr, names=list(fit),
                     rmse_m=rmse, max_error_m=maxe, iterations=it, converged=converged, transforms=transforms,
                     time_offsets=offsets_out, offset_method=offset_method, damping_ratio_mode1=zeta,
                     frequency_mode1_hz=f1, not_identifiable=flags, history=history,
                     seconds=time.perf_counter() - t_start, initial={k: p_user[k] for k in PARAMETERS},
                     presearch=presearch, simulator=simulator, rounds=rounds,
                     reduction_check_m=reduction_check, timings=timings, at_bounds=at_bounds,
                     simulated=sims, measured=meas_reg, times=[np.asarray(d["times"]) for d in data])
