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

from .dynamics import LinearSimulator, NonlinearSimulator
from .equilibrium import solve_equilibrium
from .errors import SoftjaxError
from .robot import tip_marker
from .schedule import PressureSchedule

__all__ = ["inverse_statics", "tracking_metrics", "curled_target", "curled_pressures", "curl_direction",
           "static_gain", "ExperimentResult", "run_experiment", "plot_experiment", "mismatch_study",
           "TASKS", "PLANTS"]

TASKS = ("to-rest", "to-curled", "circle")
FEEDFORWARDS = ("quasi-static", "dynamic", "iterated")
ITERATED_LOWPASS_HZ = 1.5  # the iterated feedforward's Q-filter (Hz)
PLANTS = ("linear", "nonlinear")


def _tip_index(lin) -> int:
    """Row block of the tracked marker (:func:`softjax.robot.tip_marker`) in the linearization's markers."""
    return list(lin.marker_names).index(tip_marker(lin.marker_names))


def static_gain(lin) -> np.ndarray:
    """Marker displacement per pressure (p x m, m/Pa) of the linearization: C_d K^-1 H^T
    (:meth:`Linearization.static_gain <softjax.linearize.Linearization.static_gain>`, cached on ``lin``)."""
    return lin.static_gain()


def inverse_statics(lin, target, *, model=None, material=None, gravity=None, z_max=None, marker: str = "tip",
                    reg: float = 1e-4, iters: int = 8, tol: float = 1e-5, z_init=None, axes=(0, 1, 2), u0=None):
    """Pressures 0 <= z <= z_max putting ``marker`` at ``target`` (m, model frame).

    Bounded least squares (scipy lsq_linear) on the linearization's static gain J, min |J dz + p(z) - target|^2 +
    reg |z / z_max|^2 over the coordinates ``axes`` (default x, y, z; (0, 1): horizontal position only); with
    ``model`` given, iterated on the nonlinear equilibrium p(z) (a Gauss-Newton with the linear J, stopping at
    |p(z) - target| <= tol on those axes; ``u0``: the first equilibrium's Newton start). Returns (z, position
    reached, info)."""
    from scipy.optimize import lsq_linear

    m = lin.H.shape[0]
    z_max = _zmax(lin, z_max)
    target = np.asarray(target, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(target)):
        raise SoftjaxError(f"inverse statics: target {target} is not finite")
    i = lin.marker_names.index(marker) if marker in lin.marker_names else None
    if i is None:
        raise SoftjaxError(f"inverse statics: no marker {marker!r} (markers: {', '.join(lin.marker_names)})")
    ax = list(axes)
    Jall = static_gain(lin)
    J = Jall[3 * i:3 * i + 3]
    p0 = np.asarray(lin.markers_q0).reshape(-1, 3)[i]
    z0 = np.asarray(lin.z0, dtype=np.float64)
    scale = np.max(np.abs(J * z_max[None, :]))

    def solve(p, z):
        A = np.vstack([J[ax] * z_max[None, :] / scale, np.sqrt(reg) * np.eye(m)])
        b = np.concatenate([(target - p)[ax] / scale + J[ax] @ z / scale, np.zeros(m)])
        res = lsq_linear(A, b, bounds=(0.0, 1.0))
        return res.x * z_max

    z = np.clip(z0 if z_init is None else np.asarray(z_init, dtype=np.float64), 0, z_max)
    p = p0 + J @ (z - z0)
    z = solve(p, z)
    p = p0 + J @ (z - z0)
    info = {"iterations": 0, "linear_error_m": float(np.linalg.norm((p - target)[ax]))}
    if model is not None:
        u = u0
        for it in range(1, iters + 1):
            eq = solve_equilibrium(model, material, z, gravity, u0=u)
            u = eq.u
            p = np.asarray(model.marker_positions(u))[i]
            err = float(np.linalg.norm((p - target)[ax]))
            info.update(iterations=it, error_m=err)
            info.setdefault("history", []).append(err)
            if err <= tol:
                break
            z = solve(p, z)
        info["u"] = u
    else:
        info["error_m"] = info["linear_error_m"]
    return z, p, info


