"""The identification problem: recordings checked against the model, the simulation of their pressure logs, the
registration (mocap frame and clock offset) of each recording, the parameter vector (log-space physical parameters,
rotation vectors, translations, offsets) with its bounds, and the loss.

Loss: mean over all visible (frame, marker) pairs of |R y_meas + t - y_sim(t_frame + offset)|^2, in mm^2. Variable
projection: for every simulation the rigid transform (R, t) of each recording is the closed-form Kabsch optimum,
held constant under differentiation (envelope theorem), so the optimizer sees only the physical parameters and
optionally the time offsets (:class:`Problem`), in coordinates whitened by the Gauss-Newton matrix at the start
(:class:`WhitenedLoss`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from softjax.errors import SoftjaxError
from softjax.rollout import LinearRollout, NonlinearRollout, ReducedRollout, RolloutParams
from softjax.schedule import PressureSchedule

from .recordings import MarkerRecording
from .registration import estimate_frame_and_offset, kabsch, rotation_matrix, rotation_vector

__all__ = ["PARAMETERS", "SIMULATORS", "Recording", "parse_parameters", "starting_values", "parameter_bounds", "time_offsets",
           "check_recordings", "rollout_params", "marker_positions_at", "Corrected", "Simulation", "presearch_young_modulus",
           "Observed", "InitialRegistration", "initial_registration", "ParameterSpace", "Problem", "WhitenedLoss"]

PARAMETERS = ("alpha", "beta", "young_modulus")

# the presearch grid of E, as factors of the starting value (x/÷ 3)
_E_FACTORS = (1 / 3, 1 / 2, 1 / 1.4, 1.0, 1.4, 2.0, 3.0)
# "corrected": the grid's nonlinear simulations cover the first this many seconds of each recording (the arm's
# designed recording: the pick is the same as over all 5 s, measured; 3.5 periods of its first mode)
PRESEARCH_SECONDS = 1.5


@dataclasses.dataclass
class Recording:
    """One experiment: markers (mocap clock and frame) and the pressure log (its own clock)."""

    markers: MarkerRecording
    pressures: PressureSchedule
    name: str = "recording"


# ------------------------------------------------------------------------------------------------ checked inputs
def parse_parameters(fit, action: str = "fit") -> list[str]:
    """The parameters to fit from a comma-separated string or a sequence (error naming unknown ones)."""
    fit = [f.strip() for f in (fit.split(",") if isinstance(fit, str) else fit)]
    bad = [f for f in fit if f not in PARAMETERS]
    if bad or not fit:
        raise SoftjaxError(f"cannot {action} {bad or fit}; choose from {', '.join(PARAMETERS)}")
    return fit


def starting_values(robot, initial: dict | None) -> dict:
    """The robot's alpha, beta, E overridden by ``initial``; all must be positive (they are fitted in log space)."""
    p0 = {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta, "young_modulus": robot.young_modulus}
    p0.update(initial or {})
    for k, v in p0.items():
        if not (np.isfinite(v) and v > 0):
            raise SoftjaxError(f"initial {k} = {v!r} must be positive (parameters are fitted in log space)")
    return p0


def parameter_bounds(p0: dict, bounds: dict | None) -> dict:
    """(lower, upper) per parameter: x/÷ 10 of the start unless given in ``bounds``."""
    lo_hi = {k: (p0[k] / 10.0, p0[k] * 10.0) for k in PARAMETERS}
    lo_hi.update(bounds or {})
    return lo_hi


def time_offsets(time_offset, n: int) -> list:
    """The clock offset option per recording ("auto" or seconds) from one value or a list of ``n``."""
    offs = time_offset if isinstance(time_offset, (list, tuple)) else [time_offset] * n
    if len(offs) != n:
        raise SoftjaxError(f"{len(offs)} time offsets for {n} recordings")
    return offs


def check_recordings(model, recordings, offsets, max_offset: float) -> list[Recording]:
    """The recordings with their markers in the model's order, after the checks that need no simulation: the
    markers and actuators are the robot's, some marker is visible, and the pressure log covers the markers."""
    recs = []
    for r, off in zip(recordings, offsets):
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
    return recs


# ---------------------------------------------------------------------------------------------------- simulation
def rollout_params(robot, phys: dict) -> RolloutParams:
    """Rollout parameters: alpha, beta, E from ``phys``, Poisson's ratio and density the robot's."""
    return RolloutParams(phys["young_modulus"], robot.poisson_ratio, robot.density, phys["alpha"], phys["beta"])


def marker_positions_at(Y, Yd, times, dt, T):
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


SIMULATORS = ("reduced", "corrected", "linear", "nonlinear")
#: how the corrected fit's nonlinear derivative follows the correction point: "sensitivities" recomputes it at
#: every accepted point (a simulation with sensitivities each), "broyden" computes it at the first point, updates it
#: by the secant of each step (Broyden's rank-one update; plain simulations) and recomputes it once near the end
#: (:mod:`identification.optimize`)
JACOBIAN_UPDATES = ("broyden", "sensitivities")


