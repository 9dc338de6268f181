"""Gain-scheduled (LPV) control across the workspace — the paper's future work (§V: "a Linear Parameter Varying
model"): frozen-point controllers at several equilibria, blended on the measured tip position.

At each scheduling point i (an equilibrium q0(z_i) under pressures z_i): the linearization (eq. 9), a reduced model
(its own lowest modes, or a common basis), the certified gain L_i and the observer F_i of eqs. 17-20
(:func:`~softjax.control.design.synthesize`), and the full-order static gain G_i = C K_i^-1 H_i^T.

Runtime (:class:`ScheduledController`): every point's observer runs at every sample on the same measurements y and
the same applied pressures z, so each point's ROM state is estimated in its own basis — no state transfer between
bases is needed. The applied pressures are the blend

    z = clip(sum_i w_i(s) z_i, 0, z_max),   z_i = z0_i + u_ref_i - L_i (x_hat_i - x_ref_i)   (eq. 18 at point i)

with Shepard (inverse-distance, power p) weights w_i(s) of the scheduling variable s = the measured tip's horizontal
position (x, y). The weights are continuous in s (w_i = 1 at point i) and every z_i is continuous in time, so the
command does not jump when the nearest point changes (bumpless by construction; tested). A target equilibrium
(z*, y*) is an exact equilibrium of the scheduled loop whatever the weights: each point's reference is its own
observer's fixed point at (z*, y*), where z_i = z*. The quasi-static feedforward of a trajectory is the same blend of
the points' bounded inverse statics on their own static gains (:meth:`ScheduledController.quasi_static`).

What is certified: each *frozen* loop (point i's controller on point i's full-order linearization) has the extended
energy certificate of eqs. 19-20 and is checked by its full-order rightmost eigenvalue. The scheduled loop on the
nonlinear plant has no common certificate: it is checked by simulation (the reproduce experiments).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from jaxtyping import Float

from .controller import SampledFeedback, scalar_info
from .errors import ControlError

__all__ = ["ScheduledController", "synthesize_scheduled", "scheduling_pressures"]


@dataclasses.dataclass(eq=False)
class ScheduledController(SampledFeedback):
    """Blend of frozen-point controllers (module docstring). ``points[0]`` defines the input convention of
    :meth:`steady_state` and ``reference`` (u = z - z0 with z0 = points[0].z0, as a single :class:`Controller`)."""

    points: list
    tips: Float[np.ndarray, "N 3"]  # tip position at each point's equilibrium (m, model frame)
    tip_row: int  # the tip marker's index among the markers
    power: float = 2.0
    axes: tuple = (0, 1)
    gains: np.ndarray | None = None  # (N, p, m) full-order static gains (m/Pa), for the quasi-static feedforward
    info: dict = dataclasses.field(default_factory=dict)
    point_info: list = dataclasses.field(default_factory=list)  # synthesize_scheduled's per-point numbers

    def __post_init__(self):
        if not self.points:
            raise ControlError("a scheduled controller needs at least one point")
        p0 = self.points[0]
        for i, p in enumerate(self.points):
            if p.L.shape[0] != p0.L.shape[0] or p.h != p0.h or p.Ca.shape[0] != p0.Ca.shape[0]:
                raise ControlError(f"scheduling point {i}: inputs, outputs or control period differ from point 0")
        self.tips = np.asarray(self.tips, dtype=np.float64).reshape(len(self.points), 3)
        if not self.power > 0:
            raise ControlError(f"scheduling weight power must be > 0, got {self.power}")
        sizes = [p.Aa.shape[0] for p in self.points]
        self._slices = [slice(a, b) for a, b in zip(np.cumsum([0] + sizes[:-1]), np.cumsum(sizes))]
        self.reset()

    # the single-point controller's interface (run_experiment, Simulator.run(feedback=...))
    @property
    def h(self) -> float:
        return self.points[0].h

    @property
    def z_max(self) -> np.ndarray:
        return self.points[0].z_max

    @property
    def z0(self) -> np.ndarray:
        return self.points[0].z0

    @property
    def rom(self):
        return self.points[0].rom

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def L(self) -> np.ndarray:
        return self.points[0].L

    def __getstate__(self):
        d = self.__dict__.copy()
        d.update(reference=None, _z=None, _next=0.0, log_t=[], log_z=[], log_xi=[], log_w=[])
        d.pop("_feedforward_cache", None)  # run-time schedules keyed by the model object's id
        return d

    def weights(self, s) -> np.ndarray:
        """Shepard weights w_i(s) (sum 1) of the scheduling variable s (tip position, m; only ``axes`` used)."""
        s = np.asarray(s, dtype=np.float64).reshape(-1)[:3]
        d = np.linalg.norm(self.tips[:, list(self.axes)] - s[list(self.axes)][None, :], axis=1)
        if self.n_points == 1:
            return np.ones(1)
        j = int(np.argmin(d))
        if d[j] <= 1e-12 * max(1.0, float(d.max())):
            w = np.zeros(self.n_points)
            w[j] = 1.0
            return w
        w = d ** -self.power
        return w / w.sum()

    def _stack(self):
        """The points' runtime matrices stacked (one update = a few matrix-vector products): the blended law
        z = z0 + u_ref - L_big (w_rep * (xi - xi_ref)) and the observers xi+ = A_big xi + B_big z + c_big + F_big (y - y0_i)_i
        with A_big = blockdiag(A_a,i - F_i C_a,i), c_big_i = -B_a,i z0_i, F_big = blockdiag(F_i) on the stacked
        y - y0_i."""
        n = self._slices[-1].stop
        m = len(self.z0)
        L = np.zeros((m, n))
        A = np.zeros((n, n))
        for p, sl in zip(self.points, self._slices):
            L[:, sl.start:sl.start + p.r] = p.L
            if p.disturbance_compensation:
                L[:, sl.start + p.r:sl.stop] = p.Bv_pinv
            A[sl, sl] = p.Aa - p.F @ p.Ca
        self._L, self._A = L, A
        self._B = np.vstack([p.Ba for p in self.points])
        npy = self.points[0].F.shape[1]
        self._F = np.zeros((n, len(self.points) * npy))  # blockdiag(F_i), applied to (y - y0_i) stacked
        for i, (p, sl) in enumerate(zip(self.points, self._slices)):
            self._F[sl, i * npy:(i + 1) * npy] = p.F
        self._Y0 = np.stack([np.asarray(p.y0, dtype=np.float64).reshape(-1) for p in self.points])
        self._c = np.concatenate([-p.Ba @ p.z0 for p in self.points])
        self._sizes = np.array([sl.stop - sl.start for sl in self._slices])

    def reset(self, xi0=None, reference=None):
        self._stack()
        n = self._slices[-1].stop
        self.xi = np.zeros(n) if xi0 is None else np.array(xi0, dtype=np.float64).reshape(n)
        self.reference = reference
        self._next = 0.0
        self._z = None
        self.log_t, self.log_z, self.log_xi, self.log_w = [], [], [], []

    def control(self, t, y):
        """One sample: the blended, saturated pressures z (Pa); every point's observer updated with them."""
        y = np.asarray(y, dtype=np.float64)
        if self.reference is not None:
            u_ref, xi_ref = self.reference(t)
        else:
            u_ref, xi_ref = np.zeros(len(self.z0)), self.steady_state(np.zeros(len(self.z0)), None)
        w = self.weights(y.reshape(-1, 3)[self.tip_row])
        # sum_i w_i (z0_i + u_i) with u_i = (u_ref + z0 - z0_i) - L_i (x_hat_i - x_ref_i): eq. 18 at every point
        z = np.clip(self.z0 + u_ref - self._L @ (np.repeat(w, self._sizes) * (self.xi - xi_ref)), 0.0, self.z_max)
        self.xi = self.observe(self.xi, z, y)
        self.log_t.append(float(t))
        self.log_z.append(z)
        self.log_xi.append(self.xi.copy())
        self.log_w.append(w)
        return z

    def observe(self, xi, z, y) -> np.ndarray:
        """Every point's observer update (eq. 17) for applied pressures z (Pa) and markers y (m), stacked."""
        # y - y0_i formed first (F y and F y0 are ~1e3 times their difference)
        y = np.asarray(y, dtype=np.float64)
        return self._A @ xi + self._B @ z + self._c + self._F @ (y.reshape(1, -1) - self._Y0).reshape(-1)

    def steady_state(self, u, y) -> np.ndarray:
        """Every point's observer fixed point for constant pressures z = z0 + u and markers y, stacked (y None:
        zeros, i.e. each point holds its own linearization point)."""
        z = self.z0 + np.asarray(u, dtype=np.float64)
        out = []
        for p in self.points:
            if y is None:
                out.append(np.zeros(p.Aa.shape[0]))
            else:
                out.append(p.steady_state(z - p.z0, y))
        return np.concatenate(out)

    def reference_trajectory(self, times, U, Y) -> np.ndarray:
        """:meth:`Controller.reference_trajectory` of every point (inputs relative to points[0].z0), stacked."""
        U = np.asarray(U, dtype=np.float64)
        return np.hstack([p.reference_trajectory(times, U + (self.z0 - p.z0)[None, :], Y) for p in self.points])

    def quasi_static(self, targets, *, z_init=None, reg: float = 1e-4, axes=(0, 1)):
        """Feedforward of tip targets (T, 3) m: at each, the blend (weights of the target) of every point's bounded
        inverse statics on its own static gain (min |G_i,tip (z - z_i) + tip_i - target|^2 + reg |z / z_max|^2 on
        ``axes``, 0 <= z <= z_max), and the markers it predicts. Returns (Z (T, m) Pa, Y (T, p) m)."""
        from scipy.optimize import lsq_linear

        if self.gains is None:
            raise ControlError("this scheduled controller has no static gains (quasi-static feedforward)")
        targets = np.atleast_2d(np.asarray(targets, dtype=np.float64))
        m, zm, ax = len(self.z0), self.z_max, list(axes)
        Z = np.empty((len(targets), m))
        Y = np.empty((len(targets), self.gains.shape[1]))
        prev = [None] * self.n_points
        for j, tgt in enumerate(targets):
            w = self.weights(tgt)
            zj, yj = np.zeros(m), np.zeros(self.gains.shape[1])
            for i, (wi, p) in enumerate(zip(w, self.points)):
                G = self.gains[i]
                J = G[3 * self.tip_row:3 * self.tip_row + 3]
                sc = float(np.max(np.abs(J * zm[None, :]))) or 1.0
                A = np.vstack([J[ax] * zm[None, :] / sc, np.sqrt(reg) * np.eye(m)])
                b = np.concatenate([(tgt - self.tips[i])[ax] / sc + J[ax] @ p.z0 / sc, np.zeros(m)])
                if wi < 1e-6 and prev[i] is not None:
                    zi = prev[i]  # negligible weight: skip the solve (the blend does not see it)
                else:
                    zi = lsq_linear(A, b, bounds=(0.0, 1.0)).x * zm
                prev[i] = zi
                zj += wi * zi
                yj += wi * (p.y0 + G @ (zi - p.z0))
            Z[j], Y[j] = np.clip(zj, 0.0, zm), yj
        return Z, Y

    def dynamic_feedforward(self, times, targets, *, axes=None, reg: float = 1e-4, smooth: float = 0.0,
                            exact: bool = False, min_weight: float = 1e-6):
        """Feedforward of tip targets (T, 3) m on the uniform grid ``times``: every point's bounded inverse dynamics
        on its own ROM with its full-order static correction (:meth:`Controller.dynamic_feedforward`), blended
        with the weights of the targets, z(t) = sum_i w_i(target(t)) z_i(t) (the same blend as
        :meth:`quasi_static`, which it becomes for slow references). Points whose weight stays below
        ``min_weight`` along the whole path are skipped. Returns (Z (T, m) Pa, Y (T, p) m, info)."""
        if self.gains is None:
            raise ControlError("this scheduled controller has no static gains (dynamic feedforward)")
        axes = self.axes if axes is None else axes
        targets = np.atleast_2d(np.asarray(targets, dtype=np.float64))
        W = np.array([self.weights(t) for t in targets])  # (T, N)
        Z = np.zeros((len(targets), len(self.z0)))
        Y = np.zeros((len(targets), self.gains.shape[1]))
        per = []
        for i, p in enumerate(self.points):
            if W[:, i].max() < min_weight:
                per.append(None)
                continue
            Zi, Yi, inf = p.dynamic_feedforward(times, targets, static_gain=self.gains[i], axes=axes, reg=reg,
                                                smooth=smooth, exact=exact)
            Z += W[:, i:i + 1] * Zi
            Y += W[:, i:i + 1] * Yi
            per.append(inf)
        used = [x for x in per if x is not None]
        info = {"points_used": len(used), "modes": [x["mode"] for x in used],
                "seconds": float(sum(x["seconds"] for x in used)), "per_point": per}
        return np.clip(Z, 0.0, self.z_max[None, :]), Y, info

    def arrays(self) -> dict:
        a = {"scheduled_points": self.n_points, "tips": self.tips, "tip_row": self.tip_row, "power": self.power,
             "axes": np.asarray(self.axes)}
        if self.gains is not None:
            a["gains"] = self.gains
        for i, p in enumerate(self.points):
            a.update({f"p{i}_{k}": v for k, v in p.arrays().items()})
        a.update(scalar_info(self.info))
        return a