def _lateral_push(lin, z_max):
    """Tip lateral (x, y) displacement per cavity at its max pressure on the linear static gain: (2, m) m."""
    i = _tip_index(lin)
    J = static_gain(lin)[3 * i:3 * i + 3]
    return J[:2] * z_max[None, :], J


def _zmax(lin, z_max):
    m = lin.H.shape[0]
    return np.full(m, 40e3) if z_max is None else np.broadcast_to(np.asarray(z_max, dtype=np.float64), (m,))


def curl_direction(lin, *, z_max=None, azimuth_deg: float = 45.0) -> np.ndarray:
    """Unit (x, y) direction of the curled pose: ``azimuth_deg`` from the strongest cavity's lateral tip push
    (towards its neighbouring cavity column), in the model frame."""
    lat, _ = _lateral_push(lin, _zmax(lin, z_max))
    j = int(np.argmax(np.linalg.norm(lat, axis=0)))
    d0 = lat[:, j] / np.linalg.norm(lat[:, j])
    # rotate towards the neighbouring column with the larger push at +/- 90 deg
    a = np.deg2rad(azimuth_deg)
    best = None
    for sgn in (1.0, -1.0):
        c, sn = np.cos(sgn * a), np.sin(sgn * a)
        u = np.array([c * d0[0] - sn * d0[1], sn * d0[0] + c * d0[1]])
        score = float(np.sum(np.clip(lat.T @ u, 0, None)))
        if best is None or score > best[0] + 1e-12 * abs(score):
            best = (score, u)
    return best[1]


def curled_pressures(lin, *, z_max=None, fraction: float = 1.0, azimuth_deg: float = 45.0) -> np.ndarray:
    """The "curled" pose's pressures (Pa): every cavity whose lateral tip push points within 90 deg of the curl
    direction (:func:`curl_direction`) at ``fraction`` * max_pressure * cos(angle) / max cos, the others at 0.
    With 45 deg the two neighbouring cavity columns of all three segments share the work equally."""
    zm = _zmax(lin, z_max)
    lat, _ = _lateral_push(lin, zm)
    u = curl_direction(lin, z_max=zm, azimuth_deg=azimuth_deg)
    cos = (lat.T @ u) / np.maximum(np.linalg.norm(lat, axis=0), 1e-300)
    w = np.clip(cos, 0.0, None)
    w = np.where(w > 1e-6, w, 0.0)
    return fraction * zm * w / w.max()


def curled_target(lin, *, z_max=None, fraction: float = 1.0, azimuth_deg: float = 45.0):
    """Tip position of :func:`curled_pressures` on the linear static gain (m, model frame)."""
    i = _tip_index(lin)
    J = static_gain(lin)[3 * i:3 * i + 3]
    z = curled_pressures(lin, z_max=z_max, fraction=fraction, azimuth_deg=azimuth_deg)
    tip0 = np.asarray(lin.markers_q0).reshape(-1, 3)[i]
    return tip0 + J @ (z - np.asarray(lin.z0, dtype=np.float64))


def tracking_metrics(times, tip, ref, *, settle: bool = True, after: float = 0.0, axes=(0, 1, 2)) -> dict:
    """ITAE (m s^2), 3 % settling time (s) and max error (m) of the tip error (module docstring); ``axes``: the
    coordinates the error is measured in ((0, 1): horizontal, as the paper's Fig. 9)."""
    t = np.asarray(times, dtype=np.float64)
    e = np.linalg.norm((np.asarray(tip) - np.asarray(ref))[:, list(axes)], axis=1)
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
    out["final_error_m"] = float(e[-1])
    return out


def _valve(command, tau, h, z_init):
    """Feedback wrapper: the applied pressures follow ``command(t, y)`` through the exact discretisation (step h)
    of the first-order lag tau dz/dt = z_cmd - z, from ``z_init``."""
    c = 1.0 - np.exp(-h / tau)
    state = {"z": np.array(z_init, dtype=np.float64)}

    def f(t, y):
        state["z"] = state["z"] + c * (np.asarray(command(t, y), dtype=np.float64) - state["z"])
        return state["z"].copy()

    return f


def _n_times(duration, dt):
    return int(round(duration / dt)) + 1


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
    open_trajectory: object = None  # dynamics.Trajectory of the open-loop run (reusable: run_experiment(open_loop=))
    actuator_names: tuple = ()  # the columns of the pressure arrays

    def to_json(self) -> dict:
        return self.metrics