class Corrected(NamedTuple):
    """The "corrected" simulator's basis: the reduced basis ``V``, per recording the defect of the nonlinear model
    at the correction point (markers ``c``, rates ``cd``, each (T+1, k, 3)) and its first-order change with the
    fitted parameters (``D``, ``Dd``: (T+1, k, 3, p) per unit log p), the point (``anchor``: log p of the fitted
    parameters) and the trust region of the current round (``lo``, ``hi``: bounds on log p). The "linear"
    (Gauss-Newton) form has ``V`` None, ``c`` = y_nl(theta_k) itself and ``D`` = J_nl."""

    V: Array
    defects: list
    anchor: Array
    lo: Array
    hi: Array


class Simulation:
    """The model's markers under each recording's pressure log, on the step grid t_k = k dt.

    ``simulator``: "reduced" (:class:`softjax.ReducedRollout` about the starting values ``p0``, the step averages of
    the log held over each step; the basis ``basis`` is rebuilt between rounds), "corrected" (the reduced model plus
    a first-order nonlinear correction, below), "linear" or "nonlinear" (full order, the log sampled at the steps).
    Calling it with a dict of alpha, beta, E returns per recording (markers (T+1, k, 3), marker velocities or None);
    :attr:`jitted` is the compiled call.

    "corrected" (large motions): y(theta) = y_red(theta) + c + D (log p - log p_k), with the defect c = y_nl(theta_k)
    - y_red(theta_k) of the full-order nonlinear model (:class:`softjax.NonlinearSimulator`, step ``nonlinear_dt``)
    at the correction point theta_k and D its derivative in log p of the fitted parameters ``fit``: ``derivatives``
    "sensitivities" (default: the nonlinear simulator's tangent-linear model, 1.3-3.7 simulations' time more on
    the arm, errors 1e-4 to 1.5e-3 of the columns, minus the reduced model's central differences) or
    "forward-differences" (step ``fd_step``, one more nonlinear simulation each; truncation errors 0.2-1 %): the
    surrogate equals the nonlinear model in value and first
    derivatives at theta_k (first-order model management), so a fit whose rounds (a trust region, see
    :mod:`identification.optimize`) settle at theta* minimises the nonlinear model's own least squares, J_nl^T r =
    0, and its Gauss-Newton covariance is the nonlinear model's Fisher matrix. The basis then is a
    :class:`Corrected`."""

    def __init__(self, model, recs, offsets, p0: dict, *, simulator: str, dt: float, integrator: str,
                 n_modes: int, max_offset: float, nonlinear_dt: float | None = None, fit=PARAMETERS,
                 fd_step: float = 3e-3, derivatives: str = "sensitivities", surrogate: str = "auto",
                 coarse_start: bool = True, jacobian_update: str = "broyden"):
        if simulator not in SIMULATORS:
            raise SoftjaxError(f"unknown simulator {simulator!r} ({', '.join(SIMULATORS)})")
        self.model = model
        self.robot = model.robot
        self.dt = dt
        self.n_modes = n_modes
        self.integrator = integrator
        self.fit = tuple(fit)
        self.fd_step = float(fd_step)
        if derivatives not in ("sensitivities", "forward-differences"):
            raise SoftjaxError(f"unknown derivatives {derivatives!r} (sensitivities, forward-differences)")
        self.derivatives = derivatives
        if surrogate not in ("auto", "reduced", "linear"):
            raise SoftjaxError(f"unknown surrogate {surrogate!r} (auto, reduced, linear)")
        self.surrogate_policy = surrogate
        if jacobian_update not in JACOBIAN_UPDATES:
            raise SoftjaxError(f"unknown jacobian_update {jacobian_update!r} ({', '.join(JACOBIAN_UPDATES)})")
        self.jacobian_update = jacobian_update
        # "broyden": the nonlinear model's derivative J_nl at the current correction point, per recording (dY, dYd),
        # and its outputs there (the secant update's start); None until the first correction
        self.J_nl = None
        self._J_at = None
        self.secant_refreshed = False  # whether the end game's derivative was recomputed (identification.optimize)
        self._J_fresh = None  # (parameters, step) where J_nl was last computed by sensitivities (not a secant update)
        self.surrogate = "linear" if surrogate == "linear" else "reduced"  # the current correction's form
        self.corrected = simulator == "corrected"
        self.reduced = simulator in ("reduced", "corrected")
        self.logs = [r.pressures for r in recs]
        self.fine_dt = (dt / 4 if nonlinear_dt is None else float(nonlinear_dt))
        if self.corrected:
            ratio = dt / self.fine_dt
            if not (self.fine_dt > 0 and abs(ratio - round(ratio)) < 1e-9):
                raise SoftjaxError(f"nonlinear_dt = {nonlinear_dt!r} s must divide the fit's dt = {dt} s")
        # the nonlinear simulations' current step: with ``coarse_start`` the first rounds at the fit's dt (the
        # trust region then compares losses at that step), the end game at ``fine_dt`` (:meth:`refine`)
        self.nonlinear_dt = dt if (coarse_start and self.corrected and self.fine_dt < dt) else self.fine_dt
        self.nonlinear_seconds = 0.0  # time spent in the nonlinear simulations of the correction
        self.nonlinear_runs = 0  # nonlinear simulations (of all recordings) so far
        if self.reduced:
            self.rollout = ReducedRollout(model, dt, reference=rollout_params(self.robot, p0), n_modes=n_modes)
        else:
            Roll = {"linear": LinearRollout, "nonlinear": NonlinearRollout}[simulator]
            self.rollout = Roll(model, dt, integrator)
        self.inputs = []  # per recording: the pressures on the step grid and the number of steps
        for r, off in zip(recs, offsets):
            t_end = r.markers.times[-1] + (max_offset if off == "auto" else float(off)) + 2 * dt
            T = int(np.ceil(max(t_end, dt) / dt))
            if self.reduced:  # zero-order hold of the step average (exact when the log's steps fall on the grid)
                sub = (np.arange(T + 1)[:, None] + (np.arange(8) + 0.5)[None, :] / 8) * dt
                Z = r.pressures.sample(sub.reshape(-1)).reshape(T + 1, 8, -1).mean(axis=1)
                Z[0] = r.pressures.sample(np.zeros(1))[0]  # the initial equilibrium is under the pressures at t = 0
            else:
                Z = r.pressures.sample(np.arange(T + 1) * dt)
            self.inputs.append((jnp.asarray(Z), T))
        self.basis = self.rollout.V if self.reduced else None  # the current reduced basis (rebuilt between rounds)
        if self.corrected:  # no correction until the first one (:meth:`correct_at`, at the fit's start)
            k, p = len(model.marker_names), len(self.fit)
            zero = [(jnp.zeros((T + 1, k, 3)),) * 2 + (jnp.zeros((T + 1, k, 3, p)),) * 2 for _, T in self.inputs]
            self.basis = Corrected(self.basis, zero, jnp.zeros(p), jnp.full(p, -jnp.inf), jnp.full(p, jnp.inf))
            self._reduced_jit = jax.jit(self._reduced)
        self.jitted = jax.jit(self.__call__)

    @property
    def steps(self) -> list[int]:
        """Per recording the number of steps T of its simulation."""
        return [T for _, T in self.inputs]

    def _reduced(self, phys: dict, V):
        p = rollout_params(self.robot, phys)
        return [self.rollout(p, Z, rates=True, basis=V) for Z, _ in self.inputs]

    def __call__(self, phys: dict, V=None):
        """Per recording (markers on the step grid, marker velocities or None)."""
        p = rollout_params(self.robot, phys)
        V = self.basis if V is None else V
        if self.corrected:
            dx = jnp.log(jnp.stack([jnp.asarray(phys[k], jnp.float64) for k in self.fit])) - V.anchor
            out = []
            for (Z, _), (c, cd, D, Dd) in zip(self.inputs, V.defects):
                if V.V is None:  # the "linear" surrogate: y_nl(theta_k) + J_nl (log p - log p_k)
                    out.append((c + D @ dx, cd + Dd @ dx))
                    continue
                Y, Yd = self.rollout(p, Z, rates=True, basis=V.V)
                out.append((Y + c + D @ dx, Yd + cd + Dd @ dx))
            return out
        if self.reduced:
            return [self.rollout(p, Z, rates=True, basis=V) for Z, _ in self.inputs]
        return [(self.rollout(p, Z), None) for Z, _ in self.inputs]

    def basis_at(self, phys: dict, n_modes: int | None = None):
        """The reduced basis of the linearization at ``phys`` (with ``n_modes`` modes, default the fit's); for
        "corrected" with the current correction."""
        n_saved = self.rollout.n_modes
        self.rollout.n_modes = n_saved if n_modes is None else n_modes
        try:
            V = jnp.asarray(self.rollout.basis_at(rollout_params(self.robot, phys)))
        finally:
            self.rollout.n_modes = n_saved
        return self.basis._replace(V=V) if self.corrected else V

    def rebuild_basis(self, phys: dict) -> None:
        """Reduced model: the basis at the estimate ``phys`` for the next round; "corrected": also the
        first-order correction there (:meth:`correct_at`)."""
        if self.corrected:
            self.correct_at(phys)
        else:
            self.basis = self.basis_at(phys)

    @property
    def updates_by_secant(self) -> bool:
        """"corrected": whether the next correction's derivative comes from the secant update (``jacobian_update``
        "broyden" once a first derivative exists): its steps then need plain nonlinear simulations only."""
        return self.corrected and self.jacobian_update == "broyden" and self.J_nl is not None

    def secant_jacobian(self, phys: dict, base: list) -> list:
        """Broyden's update of the current J_nl from the correction point to ``phys`` (its nonlinear simulation
        ``base``): J + (dy - J dx) dx^T / (dx^T dx), dx the step in log p, dy the change of the markers (and rates)
        on the step grid; exact along the step, unchanged across it. Between step sizes (the switch to the fine
        step) the derivative is carried over."""
        old_phys, old_base, old_dt = self._J_at
        dx = np.log([phys[k] / old_phys[k] for k in self.fit])
        if old_dt != self.nonlinear_dt or not np.any(dx):
            return self.J_nl
        dx = jnp.asarray(dx)
        out = []
        for (Y1, Yd1), (Y0, Yd0), (J, Jd) in zip(base, old_base, self.J_nl):
            out.append(tuple(A + ((y1 - y0) - A @ dx)[..., None] * dx / (dx @ dx)
                             for A, y1, y0 in ((J, Y1, Y0), (Jd, Yd1, Yd0))))
        return out

    def jacobian_is_fresh(self, phys: dict) -> bool:
        """Whether the current J_nl was computed whole (sensitivities, not a secant update) at ``phys`` and the
        current step."""
        key = (tuple(float(phys[k]) for k in self.fit), self.nonlinear_dt)
        return self._J_fresh == key

    def advance_jacobian(self, phys: dict, base: list) -> None:
        """Move the current derivative to ``phys`` by the secant update (:meth:`secant_jacobian`), without a new
        correction (the switch to the fine step follows)."""
        self.J_nl, self._J_at = self.secant_jacobian(phys, base), (phys, base, self.nonlinear_dt)
        self._J_fresh = None

    def correct_at(self, phys: dict, base: list | None = None, *, jacobian=True) -> None:
        """"corrected": the basis and the nonlinear correction at ``phys`` in the form :attr:`surrogate`: the
        nonlinear simulation ``base`` (:meth:`nonlinear` at ``phys``; simulated when None) and, with ``jacobian``,
        its derivative J_nl in log p (``derivatives``: the nonlinear sensitivities, or forward differences, step
        ``fd_step``); without, the previous derivative is kept (the form unchanged). "reduced": y_red(theta) + c +
        (J_nl - J_red) (log p - log p_k) (J_red by central differences of the reduced model, or forward with the
        nonlinear ones); "linear": y_nl(theta_k) + J_nl (log p - log p_k) (Gauss-Newton, no reduced model). The
        trust region is kept. ``jacobian`` may also be J_nl itself (per recording (dY, dYd), e.g. the secant
        update's, :meth:`secant_jacobian`)."""
        phys = {k: float(v) for k, v in phys.items()}
        linear = self.surrogate == "linear"
        given = not isinstance(jacobian, bool)
        if not given and not jacobian and (self.basis.V is None) != linear:
            raise SoftjaxError("correct_at(jacobian=False) keeps the derivative: the surrogate's form cannot change")
        V = None if linear else self.basis_at(phys).V
        sens = given or (jacobian and self.derivatives == "sensitivities")
        base = self.nonlinear(phys, jacobian=sens and not given) if base is None else base
        red = None if linear else self._reduced_jit(phys, V)
        if sens:
            J = jacobian if given else self.nonlinear_jacobian(phys)
            self.J_nl, self._J_at = J, (phys, base, self.nonlinear_dt)
            self._J_fresh = None if given else (tuple(phys[k] for k in self.fit), self.nonlinear_dt)
            if not linear:
                # central differences: the reduced rollout is a custom_vjp (no forward mode), and reverse mode
                # would need one pass per output; the model is smooth (no iterations): error ~h^2 / 6
                h = 1e-3
                cols = []
                for k in self.fit:
                    up = self._reduced_jit(dict(phys, **{k: phys[k] * float(np.exp(h))}), V)
                    dn = self._reduced_jit(dict(phys, **{k: phys[k] * float(np.exp(-h))}), V)
                    cols.append([((a[0] - b[0]) / (2 * h), (a[1] - b[1]) / (2 * h)) for a, b in zip(up, dn)])
                J = [(jY - jnp.stack([c[i][0] for c in cols], -1), jYd - jnp.stack([c[i][1] for c in cols], -1))
                     for i, (jY, jYd) in enumerate(J)]
        elif jacobian:
            h = self.fd_step
            cols = []
            for k in self.fit:
                ph = dict(phys, **{k: phys[k] * float(np.exp(h))})
                nl = self.nonlinear(ph)
                rd = None if linear else self._reduced_jit(ph, V)
                cols.append([(((nl[i][0] - base[i][0]) - (0 if linear else rd[i][0] - red[i][0])) / h,
                              ((nl[i][1] - base[i][1]) - (0 if linear else rd[i][1] - red[i][1])) / h)
                             for i in range(len(self.inputs))])
            J = [(jnp.stack([c[i][0] for c in cols], -1), jnp.stack([c[i][1] for c in cols], -1))
                 for i in range(len(self.inputs))]
        else:
            J = [(d[2], d[3]) for d in self.basis.defects]
        if linear:
            defects = [(Yn, Ydn, Dy, Dyd) for (Yn, Ydn), (Dy, Dyd) in zip(base, J)]
        else:
            defects = [(Yn - Yr, Ydn - Ydr, Dy, Dyd) for (Yn, Ydn), (Yr, Ydr), (Dy, Dyd) in zip(base, red, J)]
        anchor = jnp.log(jnp.asarray([phys[k] for k in self.fit], jnp.float64))
        self.basis = Corrected(V, defects, anchor, self.basis.lo, self.basis.hi)

    def nonlinear_markers(self, phys: dict, sensitivities: bool = False, *, step: float | None = None,
                          duration: float | None = None) -> tuple[list, list | None]:
        """Per recording the full-order nonlinear (markers, marker rates), each (T+1, k, 3), on the step grid (host
        :class:`softjax.NonlinearSimulator` at ``nonlinear_dt``, from the static equilibrium under the log's
        pressures at t = 0; the rates by central differences on the simulator's finer steps); with
        ``sensitivities`` also their derivatives in log p of ``fit`` (T+1, k, 3, P) (else None). ``step``: the
        simulator's step instead of ``nonlinear_dt`` (a multiple of it dividing dt; the E presearch's coarse runs).
        ``duration``: only the first ``duration`` s of each recording (the E presearch)."""
        import softjax as sj  # the host simulator (not part of the traced model)

        t0 = time.perf_counter()
        r = self.robot
        mat = sj.Material(float(phys["young_modulus"]), r.poisson_ratio, r.density)
        h = self.nonlinear_dt if step is None else float(step)
        nl = sj.NonlinearSimulator(self.model, h, self.integrator, material=mat,
                                   alpha=float(phys["alpha"]), beta=float(phys["beta"]))
        stride = int(round(self.dt / h))
        out, jac = [], ([] if sensitivities else None)
        for log, (_, T) in zip(self.logs, self.inputs):
            if duration is not None:
                T = min(T, max(1, int(np.ceil(duration / self.dt))))
            tr = nl.run(log, T * self.dt, initial="equilibrium", sensitivities=self.fit if sensitivities else None)
            rate = np.gradient(tr.markers, h, axis=0)
            out.append((tr.markers[::stride][:T + 1], rate[::stride][:T + 1]))
            if sensitivities:
                dY = tr.marker_sensitivities
                jac.append((dY[::stride][:T + 1], np.gradient(dY, h, axis=0)[::stride][:T + 1]))
        self.nonlinear_seconds += time.perf_counter() - t0
        self.nonlinear_runs += 1
        return out, jac

    @property
    def coarse(self) -> bool:
        """"corrected": whether the nonlinear simulations still run at the coarse start step (the fit's dt)."""
        return self.nonlinear_dt > self.fine_dt

    def refine(self) -> None:
        """From here on the nonlinear simulations at the fine step ``fine_dt`` (the end game)."""
        self.nonlinear_dt = self.fine_dt

    def _cached(self, phys: dict, jacobian: bool):
        key = tuple(float(phys[k]) for k in PARAMETERS) + (self.nonlinear_dt,)
        cache = self.__dict__.setdefault("_nonlinear_cache", {})
        if key not in cache or (jacobian and cache[key][1] is None):
            cache.pop(key, None)
            if len(cache) >= 8:
                cache.pop(next(iter(cache)))
            out, jac = self.nonlinear_markers(phys, sensitivities=jacobian)
            cache[key] = ([(jnp.asarray(Y), jnp.asarray(Yd)) for Y, Yd in out],
                          None if jac is None else [(jnp.asarray(a), jnp.asarray(b)) for a, b in jac])
        return cache[key]

    def nonlinear(self, phys: dict, jacobian: bool = False) -> list:
        """"corrected": per recording (nonlinear markers, their rates) on the step grid, as :meth:`__call__`
        returns them; with ``jacobian`` their sensitivities are computed along (:meth:`nonlinear_jacobian`). The
        last 8 results are kept."""
        return self._cached(phys, jacobian)[0]

    def nonlinear_jacobian(self, phys: dict) -> list:
        """Per recording d (markers, rates) / d log p of ``fit``, each (T+1, k, 3, P), of the nonlinear model."""
        return self._cached(phys, True)[1]


