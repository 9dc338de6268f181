"""Fit Rayleigh alpha, beta and Young's modulus to marker recordings by gradient descent through the simulator.

Loss: mean over all visible (frame, marker) pairs of |R y_meas + t - y_sim(t_frame + offset)|^2, in mm^2, summed
over recordings jointly; y_sim from :class:`softjax.LinearRollout` (linearized about q0(E) under gravity; E acts
through q0, K and H) or :class:`softjax.NonlinearRollout`, linearly interpolated at the frame times. Gaps (NaN)
are masked out, never interpolated. Parameters in log space (theta = log(p / p_init)) with bounds, plus the
per-recording rigid transform (rotation vector, translation) fitted jointly, and optionally the time offset.
Optimizers: optax L-BFGS (zoom line search; default) or Adam. Gradients: the rollouts' adjoints.

Uncertainty: Gauss-Newton / Fisher approximation at the optimum, Cov = s^2 (J^T J)^-1 with s^2 = SSR / (N - P)
and J the residual Jacobian over *all* fitted quantities (physical columns by central differences of the
simulation, geometric columns by forward-mode autodiff), so the transform's uncertainty is accounted for.
Standard errors are delta-method (p * sd(log p)); the correlation matrix is reported and pairs with |rho| > 0.95
are flagged as not separately identifiable.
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
from softjax.rollout import LinearRollout, NonlinearRollout, RolloutParams
from softjax.schedule import PressureSchedule

from .recordings import MarkerRecording
from .registration import estimate_frame_and_offset, rotation_matrix, rotation_vector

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
        return out


def _signature(recs, settings) -> str:
    h = hashlib.sha256(repr(settings).encode())
    for r in recs:
        h.update(np.ascontiguousarray(r.markers.positions).tobytes())
        h.update(np.ascontiguousarray(r.pressures.values).tobytes())
    return h.hexdigest()[:16]


def fit_parameters(model, recordings, *, fit=PARAMETERS, initial: dict | None = None, dt: float = 0.01,
                   integrator: str = "trapezoidal", simulator: str = "linear", frame: str = "auto",
                   time_offset="auto", fit_time_offset: bool | None = None, max_offset: float = 0.5,
                   optimizer: str = "lbfgs", max_iter: int = 60, learning_rate: float = 0.05, gtol: float = 1e-6,
                   ftol: float = 1e-7, bounds: dict | None = None, checkpoint=None, progress: bool = True,
                   compute_std: bool = True) -> FitResult:
    """Fit ``fit`` (subset of alpha, beta, young_modulus) to ``recordings`` (list of :class:`Recording`).

    ``initial``: starting values (default: the robot's). ``frame``: "auto" (Kabsch start, then fitted jointly),
    "fit" (start from identity, fitted), or "fixed" (identity, the mocap frame is the model frame).
    ``time_offset``: "auto" (grid search with the initial parameters), a number (s; pressure clock = marker clock
    + offset), per recording a list; ``fit_time_offset`` refines it in the fit (default: when "auto"). ``checkpoint``: file for the
    optimizer state; rerunning the same fit resumes from it.
    """
    t_start = time.perf_counter()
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
    recs = []
    for r in recordings:
        mk = r.markers.select(model.marker_names)
        recs.append(Recording(mk, r.pressures, r.name))
        if list(r.pressures.actuator_names) != list(model.cavity_names):
            raise SoftjaxError(f"{r.name}: pressure log actuators {list(r.pressures.actuator_names)} differ from the "
                               f"robot's {model.cavity_names}")
    Roll = {"linear": LinearRollout, "nonlinear": NonlinearRollout}.get(simulator)
    if Roll is None:
        raise SoftjaxError(f"unknown simulator {simulator!r} (linear, nonlinear)")
    ro = Roll(model, dt, integrator)

    def params_of(phys: dict) -> RolloutParams:
        return RolloutParams(phys["young_modulus"], robot.poisson_ratio, robot.density, phys["alpha"], phys["beta"])

    # ---- time grids, inputs, masks
    offs = time_offset if isinstance(time_offset, (list, tuple)) else [time_offset] * len(recs)
    data = []
    for r, off in zip(recs, offs):
        t_end = r.markers.times[-1] + (max_offset if off == "auto" else float(off)) + 2 * dt
        T = int(np.ceil(max(t_end, dt) / dt))
        Z = r.pressures.sample(np.arange(T + 1) * dt)
        data.append({"Z": jnp.asarray(Z), "T": T})

    def simulate(phys):
        p = params_of(phys)
        return [ro(p, d["Z"]) for d in data]

    # ---- coarse global start for E (when fitted and the frame or offset is estimated): the offset and frame
    # estimates are biased by a wrong stiffness (a faster or slower response shifts the best offset), so
    # grid-search E over x/÷ 3 with the offset/frame estimate at each value and start from the best
    presearch = []
    if "young_modulus" in fit and frame == "auto" and any(o == "auto" for o in offs):
        best = None
        for fac in (1 / 3, 1 / 2, 1 / 1.4, 1.0, 1.4, 2.0, 3.0):
            trial = dict(p0, young_modulus=p0["young_modulus"] * fac)
            Ys = [np.asarray(y) for y in simulate(trial)]
            tot = 0.0
            for r, Y, off in zip(recs, Ys, offs):
                m = r.markers
                tot += estimate_frame_and_offset(m.times, m.positions, Y, dt, max_offset=max_offset,
                                                 offset=None if off == "auto" else float(off))[3] ** 2
            presearch.append((trial["young_modulus"], float(np.sqrt(tot / len(recs)))))
            if best is None or tot < best[0]:
                best = (tot, trial["young_modulus"], Ys)
        p0["young_modulus"] = best[1]
        if not (bounds and "young_modulus" in bounds):
            lo_hi["young_modulus"] = (best[1] / 10.0, best[1] * 10.0)
        Y0 = best[2]
    else:
        Y0 = [np.asarray(y) for y in simulate(p0)]

    # ---- initial frame and offset from the simulation with the (pre-searched) initial parameters
    geo0, taus, methods = [], [], []
    for r, d, Y, off in zip(recs, data, Y0, offs):
        m = r.markers
        if frame == "fixed" or frame == "fit":
            R, t = np.eye(3), np.zeros(3)
            tau = 0.0 if off == "auto" else float(off)
            if off == "auto":
                _, _, tau, _, _ = estimate_frame_and_offset(m.times, m.positions, Y, dt, max_offset=max_offset)
            method = "identity (fixed)" if frame == "fixed" else "fitted from identity"
        elif frame == "auto":
            R, t, tau, _, method = estimate_frame_and_offset(m.times, m.positions, Y, dt, max_offset=max_offset,
                                                             offset=None if off == "auto" else float(off))
            method += ", then fitted jointly"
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
    gm = jnp.asarray(geo_mask)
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
        for i, (d, Y) in enumerate(zip(data, Ys)):
            j = nphys + ngeo * i
            g = theta[j:j + ngeo]
            R = rotation_matrix(g[:3])
            t = g[3:6] * 1e-3
            tau = taus[i] + (g[6] * 1e-2 if fit_time_offset else 0.0)
            s = (d["times"] + tau) / dt
            k0 = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, d["T"] - 1)
            w = (s - k0.astype(s.dtype))[:, None, None]
            ys = (1 - w) * Y[k0] + w * Y[k0 + 1]
            ym = d["meas"] @ R.T + t
            out.append(((ym - ys) * d["mask"][:, :, None]).reshape(-1))
        return jnp.concatenate(out)

    lo_j, hi_j = jnp.asarray(lo), jnp.asarray(hi)

    def loss_mm2(theta):
        # bounds enforced inside the loss too, so that line-search trials never leave them
        theta = jnp.clip(theta * gm + jnp.asarray(theta0) * (1 - gm), lo_j, hi_j)
        r = residuals_from(simulate(phys_of(theta)), theta)
        return jnp.sum(r**2) / n_total * 1e6  # mean squared marker error, mm^2

    L0 = float(jax.jit(loss_mm2)(jnp.asarray(theta0)))
    if not np.isfinite(L0) or L0 <= 0:
        raise SoftjaxError(f"initial loss is {L0!r}: check the recordings and the initial parameters")

    def loss(theta):  # normalised: O(1) at the start, so that the first L-BFGS trial step is moderate
        return loss_mm2(theta) / L0

    # ---- optimizer (with checkpoint / resume)
    import optax

    if optimizer == "lbfgs":
        opt = optax.lbfgs()
        vg = optax.value_and_grad_from_state(loss)

        def _step(theta, state):  # jitted once: the zoom line search runs natively, reusing its value/grad
            value, grad = vg(theta, state=state)
            updates, state = opt.update(grad, state, theta, value=value, grad=grad, value_fn=loss)
            return jnp.clip(optax.apply_updates(theta, updates), lo_j, hi_j), state, value, grad
    elif optimizer == "adam":
        opt = optax.adam(learning_rate)
        vgj = jax.value_and_grad(loss)

        def _step(theta, state):
            value, grad = vgj(theta)
            updates, state = opt.update(grad, state, theta)
            return jnp.clip(optax.apply_updates(theta, updates), lo_j, hi_j), state, value, grad
    else:
        raise SoftjaxError(f"unknown optimizer {optimizer!r} (lbfgs, adam)")
    step = jax.jit(_step)
    settings = (tuple(fit), dt, integrator, simulator, frame, str(offs), fit_time_offset, optimizer, tuple(
        sorted(p0.items())))
    sig = _signature(recs, settings)
    theta = jnp.asarray(theta0)
    with jax.numpy_dtype_promotion("standard"):
        state = opt.init(theta)
    history, it0 = [], 0
    ck = Path(checkpoint) if checkpoint else None
    if ck is not None and ck.exists():
        try:
            saved = pickle.loads(ck.read_bytes())
        except Exception:
            saved = None
        if saved and saved.get("signature") == sig:
            theta, state, history, it0 = jnp.asarray(saved["theta"]), saved["state"], saved["history"], saved["it"]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=max_iter, initial=it0, desc="identify", unit="it", leave=False)
    converged = False
    it = it0
    small = 0
    for it in range(it0 + 1, max_iter + 1):
        with jax.numpy_dtype_promotion("standard"):  # optax's L-BFGS mixes int32/int64 counters under x64
            new, state, value, grad = step(theta, state)
        value = float(value)
        if not np.isfinite(value):
            raise SoftjaxError(f"loss became non-finite at iteration {it} (parameters "
                               f"{ {k: float(v) for k, v in phys_of(theta).items()} })")
        if not np.all(np.isfinite(np.asarray(grad))):
            raise SoftjaxError(f"non-finite gradient at iteration {it}: {np.asarray(grad)}")
        gn = float(jnp.max(jnp.abs(grad)))
        history.append({"iteration": it, "loss_mm2": value * L0, "grad_inf": gn,
                        **{k: float(v) for k, v in phys_of(theta).items() if k in fit}})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{value * L0:.4g} mm2")
        if len(history) > 1:
            rel = abs(history[-2]["loss_mm2"] - value * L0) / max(value * L0, 1e-300)
            small = small + 1 if rel < ftol else 0
        theta = new
        if ck is not None:
            ck.parent.mkdir(parents=True, exist_ok=True)
            tmp = ck.with_suffix(ck.suffix + ".tmp")
            tmp.write_bytes(pickle.dumps({"signature": sig, "theta": np.asarray(theta), "state": state,
                                          "history": history, "it": it}))
            tmp.replace(ck)
        if gn <= gtol * (1.0 + value) or small >= 2:
            converged = True
            break
    if bar is not None:
        bar.close()

    # ---- results at theta
    theta_np = np.asarray(theta)
    phys = {k: float(v) for k, v in phys_of(theta).items()}
    Ys = simulate(phys)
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
            rp = np.asarray(residuals_from(simulate({k: float(v) for k, v in phys_of(theta_np + e).items()}),
                                           theta_np + e))
            rm = np.asarray(residuals_from(simulate({k: float(v) for k, v in phys_of(theta_np - e).items()}),
                                           theta_np - e))
            cols.append((rp - rm) / (2 * h))
        geo_idx = [a for a in active if a >= nphys]
        if geo_idx:
            Jg = np.asarray(jax.jacfwd(lambda th: residuals_from(Ys, th))(jnp.asarray(theta_np)))[:, geo_idx]
        else:
            Jg = np.zeros((len(r), 0))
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
    sims = []
    for d, Y, tau in zip(data, Ys, offsets_out):
        s = (np.asarray(d["times"]) + tau) / dt
        k0 = np.clip(np.floor(s).astype(int), 0, d["T"] - 1)
        w = (s - k0)[:, None, None]
        Yn = np.asarray(Y)
        sims.append((1 - w) * Yn[k0] + w * Yn[k0 + 1])
    return FitResult(values={k: phys[k] for k in PARAMETERS}, std=std, correlation=corr, names=list(fit),
                     rmse_m=rmse, max_error_m=maxe, iterations=it, converged=converged, transforms=transforms,
                     time_offsets=offsets_out, offset_method=offset_method, damping_ratio_mode1=zeta,
                     frequency_mode1_hz=f1, not_identifiable=flags, history=history,
                     seconds=time.perf_counter() - t_start, initial={k: p_user[k] for k in PARAMETERS},
                     presearch=presearch,
                     simulated=sims, measured=meas_reg, times=[np.asarray(d["times"]) for d in data])