def _plant(lin, plant, dt, model=None, material=None, mismatch=None):
    if plant == "linear":
        if mismatch:
            raise SoftjaxError("plant mismatch (E, damping factors) needs the nonlinear plant")
        return LinearSimulator(lin, dt)
    if plant == "nonlinear":
        if model is None:
            raise SoftjaxError("the nonlinear plant needs the FE model (robot)")
        q0u = (np.asarray(lin.q0) - np.asarray(lin.rest)).reshape(-1)[lin.free_dofs]
        if mismatch:  # the plant differs from the controller's model: its own material, damping, rest state
            mat = (material if material is not None else model.robot.material)
            mat = mat._replace(young_modulus=mat.young_modulus * mismatch.get("E", 1.0))
            d = mismatch.get("damping", 1.0)
            return NonlinearSimulator(model, dt, material=mat, alpha=lin.alpha * d, beta=lin.beta * d,
                                      reference_z=np.asarray(lin.z0))
        return NonlinearSimulator(model, dt, material=material, alpha=lin.alpha, beta=lin.beta,
                                  reference_u=q0u, reference_z=np.asarray(lin.z0))
    raise SoftjaxError(f"unknown plant {plant!r} (linear, nonlinear)")


def _iterated_circle_feedforward(lin, ctrl, plant, dt, model, material, mismatch, sim, init_model, dyn_ff, tg, P,
                                 duration, period, tip_i):
    """The circle's ``"iterated"`` feedforward: :func:`softjax.control.feedforward.iterated_feedforward` of the
    controller's dynamic feedforward on the controller's full-order model (the plant without its mismatch), from
    the model's rest equilibrium (``init_model``); cached on the controller per (model, plant kind, dt, reference),
    so the mismatch study's plants reuse it."""
    import weakref

    from .control.feedforward import iterated_feedforward

    key = (id(model), plant, float(dt), None if material is None else tuple(float(x) for x in material),
           hash(np.asarray(tg).tobytes()), hash(np.rint(np.asarray(P) / 1e-9).astype(np.int64).tobytes()))
    cache = ctrl.__dict__.setdefault("_feedforward_cache", {})
    hit = cache.get(key)
    if hit is not None and hit[0]() is model:  # (an id can be reused by a later model once this one is gone)
        return hit[1]
    # the controller's model: the plant without its mismatch (nominal material and damping)
    msim = _plant(lin, plant, dt, model, material, None) if mismatch else sim
    start = dict(init_model)
    names = list(lin.actuator_names)
    runs = {}

    def simulate(Z):
        sc = PressureSchedule.from_dict(tg, {n: Z[:, i] for i, n in enumerate(names)}, names, interpolation="linear")
        tr = msim.run(sc, duration, **start)
        Yt = tr.markers.reshape(len(tr.times), -1)
        runs[id(Z)] = (tr.times, Yt)
        return np.stack([np.interp(tg, tr.times, Yt[:, j]) for j in range(Yt.shape[1])], axis=1)

    # Q-filter at 1.5 Hz: below the arm's first mode (2.0-2.4 Hz), 6x the circle's frequency
    Z, Y, info = iterated_feedforward(dyn_ff, simulate, P, tip_row=tip_i, axes=(0, 1), times=tg, after=period,
                                      lowpass_hz=ITERATED_LOWPASS_HZ)
    out = (Z, Y, info, runs[id(Z)])
    cache[key] = (weakref.ref(model) if model is not None else (lambda: None), out)  # linear plant: no model
    return out