def presearch_young_modulus(sim: Simulation, recs, offsets, p0: dict, *, max_offset: float, frame: str,
                            presearch_seconds: float = PRESEARCH_SECONDS):
    """Coarse global start for E: on a lightly damped arm the loss is multimodal in E (the ringing's phase drifts
    with the frequency), and from a start off by ~2x the optimizer settles where the damping is maxed out to hide the
    phase error (measured: beta on its x10 bound); also the offset and frame estimates are biased by a wrong
    stiffness. So E is grid-searched over x/÷ 3 of ``p0`` (with the offset/frame estimate at each value).

    "corrected": the grid is simulated by the nonlinear model (the reduced model's choice is biased on large
    motions: measured on the arm, x1.43 of the truth where the grid held the truth) at the fit's step dt (4x fewer
    steps than the correction's: the trapezoidal rule's frequency error (w dt)^2 / 12, 0.13 % at the arm's 2.4 Hz
    at 120 Hz, is far below the grid's x1.4 spacing) over the first ``presearch_seconds`` of each recording; a grid
    value whose nonlinear simulation fails is skipped. The returned simulation at the best E is then the whole
    recordings' at the fit's current nonlinear step (with its sensitivities: the first correction's).

    Returns (best E, its simulation, the grid as [(E, rms of the frame/offset fit)])."""
    best = None
    grid = []
    for fac in _E_FACTORS:
        trial = dict(p0, young_modulus=p0["young_modulus"] * fac)
        if sim.corrected:
            try:
                out = [(jnp.asarray(Y), jnp.asarray(Yd)) for Y, Yd in
                       sim.nonlinear_markers(trial, step=sim.dt, duration=presearch_seconds)[0]]
            except SoftjaxError:
                grid.append((trial["young_modulus"], float("inf")))
                continue
        else:
            out = sim.jitted(trial, sim.basis)
        Ys = [np.asarray(y) for y, _ in out]
        tot = 0.0
        for r, Y, off in zip(recs, Ys, offsets):
            m = r.markers
            tot += estimate_frame_and_offset(m.times, m.positions, Y, sim.dt, max_offset=max_offset,
                                             offset=None if off == "auto" else float(off),
                                             rigid=frame != "fixed")[3] ** 2
        grid.append((trial["young_modulus"], float(np.sqrt(tot / len(recs)))))
        if best is None or tot < best[0]:
            best = (tot, trial["young_modulus"], out)
    if best is None:
        raise SoftjaxError("the nonlinear simulation failed at every value of the E grid (x/÷ 3 of the start)")
    if sim.corrected:  # the whole recordings at the pick (and the start's correction: cached)
        trial = dict(p0, young_modulus=best[1])
        return best[1], sim.nonlinear(trial, jacobian=sim.derivatives == "sensitivities"), grid
    return best[1], best[2], grid