def scheduling_pressures(lin, n_points: int, *, z_max, curl_fraction: float = 1.0, radius: float | None = None,
                         center_offset: float | None = None, n_path: int = 2, model=None, u_rest=None,
                         return_states: bool = False):
    """Default scheduling points for the paper's tasks (pressures, (N, m) Pa): rest, ``n_path`` points on the way
    to the curled pose (z = s z_curled, s = 1/n_path ... 1), and the rest on the circle task's path (the rest
    linearization's inverse statics of evenly spaced points of the circle of :func:`softjax.experiments.run_experiment`
    with the same ``radius`` / ``center_offset`` defaults; with ``model``, refined by Newton steps on the nonlinear
    equilibrium with the local linearization, so that the points lie on the circle). ``n_points`` = 1 is the single
    rest point. ``return_states``: also return the equilibrium displacements found on the way, one per row (``None``
    where none was solved) — :func:`synthesize_scheduled`'s ``starts``."""
    from .. import experiments as X

    m = lin.H.shape[0]
    z_max = np.broadcast_to(np.asarray(z_max, dtype=np.float64), (m,))
    if n_points < 1:
        raise ControlError(f"--schedule-points must be >= 1, got {n_points}")
    Z = [np.asarray(lin.z0, dtype=np.float64)]
    states = [u_rest]
    zc = X.curled_pressures(lin, z_max=z_max, fraction=curl_fraction)
    for s in np.linspace(0, 1, n_path + 1)[1:]:
        if len(Z) < n_points:
            Z.append(s * zc)
            states.append(None)
    n_c = n_points - len(Z)
    if n_c > 0:
        i = X._tip_index(lin)
        tip0 = np.asarray(lin.markers_q0).reshape(-1, 3)[i]
        reach = float(np.linalg.norm((X.curled_target(lin, z_max=z_max, fraction=curl_fraction) - tip0)[:2]))
        radius = 0.25 * reach if radius is None else float(radius)
        center_offset = 1.25 * radius if center_offset is None else float(center_offset)
        d = X.curl_direction(lin, z_max=z_max)
        c = tip0 + center_offset * np.array([d[0], d[1], 0.0])
        phi0 = np.arctan2(-d[1], -d[0])
        u, corr = u_rest, None
        for ph in phi0 + 2 * np.pi * (np.arange(n_c) + 0.5) / n_c:
            tgt = c + radius * np.array([np.cos(ph), np.sin(ph), 0.0])
            z_lin, _, _ = X.inverse_statics(lin, tgt, z_max=z_max, axes=(0, 1))
            z = z_lin
            if model is not None:
                # continuation round the circle: start from the previous point's equilibrium and its correction
                # of the rest linearization's inverse statics (the arm softens: that one overshoots)
                if corr is not None:
                    z = np.clip(z_lin + corr, 0.0, z_max)
                z, u, solved = _local_inverse_statics(model, tgt, z, z_max, u, lin.alpha, lin.beta)
                corr = z - z_lin
            Z.append(z)
            states.append(u if model is not None and solved else None)
    return (np.array(Z), states) if return_states else np.array(Z)