def run_experiment(lin, ctrl, task: str, plant: str = "linear", *, model=None, material=None, dt: float | None = None,
                   duration: float | None = None, z_curled=None, target=None, radius: float | None = None,
                   center_offset: float | None = None, curl_fraction: float = 1.0, period: float = 4.0,
                   periods: int = 2, noise: float = 0.0, seed: int = 0,
                   progress: bool = False, keep_states: int | None = None, open_loop=None,
                   valve_time_constant: float = 0.0, feedforward: str = "quasi-static",
                   plant_mismatch: dict | None = None) -> ExperimentResult:
    """One experiment, open loop and closed loop, on the full-order plant (eq. 19 linear, eq. 1 nonlinear).

    to-rest: start at the plant's equilibrium under z_curled, command z = 0 (rest); to-curled: start at rest,
    command z_curled (default :func:`curled_pressures` with ``curl_fraction``; or inverse statics to ``target``).
    The target pose is the plant's own equilibrium under the commanded pressures. Open loop: a pressure step;
    closed loop: the controller with reference (u_ref, x_ref) = the target input and the ROM's equilibrium.
    circle: "towards one side of the resting arm pose" (paper §IV-B.3): a horizontal circle of ``radius`` whose
    centre lies ``center_offset`` from the rest tip in the curl direction (:func:`curl_direction`); the reference
    spirals out from the rest tip onto the circle over the first period, then goes round ``periods`` times.
    Quasi-static feedforward from inverse statics of the horizontal tip position on the linearization (the
    controller's own model); open loop = feedforward, closed loop = feedforward + feedback about the quasi-static
    ROM state; the circle's error is the horizontal (x, y) tip error, as in the paper's Fig. 9.
    ``noise``: standard deviation (m) of marker noise seen by the controller. ``open_loop``: the open-loop
    trajectory of an earlier run of the same task, plant and settings (``result.open_trajectory``), reused instead
    of simulated again (e.g. to compare two controllers). ``valve_time_constant`` (s): the cavity pressures follow
    the commanded ones (open-loop schedule or controller output) through a first-order lag, the proportional
    valves' and tubing's response; 0 = ideal valves. The controller's observer is not told (unmodelled).
    ``feedforward`` (circle): ``"quasi-static"`` (inverse statics at each reference sample), ``"dynamic"`` (the
    controller's reduced inverse dynamics with the full-order static correction,
    :mod:`softjax.control.feedforward`) or ``"iterated"`` (that one corrected by iterative learning on the
    controller's full-order model, :func:`~softjax.control.feedforward.iterated_feedforward`; the plant's
    mismatch is not seen by it). ``plant_mismatch`` (nonlinear plant only): ``{"E": f_E, "damping": f_d}``
    scales the plant's Young's modulus and both Rayleigh coefficients against the controller's model; targets
    (the pose tasks' target tip, the circle's rest tip) then come from the controller's model, while the plant
    starts from its own equilibrium."""
    if task not in TASKS:
        raise SoftjaxError(f"unknown task {task!r} ({', '.join(TASKS)})")
    t_start = time.perf_counter()
    m = lin.H.shape[0]
    h = ctrl.h
    dt = h if dt is None else float(dt)
    names = list(lin.actuator_names)
    tip_i = _tip_index(lin)
    rom = ctrl.rom
    if rom is None:
        raise SoftjaxError("controller file has no ROM (needed for the reference state)")
    if feedforward not in FEEDFORWARDS:
        raise SoftjaxError(f"unknown feedforward {feedforward!r} ({', '.join(FEEDFORWARDS)})")
    mismatch = {k: float(v) for k, v in (plant_mismatch or {}).items()}
    if set(mismatch) - {"E", "damping"} or any(not v > 0 for v in mismatch.values()):
        raise SoftjaxError(f"plant mismatch {plant_mismatch!r}: give positive factors for 'E' and/or 'damping'")
    mismatch = {k: v for k, v in mismatch.items() if v != 1.0}
    sim = _plant(lin, plant, dt, model, material, mismatch)
    rng = np.random.default_rng(seed)
    z0 = np.asarray(lin.z0, dtype=np.float64)

    def equilibrium_tip(z, of="plant"):
        """Markers (markers, 3) m at the equilibrium under z of the plant, or ("model") of the controller's model."""
        if plant == "linear":
            d = sim.equilibrium(z)
            return (np.asarray(lin.markers_q0) + lin.C[:, lin.n:] @ d).reshape(-1, 3), {"d0": d}
        mat = material if (of == "model" and mismatch) else sim.material
        eq = solve_equilibrium(model, mat, z, np.asarray(sim.g), u0=sim.reference_u)
        return np.asarray(model.marker_positions(eq.u)), {"u0": eq.u}

    if task in ("to-rest", "to-curled"):
        if z_curled is None and target is None:
            z_curled = curled_pressures(lin, z_max=ctrl.z_max, fraction=curl_fraction)
        elif z_curled is None:
            z_curled, _, _ = inverse_statics(lin, np.asarray(target), model=model if plant == "nonlinear" else None,
                                             material=material, gravity=getattr(sim, "g", None), z_max=ctrl.z_max)
        z_curled = np.asarray(z_curled, dtype=np.float64)
        z_from, z_to = (z_curled, z0) if task == "to-rest" else (z0, z_curled)
        duration = 8.0 if duration is None else float(duration)
        y_target, _ = equilibrium_tip(z_to, "model")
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
        reach = float(np.linalg.norm((curled_target(lin, z_max=ctrl.z_max, fraction=curl_fraction)
                                      - np.asarray(lin.markers_q0).reshape(-1, 3)[tip_i])[:2]))
        radius = 0.25 * reach if radius is None else float(radius)
        center_offset = 1.25 * radius if center_offset is None else float(center_offset)
        if radius <= 0 or center_offset < 0:
            raise SoftjaxError(f"circle: radius {radius} m must be > 0 and centre offset {center_offset} m >= 0")
        z_rest = z0
        y_rest, init = equilibrium_tip(z_rest)
        y_rest_model, init_model = equilibrium_tip(z_rest, "model") if mismatch else (y_rest, init)
        rest_tip = y_rest_model[tip_i]
        dirn = curl_direction(lin, z_max=ctrl.z_max)
        c = rest_tip + center_offset * np.array([dirn[0], dirn[1], 0.0])
        phi0 = np.arctan2(-dirn[1], -dirn[0])  # start on the circle's point nearest the rest tip
        w = 2 * np.pi / period

        def ref_fn(t):
            t = np.asarray(t, dtype=np.float64)
            s = np.clip(t / period, 0, 1)
            s = s * s * (3 - 2 * s)  # smoothstep: spiral out from the rest tip onto the circle over one period
            ph = phi0 + w * t
            circ = c[None, :] + radius * np.stack([np.cos(ph), np.sin(ph), 0 * t], axis=1)
            return rest_tip[None, :] + s[:, None] * (circ - rest_tip[None, :])

        tg = np.arange(0.0, duration + 0.5 * h, min(0.05, period / 40))
        P = ref_fn(tg)
        p_lin0 = np.asarray(lin.markers_q0).reshape(-1, 3)[tip_i]
        ff_info = {}
        if hasattr(ctrl, "quasi_static"):  # scheduled: blend of the points' own
            dyn_ff = lambda targets: ctrl.dynamic_feedforward(tg, targets)  # noqa: E731
        else:  # relative to the linear model's own rest tip, as the quasi-static one
            G_lin = static_gain(lin)
            dyn_ff = lambda targets: ctrl.dynamic_feedforward(tg, targets - rest_tip + p_lin0,  # noqa: E731
                                                              static_gain=G_lin)
        model_run = None
        if feedforward == "iterated":
            Z, Y, ff_info, model_run = _iterated_circle_feedforward(lin, ctrl, plant, dt, model, material, mismatch,
                                                                    sim, init_model, dyn_ff, tg, P, duration, period,
                                                                    tip_i)
        elif feedforward == "dynamic":
            Z, Y, ff_info = dyn_ff(P)
        elif hasattr(ctrl, "quasi_static"):  # scheduled: the blend of the points' local inverse statics
            Z, Y = ctrl.quasi_static(P)
        else:
            Z = np.empty((len(tg), m))
            zprev = None
            for j, p in enumerate(P):
                # feedforward relative to the linear model's own rest tip (its q0 is the nonlinear rest equilibrium)
                Z[j], _, _ = inverse_statics(lin, p - rest_tip + p_lin0, z_max=ctrl.z_max, z_init=zprev, axes=(0, 1))
                zprev = Z[j]
            G = static_gain(lin)
            Y = np.asarray(lin.markers_q0)[None, :] + (Z - z0[None, :]) @ G.T  # quasi-static markers (linear model)
        sched = PressureSchedule.from_dict(tg, {n: Z[:, i] for i, n in enumerate(names)}, names,
                                           interpolation="linear")
        U = Z - z0[None, :]
        xi0 = ctrl.steady_state(np.zeros(m), y_rest)  # the observer starts from the measured rest
        after = period
        # u_ref at the sample t is the pressure the open loop applies over the step after it, schedule(t + dt)
        # (the simulators apply a sample's command over the next step)
        if model_run is None:
            Xs = ctrl.reference_trajectory(tg, U, Y)  # observer fixed points, x_r's velocity from d/dt of its d_r

            def interp(A, t):
                j = int(np.clip(np.searchsorted(tg, t, side="right") - 1, 0, len(tg) - 2))
                a = min((t - tg[j]) / (tg[j + 1] - tg[j]), 1.0)
                return (1 - a) * A[j] + a * A[j + 1]

            def reference(t):
                return interp(U, t + dt), interp(Xs, t)
        else:
            # the reference state: the observer run along the model's own trajectory under the schedule (the
            # pressure z_j = schedule(t_j + dt) the open loop applies over the step after the sample t_j, the
            # model's markers at t_j), so that on a plant equal to the model the closed loop is the open loop
            tm, Ym = model_run
            tj = np.arange(0.0, duration + 0.5 * h, h)
            Yj = np.stack([np.interp(tj, tm, Ym[:, c]) for c in range(Ym.shape[1])], axis=1)
            Zj = sched.sample(np.minimum(tj + dt, tg[-1]))
            Xj = ctrl.observer_trajectory(Zj, Yj, ctrl.steady_state(np.zeros(m), y_rest_model))
            Uj = Zj - z0[None, :]

            def reference(t):
                j = int(np.clip(np.rint(t / h), 0, len(tj) - 1))
                return Uj[j], Xj[j]

    kw = {"d0": init["d0"]} if plant == "linear" else {"u0": init["u0"]}  # start at the plant's own equilibrium
    if valve_time_constant < 0:
        raise SoftjaxError(f"valve time constant must be >= 0 s, got {valve_time_constant}")
    z_init = sched.sample([0.0])[0] if task == "circle" else (z_curled if task == "to-rest" else z0)
    # open loop
    if open_loop is not None:
        tr_o = open_loop
        if len(tr_o.times) != _n_times(duration, dt):
            raise SoftjaxError("run_experiment: the open_loop trajectory given has another duration or time step")
    elif valve_time_constant > 0:
        tr_o = sim.run(sched, duration, progress=progress, feedback=_valve(
            lambda t, y: sched.sample([t + dt])[0], valve_time_constant, dt, z_init), **kw)
    else:
        tr_o = sim.run(sched, duration, progress=progress, **kw)
    # closed loop
    ctrl.reset(xi0, reference)
    fb = ctrl.feedback()
    if noise > 0:
        base = fb

        def fb(t, y):  # noqa: F811
            return base(t, np.asarray(y) + noise * rng.standard_normal(np.shape(y)))

    if valve_time_constant > 0:
        fb = _valve(fb, valve_time_constant, dt, z_init)
    tr_c = sim.run(sched, duration, progress=progress, feedback=fb, stride=keep_states, **kw)
    times = tr_o.times
    if ref_fn is None:
        ref = np.repeat(y_target[tip_i][None, :], len(times), axis=0)
    else:
        ref = ref_fn(times)
    settle = ref_fn is None
    axes = (0, 1, 2) if settle else (0, 1)
    mo = tracking_metrics(times, tr_o.markers[:, tip_i], ref, settle=settle, after=after, axes=axes)
    mc = tracking_metrics(times, tr_c.markers[:, tip_i], ref, settle=settle, after=after, axes=axes)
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
        metrics["center_offset_m"] = float(np.linalg.norm((c - rest_tip)[:2]))
        metrics["center_m"] = [float(x) for x in c]
        metrics["period_s"] = float(period)
        metrics["error_axes"] = "xy"
        zff = sched.sample(times)
        metrics["feedforward_pressure_max_pa"] = float(zff.max())
        metrics["feedforward"] = feedforward
        if "max_error_m" in ff_info:
            metrics["feedforward_model_error_m"] = ff_info["max_error_m"]
        if "seconds" in ff_info:
            metrics["feedforward_seconds"] = ff_info["seconds"]
        if "failed" in ff_info:
            metrics["feedforward_stopped_by"] = ff_info["failed"]
        if "history_m" in ff_info:
            metrics["feedforward_iterations"] = ff_info["iterations"]
            metrics["feedforward_model_error_history_m"] = list(ff_info["history_m"])
    if mismatch:
        metrics["plant_mismatch"] = mismatch
    return ExperimentResult(task, plant, times, ref, tr_o.markers[:, tip_i], tr_c.markers[:, tip_i], zc,
                            np.array(ctrl.log_t), sched.sample(times), metrics, time.perf_counter() - t_start,
                            tr_o.markers, tr_c.markers, tr_c if keep_states else None, tr_o,
                            tuple(lin.actuator_names))