# -------------------------------------------------------------------------------------------------- registration
@dataclasses.dataclass
class Observed:
    """One recording as the loss sees it: marker ``times`` (F,) on the mocap clock, positions ``meas`` (F, k, 3)
    with gaps zeroed, ``mask`` (F, k) 1 where visible and inside the simulated span, ``steps`` of its simulation."""

    times: Float[Array, "F"]
    meas: Float[Array, "F k 3"]
    mask: Float[Array, "F k"]
    steps: int


@dataclasses.dataclass
class InitialRegistration:
    """Per recording the starting frame and clock offset: (rotation vector, translation in m, offset in s) in
    ``geometry``, the offsets ``taus`` the fitted ones are relative to, how the frame is found (``methods``)."""

    geometry: list
    taus: list
    methods: list
    observed: list  # Observed per recording (its mask from the starting offset)

    @property
    def can_rotate(self) -> list[bool]:
        """Per recording whether the rotation is determined (markers not collinear)."""
        return [not m.startswith("translation") for m in self.methods]

    @property
    def n_samples(self) -> float:
        """Number of fitted coordinates (3 per visible (frame, marker) pair inside the simulated span)."""
        return float(sum(float(d.mask.sum()) for d in self.observed) * 3)


def _starting_frame(m: MarkerRecording, Y, off, *, frame: str, dt: float, max_offset: float):
    """(R, t, offset, method) of one recording from the simulation ``Y`` with the starting values."""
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
    return R, t, tau, method


