"""Closed-loop experiments of the paper (§III-B, Figs. 7-9, Table I): inverse statics for target poses,
pose-to-pose (to rest, to curled) and circle tracking on the full-order linear or nonlinear plant, metrics.

Metrics (eq. 21) on the tip error e(t) = |p_tip(t) - p_ref(t)| (Euclidean norm, m):
ITAE = int_0^T t e(t) dt in m s^2 (trapezoidal rule on the simulation grid; the JSON reports SI, the report
also mm s^2); 3 % settling time = the first time after which e stays <= 3 % of the initial error e(0) (the
step size), ``None`` if it never does within the run; max error = max_t e(t) (for the circle: after the
ramp-in period). Improvement in % = 100 (open - closed) / open.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from .errors import SoftjaxError

__all__ = ["inverse_statics", "tracking_metrics", "curled_target", "ExperimentResult", "run_experiment", "plot_experiment",
           "TASKS", "PLANTS"]

TASKS = ("to-rest", "to-curled", "circle")
PLANTS = ("linear", "nonlinear")


def _tip_index(names):
    return names.index("tip") if "tip" in names else len(names) - 1


def _static_gain(lin):
    """Marker displacement per pressure (p x m, m/Pa) of the linearization: C_d K^-1 H^T (cached on ``lin``)."""
    from .linalg import factorize

    G = getattr(lin, "_static_gain_cache", None)
    if G is None:
        Kf = factorize(lin.K.tocsc())
        X = Kf.solve(lin.H.T.toarray())
        G = np.asarray(lin.C[:, lin.n:] @ X)
        lin._static_gain_cache = G
    return G


def inverse_statics(lin, target, *, model=None, material=None, gravity=None, z_max=None, marker: str = "tip",
                    reg: float = 1e-4, iters: int = 8, tol: float = 1e-5, z_init=None):
    """Pressures 0 <= z <= z_max putting ``marker`` at ``target`` (m, model frame).

    Bounded least squares (scipy lsq_linear) on the linearization's static gain J, min |J dz + p(z) - target|^2 +
    reg |z / z_max|^2; with ``model`` given, iterated on the nonlinear equilibrium p(z) (a Gauss-Newton with the
    linear J, stopping at |p(z) - target| <= tol). Returns (z, position reached, info)."""
    from scipy.optimize import lsq_linear

    m = lin.H.shape[0]
    z_max = np.full(m, 40e3) if z_max is None else np.broadcast_to(np.asarray(z_max, dtype=np.float64), (m,))
    target = np.asarray(target, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(target)):
        raise SoftjaxError(f"inverse statics: target {target} is not finite")
    i = lin.marker_names.index(marker) if marker in lin.marker_names else None
    if i is None:
        raise SoftjaxError(f"inverse statics: no marker {marker!r} (markers: {', '.join(lin.marker_names)})")
    Jall = _static_gain(lin)
    J = Jall[3 * i:3 * i + 3]
    p0 = np.asarray(lin.markers_q0).reshape(-1, 3)[i]
    z0 = np.asarray(lin.z0, dtype=np.float64)
    scale = np.max(np.abs(J * z_max[None, :]))

    def solve(p, z):
        A = np.vstack([J * z_max[None, :] / scale, np.sqrt(reg) * np.eye(m)])
        b = np.concatenate([(target - p) / scale + J @ z / scale, np.zeros(m)])
        res = lsq_linear(A, b, bounds=(0.0, 1.0))
        return res.x * z_max

    z = np.clip(z0 if z_init is None else np.asarray(z_init, dtype=np.float64), 0, z_max)
    p = p0 + J @ (z - z0)
    z = solve(p, z)
    p = p0 + J @ (z - z0)
    info = {"iterations": 0, "linear_error_m": float(np.linalg.norm(p - target))}
    if model is not None:
        from .equilibrium import solve_equilibrium

        u = None
        for it in range(1, iters + 1):
            eq = solve_equilibrium(model, material, z, gravity, u0=u)
            u = eq.u
            p = np.asarray(model.marker_positions(u))[i]
            err = float(np.linalg.norm(p - target))
            info.update(iterations=it, error_m=err)
            info.setdefault("history", []).append(err)
            if err <= tol:
                break
            z = solve(p, z)
        info["u"] = u
    else:
        info["error_m"] = info["linear_error_m"]
    return z, p, info


def curled_target(lin, *, z_max=None, fraction: float = 0.5, azimuth_deg: float = 30.0):
    """A default reachable "curled" tip target: the linear static tip position for the pressures
    fraction * z_max * max(0, cos(angle)) on every cavity, the angle being between the cavity's lateral tip push and
    a direction ``azimuth_deg`` from the strongest cavity's (so two neighbouring cavity columns share the work)."""
    m = lin.H.shape[0]
    z_max = np.full(m, 40e3) if z_max is None else np.broadcast_to(np.asarray(z_max, dtype=np.float64), (m,))
    i = _tip_index(list(lin.marker_names))
    J = _static_gain(lin)[3 * i:3 * i + 3]
    lat = J[:2] * z_max[None, :]
    j = int(np.argmax(np.linalg.norm(lat, axis=0)))
    a = np.deg2rad(azimuth_deg)
    d0 = lat[:, j] / np.linalg.norm(lat[:, j])
    u = np.array([np.cos(a) * d0[0] - np.sin(a) * d0[1], np.sin(a) * d0[0] + np.cos(a) * d0[1]])
    cos = (lat.T @ u) / np.maximum(np.linalg.norm(lat, axis=0), 1e-300)
    z = fraction * z_max * np.clip(cos, 0.0, None)
    tip0 = np.asarray(lin.markers_q0).reshape(-1, 3)[i]
    return tip0 + J @ z