def _local_inverse_statics(model, target, z, z_max, u0, alpha, beta, *, iters: int = 5, tol: float = 1e-3):
    """Pressures putting the tip at ``target`` horizontally on the nonlinear equilibrium: Newton steps with the
    static gain of the linearization at the current equilibrium (the rest one overshoots: the arm softens). Returns
    (pressures, the last equilibrium solved, whether that equilibrium is the one of the pressures returned)."""
    from .. import experiments as X
    from ..equilibrium import solve_equilibrium
    from ..linearize import linearize

    u = u0
    for _ in range(iters):
        eq = solve_equilibrium(model, None, z, u0=u)
        u = eq.u
        lin = linearize(model, u, z, alpha=alpha, beta=beta)
        tip = np.asarray(lin.markers_q0).reshape(-1, 3)[X._tip_index(lin)]
        if np.linalg.norm((tip - target)[:2]) <= tol:
            return z, u, True
        z, _, _ = X.inverse_statics(lin, target, z_max=z_max, axes=(0, 1), z_init=z)
    return z, u, False


def synthesize_scheduled(model, pressures, *, material=None, alpha=None, beta=None, dt: float = 0.01, z_max=None,
                         basis=None, n_modes: int = 5, r: int = 10, power: float = 2.0, u_rest=None,
                         verbose: bool = False, check_eigenvalues: bool = True, damping: str = "plant",
                         creep_rate: float = 20.0, starts=None, **options):
    """The scheduled family: at each row of ``pressures`` (N, m) Pa, the equilibrium, its linearization (eq. 9),
    a Galerkin ROM (``basis`` (n, k) common to all points, else the point's ``n_modes`` lowest modes), the
    certified controller (:func:`~softjax.control.design.synthesize`) and, with ``check_eigenvalues``, the frozen
    full-order loop's rightmost eigenvalue; ``options`` go to :func:`~softjax.control.design.synthesize` (the
    same for every point). ``damping``: ``"plant"`` (default) — the nonlinear plant's own D = alpha M + beta
    K(q_rest) at every point (the exact linearization of eq. 1 with its constant Rayleigh matrix), and each point's
    basis gains the slow overdamped vectors K_i phi = lam D phi with lam < ``creep_rate`` (1/s): under pressure a
    ballooning mode softens but keeps its rest damping and creeps (docs/mismatch.md); ``"point"`` — Rayleigh
    D_i = alpha M + beta K(q_i) at each point (eq. 9 applied there; no creep in the models). Each point's Newton
    solve starts from ``starts[i]`` (a displacement guess, e.g. from ``scheduling_pressures(..., return_states=True)``)
    where given, else from the equilibrium already solved nearest in pressure; one sparse solver (CHOLMOD symbolic
    analyses reused) serves all points. Returns (ScheduledController, list of linearizations)."""
    import scipy.sparse.linalg as spla

    from ..equilibrium import solve_equilibrium
    from ..linalg import as_solver
    from ..linearize import linearize
    from ..modes import lowest_modes
    from ..robot import tip_marker
    from ..rom import reduce_linearization
    from .analysis import closed_loop_rightmost
    from .certificate import choose_energy_coupling
    from .design import synthesize

    t_all = time.perf_counter()
    if damping not in ("point", "plant"):
        raise ControlError(f"unknown damping {damping!r} (point, plant)")
    D_plant = None
    Zs = np.atleast_2d(np.asarray(pressures, dtype=np.float64))
    if Zs.shape[1] != model.m:
        raise ControlError(f"scheduling pressures have {Zs.shape[1]} columns, the robot has {model.m} cavities")
    zmax = np.broadcast_to(np.asarray(model.robot.max_pressures if z_max is None else z_max, dtype=np.float64),
                           (model.m,))
    if np.any(Zs < 0) or np.any(Zs > zmax[None, :] * (1 + 1e-9)):
        raise ControlError("scheduling pressures outside [0, max_pressure]")
    points, lins, tips, gains, per = [], [], [], [], []
    # every point's Newton solve starts from the equilibrium already found nearest in pressure (continuation over
    # the family: from rest, a circle point's full load takes load stepping, 40 s on arm_paper; from its neighbour a
    # few Newton iterations)
    solved = [] if u_rest is None else [(np.zeros(model.m), np.asarray(u_rest))]
    if starts is not None and len(starts) != len(Zs):
        raise ControlError(f"starts: {len(starts)} guesses for {len(Zs)} scheduling points")
    solver = as_solver(options.pop("solver", "auto"))
    options["solver"] = solver
    for i, z in enumerate(Zs):
        t0 = time.perf_counter()
        if starts is not None and starts[i] is not None:
            u_start = np.asarray(starts[i], dtype=np.float64)
        elif solved:
            u_start = solved[int(np.argmin([np.linalg.norm(z - zs) for zs, _ in solved]))][1]
        else:
            u_start = None
        eq = solve_equilibrium(model, material, z, u0=u_start)
        solved.append((z, eq.u))
        lin = linearize(model, eq.u, z, material, alpha=alpha, beta=beta)
        Kf = solver.factorize(lin.K.tocsc())  # one factorization of K for the modes, the creep vectors, the check
        f_hz, V8 = lowest_modes(lin.K, lin.M, max(n_modes, 8), factor=Kf)
        V = V8[:, :n_modes] if basis is None else basis
        e_opt = {}
        if "e" not in options:  # the energy coupling from the same modes (synthesize would compute them again)
            e_opt["e"], g_pred = choose_energy_coupling(lin, 2 * np.pi * f_hz)
        r_i, n_creep = r, 0
        if damping == "plant":
            if D_plant is None:  # the plant's (NonlinearSimulator's) D: Rayleigh on the rest stiffness at z = 0
                mat = material if material is not None else model.robot.material
                ur = (u_rest if u_rest is not None else
                      solve_equilibrium(model, material, np.zeros(model.m), u0=eq.u).u)
                D_plant = (lin.alpha * lin.M + lin.beta * model.stiffness(ur, mat, np.zeros(model.m))).tocsr()
            lin = dataclasses.replace(lin, D=D_plant)
            lam, W = spla.eigsh(lin.K.tocsc(), k=4, M=D_plant.tocsc(), sigma=0, which="LM", OPinv=Kf.as_operator())
            slow = W[:, lam < creep_rate]
            if slow.shape[1]:
                V = np.hstack([V, slow])
                n_creep = slow.shape[1]
                r_i = r + 2 * n_creep
        lin.static_gain(factor=Kf)  # cached for synthesize and the family's gains
        rom = reduce_linearization(lin, V, r_i)
        ctrl = synthesize(lin, rom, dt=dt, z_max=zmax, verbose=verbose, **e_opt, **options)
        if e_opt:
            ctrl.info["rate_predicted"] = g_pred
        row = list(lin.marker_names).index(tip_marker(lin.marker_names))
        tip = np.asarray(lin.markers_q0).reshape(-1, 3)[row]
        entry = {"tip_m": tip.tolist(), "pressure_max_pa": float(z.max()),
                 "certified_rate": float(ctrl.info["certified_rate"]),
                 "certificate_margin": float(ctrl.info["certificate_margin"]), "creep_vectors": n_creep}
        if check_eigenvalues:
            ev = closed_loop_rightmost(lin, rom, ctrl.L, k=12, K_factor=Kf, solver=solver)
            entry["full_order_rightmost"] = float(np.max(ev.real))
            if not entry["full_order_rightmost"] < 0:
                raise ControlError(f"scheduling point {i}: frozen full-order loop unstable (rightmost eigenvalue "
                                   f"{entry['full_order_rightmost']:.3g} 1/s)")
        entry["seconds"] = time.perf_counter() - t0
        if verbose:
            print(f"  point {i}: tip {np.round(tip * 1e3, 1)} mm, certified {entry['certified_rate']:.4f} 1/s, "
                  f"rightmost {entry.get('full_order_rightmost', float('nan')):.4f} 1/s ({entry['seconds']:.1f} s)")
        points.append(ctrl)
        lins.append(lin)
        tips.append(tip)
        gains.append(lin.static_gain())
        per.append(entry)
    sc = ScheduledController(points=points, tips=np.array(tips), tip_row=row, power=power, gains=np.array(gains),
                             info={"n_points": len(points), "seconds_total": time.perf_counter() - t_all},
                             point_info=per)
    return sc, lins