def initial_registration(recs, Y0, offsets, steps, *, frame: str, dt: float,
                         max_offset: float) -> InitialRegistration:
    """Frame and clock offset of each recording from the simulation ``Y0`` with the (pre-searched) starting
    values, and the recordings as the loss sees them."""
    geo0, taus, methods, observed = [], [], [], []
    for r, T, Y, off in zip(recs, steps, Y0, offsets):
        m = r.markers
        R, t, tau, method = _starting_frame(m, Y, off, frame=frame, dt=dt, max_offset=max_offset)
        geo0.append((rotation_vector(R), t, tau))
        taus.append(tau)
        methods.append(method)
        s = m.times + tau
        inside = (s >= 0) & (s <= T * dt - dt)
        observed.append(Observed(times=jnp.asarray(m.times), meas=jnp.asarray(np.nan_to_num(m.positions)),
                                 mask=jnp.asarray((m.visible & inside[:, None]).astype(np.float64)), steps=T))
    return InitialRegistration(geo0, taus, methods, observed)


# ---------------------------------------------------------------------------------------------- parameter vector
class ParameterSpace:
    """The full parameter vector theta: log(p / p0) of the fitted physical parameters, then per recording the
    rotation vector (rad), translation (mm) and, with ``fit_time_offset``, the clock offset relative to the start
    (10 ms); the optimizer's subvector (indices ``opt_idx``: the physical parameters and the offsets) with bounds."""

    def __init__(self, fit: list, p0: dict, lo_hi: dict, registration: InitialRegistration, *, rot_fit: bool,
                 fit_time_offset: bool):
        self.fit, self.p0, self.fit_time_offset = fit, p0, fit_time_offset
        n_rec = len(registration.geometry)
        self.nphys = nphys = len(fit)
        self.ngeo = ngeo = 7 if fit_time_offset else 6
        theta0 = np.zeros(nphys + ngeo * n_rec)
        for i, (w, t, tau) in enumerate(registration.geometry):
            j = nphys + ngeo * i
            theta0[j:j + 3] = w
            theta0[j + 3:j + 6] = t / 1e-3
            if fit_time_offset:
                theta0[j + 6] = 0.0
        self.theta0 = theta0
        # which geometric entries are fitted (the rotation of collinear markers is not determined)
        geo_mask = np.ones(len(theta0))
        for i, can_rot in enumerate(registration.can_rotate):
            j = nphys + ngeo * i
            if not rot_fit or not can_rot:
                geo_mask[j:j + 3] = 0.0
            if not rot_fit:
                geo_mask[j + 3:j + 6] = 0.0
        self.geo_mask = geo_mask
        lo = np.full(len(theta0), -np.inf)
        hi = np.full(len(theta0), np.inf)
        for i, k in enumerate(fit):
            lo[i], hi[i] = np.log(lo_hi[k][0] / p0[k]), np.log(lo_hi[k][1] / p0[k])
        self.lo, self.hi = lo, hi
        opt_idx = list(range(nphys)) + ([nphys + ngeo * i + 6 for i in range(n_rec)] if fit_time_offset else [])
        self.opt_idx = np.asarray(opt_idx, dtype=int)
        self.lo_o, self.hi_o = jnp.asarray(lo[self.opt_idx]), jnp.asarray(hi[self.opt_idx])

    def start(self):
        """The optimizer's subvector at the start."""
        return jnp.asarray(self.theta0)[self.opt_idx]

    def offset(self, i: int) -> int:
        """Index of recording ``i``'s geometric entries in theta."""
        return self.nphys + self.ngeo * i

    def phys_of(self, theta) -> dict:
        """alpha, beta, E (JAX scalars) at ``theta`` (the unfitted ones at their starting values)."""
        ph = {k: jnp.asarray(self.p0[k], jnp.float64) for k in PARAMETERS}
        for i, k in enumerate(self.fit):
            ph[k] = self.p0[k] * jnp.exp(theta[i])
        return ph

    def floats_of(self, theta) -> dict:
        """:meth:`phys_of` as Python floats."""
        return {k: float(v) for k, v in self.phys_of(theta).items()}

    def full_theta(self, th_opt, frames):
        """theta from the optimizer's subvector and per recording (rotation vector, translation in m)."""
        th = jnp.asarray(self.theta0).at[self.opt_idx].set(th_opt)
        for i, (w, t) in enumerate(frames):
            j = self.offset(i)
            th = th.at[j:j + 3].set(w).at[j + 3:j + 6].set(t / 1e-3)
        return th

    def at_bounds(self, theta) -> list[str]:
        """The physical parameters on a bound at ``theta``."""
        th = np.asarray(theta)
        lo, hi = self.lo, self.hi
        return [k for i, k in enumerate(self.fit) if th[i] <= lo[i] + 1e-9 or th[i] >= hi[i] - 1e-9]