def tracking_metrics(times, tip, ref, *, settle: bool = True, after: float = 0.0) -> dict:
    """ITAE (m s^2), 3 % settling time (s) and max error (m) of the tip error (module docstring)."""
    t = np.asarray(times, dtype=np.float64)
    e = np.linalg.norm(np.asarray(tip) - np.asarray(ref), axis=1)
    if not np.all(np.isfinite(e)):
        raise SoftjaxError("tracking metrics: non-finite tip positions")
    out = {"itae": float(np.trapezoid(t * e, t)) if hasattr(np, "trapezoid") else float(np.trapz(t * e, t))}
    if settle:
        thr = 0.03 * e[0]
        outside = np.nonzero(e > thr)[0]
        if len(outside) == 0:
            ts = 0.0
        elif outside[-1] == len(e) - 1:
            ts = None
        else:
            ts = float(t[outside[-1] + 1])
        out["settling_time_s"] = ts
    else:
        out["settling_time_s"] = None
    mask = t >= after - 1e-12
    out["max_error_m"] = float(e[mask].max())
    out["initial_error_m"] = float(e[0])
    return out


def _improvement(o, c):
    if o is None or c is None or not o:
        return None
    return 100.0 * (o - c) / o


@dataclasses.dataclass
class ExperimentResult:
    task: str
    plant: str
    times: np.ndarray
    reference: np.ndarray  # (T, 3) tip reference, m
    open_tip: np.ndarray  # (T, 3)
    closed_tip: np.ndarray
    closed_pressures: np.ndarray  # (S, m) at the controller samples
    sample_times: np.ndarray
    open_pressures: np.ndarray  # (T, m)
    metrics: dict
    seconds: float
    open_markers: np.ndarray | None = None
    closed_markers: np.ndarray | None = None
    closed_trajectory: object = None  # dynamics.Trajectory (states every keep_states steps, for VTU series)

    def to_json(self) -> dict:
        return self.metrics


def _plant(lin, plant, dt, model=None, material=None):
    from .dynamics import LinearSimulator, NonlinearSimulator

    if plant == "linear":
        return LinearSimulator(lin, dt)
    if plant == "nonlinear":
        if model is None:
            raise SoftjaxError("the nonlinear plant needs the FE model (robot)")
        q0u = (np.asarray(lin.q0) - np.asarray(lin.rest)).reshape(-1)[lin.free_dofs]
        return NonlinearSimulator(model, dt, material=material, alpha=lin.alpha, beta=lin.beta,
                                  reference_u=q0u, reference_z=np.asarray(lin.z0))
    raise SoftjaxError(f"unknown plant {plant!r} (linear, nonlinear)")