def mismatch_study(lin, ctrl, model, *, corners, noise: float = 2e-4, material=None, tasks=TASKS, done=None,
                   on_result=None, task_options: dict | None = None) -> list:
    """Robustness (issue 17): every task on the nonlinear plant whose Young's modulus and Rayleigh damping are
    ``corners`` [(f_E, f_damping), ...] times the controller's model, with ``noise`` (m) marker noise seen by the
    controller (:func:`run_experiment` with ``plant_mismatch``; ``task_options``: {task: its keywords}). ``done``: results of an earlier call (a list of
    entries as returned) skipped here; ``on_result(entries)`` after each task (checkpoint). Returns one entry per
    corner: {"E_factor", "damping_factor", "noise_m", <task>: metrics, "better_than_open_loop": {task: bool}} —
    better = closed-loop ITAE and (circle) max error below the open loop's. A task the plant cannot do (no
    equilibrium, a diverging Newton solve) gives {"error": message} and counts as not better."""
    entries = [dict(e) for e in (done or [])]
    for fE, fd in corners:
        e = next((x for x in entries if x["E_factor"] == fE and x["damping_factor"] == fd), None)
        if e is None:
            e = {"E_factor": float(fE), "damping_factor": float(fd), "noise_m": float(noise), "better_than_open_loop": {}}
            entries.append(e)
        for task in tasks:
            key = task.replace("-", "_")
            if key in e:
                continue
            try:
                r = run_experiment(lin, ctrl, task, "nonlinear", model=model, material=material, noise=noise,
                                   plant_mismatch={"E": fE, "damping": fd}, **(task_options or {}).get(task, {}))
            except SoftjaxError as err:  # e.g. a softer plant has no equilibrium at these pressures
                e[key] = {"error": str(err).splitlines()[0]}
                e["better_than_open_loop"][key] = False
                if on_result is not None:
                    on_result(entries)
                continue
            mt = r.metrics
            e[key] = mt
            better = mt["closed_loop"]["itae"] < mt["open_loop"]["itae"]
            if task == "circle":
                better = better and mt["closed_loop"]["max_error_m"] < mt["open_loop"]["max_error_m"]
            e["better_than_open_loop"][key] = bool(better)
            if on_result is not None:
                on_result(entries)
    return entries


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
    zc = np.asarray(res.closed_pressures)
    m_in = zc.shape[1] if zc.ndim == 2 else 1
    colors = plt.cm.tab20(np.linspace(0, 1, max(m_in, 1)))  # the cavity colours of the report's arm figure
    names = list(res.actuator_names) or [f"input {i + 1}" for i in range(m_in)]
    for i in range(m_in):
        ax[2].step(res.sample_times, zc.reshape(len(zc), -1)[:, i] / 1e3, where="post", lw=0.8, color=colors[i],
                   label=names[i].replace("cavity_", "c"))
    ax[2].legend(ncol=2 if m_in > 6 else 1, fontsize=6.5, title="cavity", title_fontsize=7, loc="upper left",
                 bbox_to_anchor=(1.005, 1.0), borderaxespad=0.0)  # outside the axes: no trace hidden
    ax[2].set_ylabel("closed-loop pressures [kPa]")
    ax[2].set_xlabel("time [s]")
    m = res.metrics
    fig.suptitle(title or f"{res.task}, {res.plant} full-order plant: ITAE "
                 f"{m['open_loop']['itae'] * 1e3:.3g} -> {m['closed_loop']['itae'] * 1e3:.3g} mm s^2")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