# ------------------------------------------------------------------------------------------------------ the loss
class Problem:
    """Residuals and loss of the fit: the simulation, the recordings as observed, their starting registration and
    the parameter space."""

    def __init__(self, sim: Simulation, registration: InitialRegistration, space: ParameterSpace, *, rot_fit: bool):
        self.sim, self.space, self.rot_fit = sim, space, rot_fit
        self.observed = registration.observed
        self.taus = registration.taus
        self.can_rot = registration.can_rotate
        self.dt = sim.dt
        self.n_total = registration.n_samples
        self.loss_of_jit = jax.jit(self.loss_of)

    def _tau(self, i: int, th):
        """Recording ``i``'s clock offset at the full parameter vector ``th``."""
        return self.taus[i] + (th[self.space.offset(i) + 6] * 1e-2 if self.space.fit_time_offset else 0.0)

    def residuals(self, Ys, theta):
        """Masked residuals R y_meas + t - y_sim (m), flattened over recordings, frames, markers, coordinates."""
        sp = self.space
        out = []
        for i, (d, (Y, Yd)) in enumerate(zip(self.observed, Ys)):
            j = sp.offset(i)
            g = theta[j:j + sp.ngeo]
            R = rotation_matrix(g[:3])
            t = g[3:6] * 1e-3
            tau = self.taus[i] + (g[6] * 1e-2 if sp.fit_time_offset else 0.0)
            ys = marker_positions_at(Y, Yd, d.times + tau, self.dt, d.steps)
            ym = d.meas @ R.T + t
            out.append(((ym - ys) * d.mask[:, :, None]).reshape(-1))
        return jnp.concatenate(out)

    def best_frames(self, Ys, th_opt):
        """Per recording (rotation vector, translation) minimising the loss for the simulation ``Ys``."""
        sp = self.space
        th = jnp.asarray(sp.theta0).at[sp.opt_idx].set(th_opt)
        out = []
        for i, (d, (Y, Yd)) in enumerate(zip(self.observed, Ys)):
            j = sp.offset(i)
            tau = self._tau(i, th)
            Q = jax.lax.stop_gradient(marker_positions_at(Y, Yd, d.times + tau, self.dt, d.steps))
            w = d.mask[:, :, None]
            P = d.meas
            if not self.rot_fit:
                out.append((th[j:j + 3], th[j + 3:j + 6] * 1e-3))
                continue
            if not self.can_rot[i]:
                W = jnp.sum(w)
                out.append((jnp.zeros(3), jnp.sum(w * (Q - P), (0, 1)) / W))
                continue
            R, t = kabsch(P.reshape(-1, 3), Q.reshape(-1, 3), d.mask.reshape(-1))
            out.append((rotation_vector(R), t))
        return out

    def projected(self, Ys, th_opt):
        """The full theta at ``th_opt`` with the frames at their closed-form optimum for the simulation ``Ys``."""
        return self.space.full_theta(th_opt, self.best_frames(Ys, th_opt))

    def optimum(self, th_opt, V):
        """The full theta at ``th_opt`` (simulated with basis ``V``), frames at their optimum (traceable)."""
        return self.projected(self.sim(self.space.phys_of(th_opt), V), th_opt)

    def clip(self, th_opt, V=None):
        """``th_opt`` clipped to the bounds and, for "corrected", to the trust region of the basis ``V``."""
        sp = self.space
        th_opt = jnp.clip(th_opt, sp.lo_o, sp.hi_o)
        if getattr(self.sim, "corrected", False):
            V = self.sim.basis if V is None else V
            logp0 = jnp.log(jnp.asarray([sp.p0[k] for k in sp.fit], jnp.float64))
            th_opt = th_opt.at[:sp.nphys].set(jnp.clip(th_opt[:sp.nphys], V.lo - logp0, V.hi - logp0))
        return th_opt

    def loss_mm2(self, th_opt, V=None):
        """Mean squared marker error (mm^2) at the optimizer's subvector ``th_opt`` (clipped to the bounds)."""
        th_opt = self.clip(th_opt, V)  # line-search trials never leave the bounds
        return self.loss_of(self.sim(self.space.phys_of(th_opt), V), th_opt)

    def loss_of(self, Ys, th_opt):
        """Mean squared marker error (mm^2) of the simulation ``Ys`` at ``th_opt`` (frames at their optimum)."""
        r = self.residuals(Ys, self.projected(Ys, th_opt))
        return jnp.sum(r**2) / self.n_total * 1e6

    def vp_residuals(self, th_opt):
        """Residuals at ``th_opt`` with the frames re-fitted (compiled simulation, current basis)."""
        Ys = self.sim.jitted(self.space.phys_of(th_opt), self.sim.basis)
        return self.residuals(Ys, self.projected(Ys, th_opt))