def run_experiment(lin, ctrl, task: str, plant: str = "linear", *, model=None, material=None, dt: float | None = None,
                   duration: float | None = None, z_curled=None, target=None, radius: float | None = None,
                   period: float = 4.0, periods: int = 2, noise: float = 0.0, seed: int = 0,
                   progress: bool = False, keep_states: int | None = None) -> ExperimentResult:
    """One experiment, open loop and closed loop, on the full-order plant (eq. 19 linear, eq. 1 nonlinear).

    to-rest: start at the plant's equilibrium under z_curled, command z = 0 (rest); to-curled: start at rest,
    command z_curled. Open loop: a pressure step; closed loop: the controller with reference (u_ref, x_ref) =
    the target input and the ROM's equilibrium. circle: tip reference on a horizontal circle of ``radius``
    around the rest tip (radius ramped in over the first period), quasi-static feedforward from inverse statics
    on the linearization, open loop = feedforward, closed loop = feedforward + feedback about the quasi-static
    ROM state. ``noise``: standard deviation (m) of marker noise seen by the controller."""
    from .schedule import PressureSchedule

    if task not in TASKS:
        raise SoftjaxError(f"unknown task {task!r} ({', '.join(TASKS)})")
    t_start = time.perf_counter()
    m = lin.H.shape[0]
    h = ctrl.h
    dt = h if dt is None else float(dt)
    names = list(lin.actuator_names)
    tip_i = _tip_index(list(lin.marker_names))
    rom = ctrl.rom
    if rom is None:
        raise SoftjaxError("controller file has no ROM (needed for the reference state)")
    sim = _plant(lin, plant, dt, model, material)
    rng = np.random.default_rng(seed)
    z0 = np.asarray(lin.z0, dtype=np.float64)

    def equilibrium_tip(z):
        if plant == "linear":
            d = sim.equilibrium(z)
            return (np.asarray(lin.markers_q0) + lin.C[:, lin.n:] @ d).reshape(-1, 3), {"d0": d}
        from .equilibrium import solve_equilibrium

        eq = solve_equilibrium(model, sim.material, z, np.asarray(sim.g), u0=sim.reference_u)
        return np.asarray(model.marker_positions(eq.u)), {"u0": eq.u}

    if task in ("to-rest", "to-curled"):
        if z_curled is None:
            tgt = curled_target(lin, z_max=ctrl.z_max) if target is None else np.asarray(target)
            z_curled, _, _ = inverse_statics(lin, tgt, model=model if plant == "nonlinear" else None,
                                             material=material, gravity=getattr(sim, "g", None), z_max=ctrl.z_max)
        z_curled = np.asarray(z_curled, dtype=np.float64)
        z_from, z_to = (z_curled, z0) if task == "to-rest" else (z0, z_curled)
        duration = 8.0 if duration is None else float(duration)
        y_target, _ = equilibrium_tip(z_to)
        y_from, init = equilibrium_tip(z_from)
        sched = PressureSchedule.constant(z_to, names)
        u_ref = z_to - z0
        xi_ref = ctrl.steady_state(u_ref, y_target)
        reference = lambda t: (u_ref, xi_ref)  # noqa: E731
        xi0 = ctrl.steady_state(z_from - z0, y_from)
        ref_fn = None
        after = 0.0
    else:
        duration = period * (periods + 1) if duration is None else float(duration)
        if radius is None:
            radius = 0.4 * float(np.linalg.norm((curled_target(lin, z_max=ctrl.z_max)
                                                 - np.asarray(lin.markers_q0).reshape(-1, 3)[tip_i])[:2]))
        z_rest = z0
        y_rest, init = equilibrium_tip(z_rest)
        c = y_rest[tip_i]
        w = 2 * np.pi / period

        def ref_fn(t):
            t = np.asarray(t, dtype=np.float64)
            s = np.clip(t / period, 0, 1)
            s = s * s * (3 - 2 * s)  # smoothstep ramp-in of the radius over the first period
            return c[None, :] + radius * s[:, None] * np.stack([np.cos(w * t), np.sin(w * t), 0 * t], axis=1)

        tg = np.arange(0.0, duration + 0.5 * h, min(0.05, period / 40))
        P = ref_fn(tg)
        Z = np.empty((len(tg), m))
        zprev = None
        p_lin0 = np.asarray(lin.markers_q0).reshape(-1, 3)[tip_i]
        for j, p in enumerate(P):
            # feedforward relative to the linear model's own rest tip (its q0 is the nonlinear rest equilibrium)
            Z[j], _, _ = inverse_statics(lin, p - c + p_lin0, z_max=ctrl.z_max, z_init=zprev)
            zprev = Z[j]
        sched = PressureSchedule.from_dict(tg, {n: Z[:, i] for i, n in enumerate(names)}, names,
                                           interpolation="linear")
        U = Z - z0[None, :]
        G = _static_gain(lin)
        Y = np.asarray(lin.markers_q0)[None, :] + U @ G.T  # quasi-static marker positions (linear model)
        Xs = np.array([ctrl.steady_state(u, y) for u, y in zip(U, Y)])
        k = rom.k
        Xs[:, :k] = np.gradient(Xs[:, k:2 * k], tg, axis=0)  # x_r = (v_r, d_r): velocity of the reference

        def reference(t):
            j = int(np.clip(np.searchsorted(tg, t, side="right") - 1, 0, len(tg) - 2))
            a = (t - tg[j]) / (tg[j + 1] - tg[j])
            return (1 - a) * U[j] + a * U[j + 1], (1 - a) * Xs[j] + a * Xs[j + 1]

        xi0 = ctrl.steady_state(np.zeros(m), y_rest)
        after = period

    kw = {"d0": init["d0"]} if plant == "linear" else {"u0": init["u0"]}  # start at the plant's own equilibrium
    # open loop
    tr_o = sim.run(sched, duration, progress=progress, **kw)
    # closed loop
    ctrl.reset(xi0, reference)
    fb = ctrl.feedback()
    if noise > 0:
        base = fb

        def fb(t, y):  # noqa: F811
            return base(t, np.asarray(y) + noise * rng.standard_normal(np.shape(y)))

    tr_c = sim.run(sched, duration, progress=progress, feedback=fb, stride=keep_states, **kw)
    times = tr_o.times
    if ref_fn is None:
        ref = np.repeat(y_target[tip_i][None, :], len(times), axis=0)
    else:
        ref = ref_fn(times)
    settle = ref_fn is None
    mo = tracking_metrics(times, tr_o.markers[:, tip_i], ref, settle=settle, after=after)
    mc = tracking_metrics(times, tr_c.markers[:, tip_i], ref, settle=settle, after=after)
    zc = np.array(ctrl.log_z)
    metrics = {
        "task": task, "plant": plant,
        "open_loop": mo, "closed_loop": mc,
        "improvement_percent": {"itae": _improvement(mo["itae"], mc["itae"]),
                                "settling_time": _improvement(mo["settling_time_s"], mc["settling_time_s"]),
                                "max_error": _improvement(mo["max_error_m"], mc["max_error_m"])},
        "dt_s": dt, "control_period_s": h, "duration_s": duration,
        "pressure_min_pa": float(zc.min()), "pressure_max_pa": float(zc.max()),
        "saturated_fraction": float(np.mean((zc <= 0.0) | (zc >= ctrl.z_max[None, :]))),
        "noise_m": noise,
    }
    if task != "circle":
        metrics["z_curled_pa"] = [float(x) for x in z_curled]
        metrics["step_m"] = float(np.linalg.norm(tr_o.markers[0, tip_i] - ref[0]))
    else:
        metrics["radius_m"] = float(radius)
        metrics["period_s"] = float(period)
    return ExperimentResult(task, plant, times, ref, tr_o.markers[:, tip_i], tr_c.markers[:, tip_i], zc,
                            np.array(ctrl.log_t), sched.sample(times), metrics, time.perf_counter() - t_start,
                            tr_o.markers, tr_c.markers, tr_c if keep_states else None)


def plot_experiment(res: ExperimentResult, path, *, title: str | None = None):
    """Tip position (mm, relative to the reference at t = 0) open vs closed loop, the error, and the closed-loop
    pressures (kPa), like the paper's Figs. 7-9."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = res.times
    o = res.reference[0]
    fig, ax = plt.subplots(3, 1, figsize=(7.5, 8.5), sharex=True)
    for j, (c, col) in enumerate(zip("xyz", ("tab:red", "tab:blue", "tab:olive"))):
        ax[0].plot(t, (res.open_tip[:, j] - o[j]) * 1e3, "--", color=col, lw=1, label=f"{c} open loop")
        ax[0].plot(t, (res.closed_tip[:, j] - o[j]) * 1e3, "-", color=col, lw=1.5, label=f"{c} closed loop")
        ax[0].plot(t, (res.reference[:, j] - o[j]) * 1e3, ":", color="k", lw=0.8)
    ax[0].set_ylabel("tip position - reference(0) [mm]")
    ax[0].legend(ncol=3, fontsize=7)
    eo = np.linalg.norm(res.open_tip - res.reference, axis=1) * 1e3
    ec = np.linalg.norm(res.closed_tip - res.reference, axis=1) * 1e3
    ax[1].plot(t, eo, "--", label="open loop")
    ax[1].plot(t, ec, label="closed loop")
    if res.task != "circle":
        ax[1].axhline(0.03 * eo[0], color="gray", lw=0.8, ls=":", label="3 % band")
    ax[1].set_ylabel("tip error |e| [mm]")
    ax[1].legend(fontsize=8)
    ax[2].step(res.sample_times, res.closed_pressures / 1e3, where="post", lw=0.8)
    ax[2].set_ylabel("closed-loop pressures [kPa]")
    ax[2].set_xlabel("time [s]")
    m = res.metrics
    fig.suptitle(title or f"{res.task}, {res.plant} full-order plant: ITAE "
                 f"{m['open_loop']['itae'] * 1e3:.3g} -> {m['closed_loop']['itae'] * 1e3:.3g} mm s^2")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