class WhitenedLoss:
    """The loss in whitened coordinates phi, theta = theta_start + S phi (clipped to the bounds), normalised to
    O(1) at the start so that the first L-BFGS trial step is moderate.

    Alpha and beta (and E with the offset) are strongly correlated, so S S^T = (J^T J)^-1 from the Gauss-Newton
    matrix at the start (J by central differences, frames re-fitted): the loss Hessian in phi is ~ I."""

    def __init__(self, problem: Problem, sim0):
        self.problem = problem
        sp = problem.space
        th_start = sp.start()  # the initial loss from the start simulation (no extra compilation)
        r_start = problem.residuals(sim0, problem.projected(sim0, th_start))
        self.L0 = L0 = float(jnp.sum(r_start**2) / problem.n_total * 1e6)
        if not np.isfinite(L0) or L0 <= 0:
            raise SoftjaxError(f"initial loss is {L0!r}: check the recordings and the initial parameters")
        cols = []
        for i in range(len(sp.opt_idx)):
            e = jnp.zeros(len(sp.opt_idx)).at[i].set(1e-3)
            cols.append((problem.vp_residuals(th_start + e) - problem.vp_residuals(th_start - e)) / 2e-3)
        Jst = np.stack([np.asarray(c) for c in cols], 1)
        Hgn = Jst.T @ Jst
        Hgn = Hgn + 1e-12 * np.trace(Hgn) * np.eye(len(Hgn))
        w_h, Q_h = np.linalg.eigh(Hgn)
        # scaled so that the normalised loss has unit Hessian in phi: loss ~ |r|^2 / |r_start|^2
        self.S = jnp.asarray(Q_h / np.sqrt(np.clip(w_h, 1e-300, None)) * np.sqrt(float(jnp.sum(r_start**2)) / 2.0))
        self.th_start = th_start

    def to_theta(self, phi, V=None):
        """The optimizer's subvector of theta at ``phi`` (clipped to the bounds and the trust region of ``V``)."""
        return self.problem.clip(self.th_start + self.S @ phi, V)

    def __call__(self, phi, V=None):
        return self.problem.loss_mm2(self.to_theta(phi, V), V) / self.L0

    def inside_bounds(self, phi):
        """phi moved to where its theta is clipped to the bounds (same loss; the gradient there not zero)."""
        th = np.asarray(self.to_theta(phi))
        return jnp.asarray(np.linalg.solve(np.asarray(self.S), th - np.asarray(self.th_start)))

    def parameters(self, phi) -> dict:
        """alpha, beta, E (floats) at ``phi``."""
        return self.problem.space.floats_of(self.to_theta(phi))

    def at_bounds(self, phi) -> list[str]:
        return self.problem.space.at_bounds(self.to_theta(phi))
