"""Time integration of the full-order model: nonlinear (eq. 1) and linearized (eq. 9).

Both step the second-order form M a + D v + f(d) = H^T z with the one-step family of
:mod:`softjax.integrators` (``trapezoidal`` by default, ``backward-euler``).

Damping is Rayleigh, D = alpha M + beta K0 with K0 = K(q0) at the reference equilibrium (the choice of the paper's
linearization, eq. 5, and of the contract). The nonlinear solver is a modified Newton method on a1 with the
iteration matrix S = M + g1 h D + b1 h^2 K factorized at q0 and refactorized at the current state only when
convergence slows; convergence is checked every step. A step that fails (an inverted element, no convergence) is
retried with S refactorized at the step's start, then as 1, 2, 4, 8, 16 backward-Euler substeps (the pressures
held; L-stable and independent of the huge acceleration right after a sudden release of ballooned cavities); if
that fails too, :class:`ConvergenceError` names the time and the pressure.
Step convergence: ||R|| <= rtol * max(||f_g||, ||M a + D v||, ||F_int - H^T z||) with rtol = 1e-5, or the last
displacement correction max|du| <= utol (default 1e-6 of the bounding-box diagonal, 3.5e-7 m
on the arm) from a residual already within 1e3 rtol (then no further
residual is evaluated). Measured (arm_paper, 1 s after a 40 + 30 kPa step, trapezoidal): 2.96 modified-Newton
iterations per step, markers within 1.8e-6 m of a run with rtol = 1e-9 and no utol test (6.7 iterations per step)
for a tip excursion of ~8e-3 m; arm_coarse 0.3e-6 m. Pass ``utol=0`` for the residual test alone.

Sensitivities (``NonlinearSimulator.run(..., sensitivities=("alpha", "beta", "young_modulus"))``): d markers / d log p
by the tangent-linear model of the discrete steps, (M + c_d D + c_k K(u1)) s_a1 = -(D s_vs + dD/dp v1 + K(u1) s_us +
dr/dp), solved per step by conjugate gradients preconditioned with the step's iteration matrix (K(u1) s by a batched
JAX Hessian-vector product, never assembled). Exact derivative of the converged discrete solution (tested against
central differences of runs converged to rtol 1e-10: 2e-6 relative on the cube with the solves converged).
Measured on arm_coarse (bench/bench_sensitivities.py, dt = 2.08 ms): 3.4 CG iterations per step at the default
``sensitivity_rtol`` 1e-4, the run 2.3-4.7x as long as without (three forward differences: 3x, with 7-70x larger
errors, 0.2-1 % of the columns).

The linear simulator with Rayleigh D carries the products M v, K v, K d, M a, K a along the steps (M a from
S a = rhs), so a step is one SpMV and one solve (resynchronised by explicit products every 64 steps).
"""

from __future__ import annotations

import csv
import dataclasses
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .errors import ConvergenceError, ElementInversionError, SoftjaxError
from .equilibrium import solve_equilibrium
from .fem import FEModel, Material
from . import integrators
from .integrators import INTEGRATORS, integrator_amplification, n_steps
from .linalg import as_solver, factorize
from .linearize import Linearization
from .robot import tip_marker
from .schedule import PressureSchedule

__all__ = ["INTEGRATORS", "Trajectory", "LinearSimulator", "NonlinearSimulator", "integrator_amplification"]

@dataclasses.dataclass
class Trajectory:
    """Simulation output. ``markers`` (T, k, 3) are marker POSITIONS in m (model frame) at ``times`` (T,)."""

    times: np.ndarray
    markers: np.ndarray
    marker_names: list
    model: str
    integrator: str
    dt: float
    states_u: np.ndarray | None = None  # (S, n) free displacements from rest, every ``stride`` steps
    states_v: np.ndarray | None = None
    state_times: np.ndarray | None = None
    newton_iterations: np.ndarray | None = None
    refactorizations: int = 0
    seconds: float = 0.0
    substep_retries: int = 0  # nonlinear steps that needed the backward-Euler substeps
    # d markers / d log p (T, k, 3, P) for the parameters ``sensitivity_names`` (NonlinearSimulator.run's
    # ``sensitivities``): the tangent-linear model of the discrete equations, exact at their converged solution
    marker_sensitivities: np.ndarray | None = None
    sensitivity_names: tuple = ()
    sensitivity_iterations: np.ndarray | None = None  # per step, the sensitivity solve's iterations

    @property
    def tip(self) -> np.ndarray:
        i = self.marker_names.index(tip_marker(self.marker_names)) if self.marker_names else -1
        return self.markers[:, i]

    def to_csv(self, path) -> Path:
        """CSV per contract §6: ``time_s, <marker>_x, <marker>_y, <marker>_z, ...`` positions in m."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["time_s"] + [f"{n}_{c}" for n in self.marker_names for c in "xyz"])
            flat = self.markers.reshape(len(self.times), -1)
            for t, row in zip(self.times, flat):
                w.writerow([f"{t:.9g}"] + [f"{x:.12g}" for x in row])
        return path


def _progress(total, enabled, desc):
    if not enabled:
        return None
    try:
        import sys

        from tqdm.auto import tqdm

        # redraw at most every 5 s when stderr is not a terminal (CI logs), else at tqdm's default rate
        return tqdm(total=total, desc=desc, unit="step", leave=False,
                    mininterval=0.1 if sys.stderr.isatty() else 5.0)
    except ImportError:  # pragma: no cover
        return None


def _check_schedule(schedule, names):
    if not isinstance(schedule, PressureSchedule):
        raise SoftjaxError("schedule must be a softjax.PressureSchedule")
    if tuple(schedule.actuator_names) != tuple(names):
        raise SoftjaxError(
            f"schedule actuators {list(schedule.actuator_names)} do not match the model's {list(names)}"
        )


class LinearSimulator:
    """Linearized full-order dynamics (eq. 9) around (q0, z0), iteration matrix factorized once.

    State: x = (v, d), d = q - q0, input u = z - z0. Outputs marker positions markers_q0 + Phi d.
    """

    def __init__(self, lin: Linearization, dt: float, integrator: str = "trapezoidal", solver: str = "auto"):
        self.lin, self.dt, self.integrator = lin, float(dt), integrator
        self.scheme = integrators.integrator(integrator)
        self.coeffs = self.scheme.coeffs
        cd, ck = self.scheme.iteration_weights(self.dt)
        self.M, self.K, self.D = lin.M.tocsr(), lin.K.tocsr(), lin.D.tocsr()
        self.Ht = lin.H.T.tocsr()
        self._solver = as_solver(solver)
        S = (self.M + cd * self.D + ck * self.K).tocsc()
        self.S = self._solver.factorize(S)
        self._Mf = as_solver(solver).factorize(self.M.tocsc()) if self.scheme.needs_initial_acceleration else None
        # the mass with its structural zeros dropped (M is stored on K's 3x3-block pattern, 2/3 of it zero): the
        # Rayleigh step's one SpMV is M a, a third of K's memory traffic (K a follows from S a = rhs)
        self._Mc = self.M.copy()
        self._Mc.eliminate_zeros()
        self._Kf = None
        self._rayleigh = None  # whether D = alpha M + beta K (checked on first use)
        self.Phi = lin.C[:, lin.n:].tocsr()
        if lin.markers_q0 is None:
            raise SoftjaxError("the linearization has no marker positions (markers_q0)")
        self.y0 = np.asarray(lin.markers_q0)

    def _is_rayleigh(self) -> bool:
        """Whether D = alpha M + beta K holds (checked on a random vector), enabling the one-SpMV step."""
        if self._rayleigh is None:
            x = np.random.default_rng(0).standard_normal(self.lin.n)
            Dx = self.D @ x
            err = np.linalg.norm(Dx - self.lin.alpha * (self.M @ x) - self.lin.beta * (self.K @ x))
            self._rayleigh = bool(err <= 1e-10 * max(np.linalg.norm(Dx), 1e-300))
        return self._rayleigh

    def equilibrium(self, z) -> np.ndarray:
        """Static linear response d = K^-1 H^T (z - z0)."""
        if self._Kf is None:  # factorized once, kept for later runs
            self._Kf = factorize(self.K.tocsc())
        return self._Kf.solve(self.Ht @ (np.asarray(z) - self.lin.z0))

    def run(self, schedule: PressureSchedule, duration: float, *, initial="equilibrium", d0=None, v0=None,
            stride: int | None = None, progress: bool = False, feedback=None) -> Trajectory:
        """Integrate over ``duration`` s. ``initial``: "equilibrium" (linear static response to z(0)),
        "reference" (d = 0, the linearization point), "rest" (undeformed: d = rest - q0), or give d0/v0.

        ``feedback(t, markers) -> z``: closed loop. Called before each step with the time and marker positions
        (markers, 3) at the start of the step; returns the pressures (Pa) for the step, replacing the schedule's
        (which then only gives z(0)). A sampled controller holds its output between samples."""
        t_start = time.perf_counter()
        lin = self.lin
        _check_schedule(schedule, lin.actuator_names)
        nsteps = n_steps(duration, self.dt)
        h = self.dt
        scheme = self.scheme
        times = np.arange(nsteps + 1) * h
        U = schedule.sample(times) - lin.z0[None, :]
        n = lin.n
        if d0 is None:
            if initial == "equilibrium":
                d0 = self.equilibrium(schedule.sample([0.0])[0])
            elif initial == "reference":
                d0 = np.zeros(n)
            elif initial == "rest":
                d0 = (lin.rest - lin.q0).reshape(-1)[lin.free_dofs]
            else:
                raise SoftjaxError(f"unknown initial state {initial!r} (equilibrium, reference, rest)")
        d = np.array(d0, dtype=np.float64)
        v = np.zeros(n) if v0 is None else np.array(v0, dtype=np.float64)
        a = self._Mf.solve(self.Ht @ U[0] - self.D @ v - self.K @ d) if self._Mf is not None else np.zeros(n)
        Y = np.empty((nsteps + 1, self.Phi.shape[0]))
        Y[0] = self.y0 + self.Phi @ d
        keep = []
        bar = _progress(nsteps, progress, "linear")
        rayleigh = self._is_rayleigh()
        al, be = lin.alpha, lin.beta
        for k in range(1, nsteps + 1):
            if feedback is not None:
                U[k] = np.asarray(feedback(times[k - 1], Y[k - 1].reshape(-1, 3)), dtype=np.float64) - lin.z0
            ds, vs = scheme.predict(h, d, v, a)
            if not rayleigh:
                a = self.S.solve(self.Ht @ U[k] - self.D @ vs - self.K @ ds)
            else:
                # D = aM + bK: D vs + K ds from the products M v, K v, K d, M a, K a carried along, so a step
                # costs one SpMV (M a, on the mass's own nonzeros) and one solve; K a follows from
                # S a = (1 + cd a) M a + (cd b + ck) K a = rhs. Re-synchronised every 64 steps.
                if (k - 1) % 64 == 0:
                    prods = self._Mc @ v, self.K @ v, self.K @ d, self._Mc @ a, self.K @ a
                pred = scheme.carried_predict(h, prods)
                rhs = scheme.carried_rhs(self.Ht @ U[k], al, be, pred)
                a = self.S.solve(rhs)
                prods = scheme.carried_correct(h, al, be, rhs, pred, self._Mc @ a)
            d, v = scheme.correct(h, ds, vs, a)
            Y[k] = self.y0 + self.Phi @ d
            if stride and k % stride == 0:
                keep.append((times[k], d.copy(), v.copy()))
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        if not np.all(np.isfinite(Y)):
            raise SoftjaxError("linear simulation produced non-finite values (unstable time step?)")
        base = (lin.q0 - lin.rest).reshape(-1)[lin.free_dofs]
        return Trajectory(
            times, Y.reshape(nsteps + 1, -1, 3), list(lin.marker_names), "linear", self.integrator, h,
            states_u=np.array([base + s[1] for s in keep]) if keep else None,
            states_v=np.array([s[2] for s in keep]) if keep else None,
            state_times=np.array([s[0] for s in keep]) if keep else None,
            seconds=time.perf_counter() - t_start,
        )


def _sensitivity_functions(model: FEModel):
    """Jitted, once per model: the static force's directional derivatives in (u, E), columns of K(u) Su + dr/dE dE,
    and the markers' in u (the sensitivities' products)."""
    fns = model.__dict__.get("_sensitivity_fns")
    if fns is None:
        import jax

        def force_jvp(u, mat, z, g, Su, dE):
            f = lambda uu, EE: model.residual(uu, mat._replace(young_modulus=EE), z, g)  # noqa: E731
            return jax.vmap(lambda s, d: jax.jvp(f, (u, mat.young_modulus), (s, d))[1], in_axes=(1, 0),
                            out_axes=1)(Su, dE)

        def marker_jvp(u, Su):
            return jax.vmap(lambda s: jax.jvp(model.marker_positions, (u,), (s,))[1], in_axes=1, out_axes=-1)(Su)

        fns = model.__dict__["_sensitivity_fns"] = (jax.jit(force_jvp), jax.jit(marker_jvp))
    return fns


class _Anderson:
    """Anderson acceleration (type II, memory m) of the modified-Newton fixed point a <- a + f(a), f = -S^-1 R(a):
    the next correction f - (dA + dF) gamma with gamma the least-squares fit of f by the last m differences dF of f
    (normal equations, m x m; Walker & Ni, SIAM J. Numer. Anal. 49, 2011). For a linear residual it is GMRES on the
    preconditioned system; here it removes the slow error modes a stale iteration matrix S leaves."""

    def __init__(self, n: int, m: int):
        self.m, self.dA, self.dF = m, np.empty((n, m)), np.empty((n, m))
        self.reset()

    def reset(self) -> None:
        self.count, self.prev = 0, None

    def correction(self, a, f):
        if self.m == 0:
            return f
        prev, self.prev = self.prev, (a, f)
        if prev is None:
            return f
        j = self.count % self.m
        self.dA[:, j] = a - prev[0]
        self.dF[:, j] = f - prev[1]
        self.count += 1
        c = min(self.count, self.m)
        dF = self.dF[:, :c]
        G = dF.T @ dF
        G[np.diag_indices(c)] += 1e-14 * np.trace(G) + 1e-300
        gamma = np.linalg.solve(G, dF.T @ f)
        return f - (self.dA[:, :c] + dF) @ gamma


class NonlinearSimulator:
    """Nonlinear full-order dynamics M a + D v + grad Pi(u; z(t), g) = 0 (eq. 1) with Rayleigh D = aM + bK0.

    Each step solves for the end acceleration by modified Newton (the iteration matrix S = M + c_d D + c_k K kept
    factorized over many steps, refreshed when the iterations slow down), to relative residual ``rtol``.
    ``anderson_memory`` > 0 (e.g. 3): Anderson acceleration of that memory, with a later refresh: 1.3x faster at
    10 ms steps on arm_coarse's large motions, no faster at 2.5 ms; opt-in, because it moves each step's solution
    within the tolerance in a less smooth way in the parameters (``softjax reproduce``'s corrected fit then did not
    converge in its 15 rounds). The default 0 is plain modified Newton."""

    def __init__(self, model: FEModel, dt: float, integrator: str = "trapezoidal", *, material: Material | None = None,
                 alpha: float | None = None, beta: float | None = None, gravity=None, reference_u=None,
                 reference_z=None, rtol: float = 1e-5, utol: float | None = None, max_iter: int = 25,
                 solver: str = "auto", anderson_memory: int = 0):
        robot = model.robot
        if material is None:
            if robot is None:
                raise SoftjaxError("material not given and the model has no robot description")
            material = robot.material
        self.model, self.material, self.dt, self.integrator = model, material, float(dt), integrator
        self.alpha = float(robot.rayleigh_alpha if alpha is None else alpha)
        self.beta = float(robot.rayleigh_beta if beta is None else beta)
        g = robot.gravity if (gravity is None and robot is not None) else (gravity if gravity is not None else (0, 0, 0))
        self.g = jnp.asarray(g, dtype=jnp.float64)
        self.scheme = integrators.integrator(integrator)
        self.coeffs = self.scheme.coeffs
        if utol is None:  # 1e-6 of the model's size (bounding-box diagonal): 3.5e-7 m on the arm
            pts = np.asarray(model.mesh.points)
            utol = 1e-6 * float(np.linalg.norm(pts.max(0) - pts.min(0)))
        self.rtol, self.utol, self.max_iter = rtol, float(utol), max_iter
        self.sensitivity_rtol = self.SENSITIVITY_RTOL
        self._solver = as_solver(solver)
        zr = np.zeros(model.m) if reference_z is None else np.asarray(reference_z, dtype=np.float64)
        reference_u_given = reference_u is not None
        if reference_u is None:
            reference_u = solve_equilibrium(model, material, zr, np.asarray(self.g)).u
        self.reference_u = np.asarray(reference_u)
        self.M = model.mass_matrix(material.density)
        self.K0 = model.stiffness(self.reference_u, material, zr)
        self.D = (self.alpha * self.M + self.beta * self.K0).tocsr()
        self._Mf = as_solver(solver).factorize(self.M.tocsc())
        self._c_d, self._c_k = self.scheme.iteration_weights(self.dt)
        self._Mg = (self.M + self._c_d * self.D).tocsr()  # M a1 + D v1 = Mg a1 + D vs: one SpMV per iteration
        self.S = self._solver.factorize((self.M + self._c_d * self.D + self._c_k * self.K0).tocsc())
        self.residual_log = None  # set to a list to record (step, iteration, ||R||)
        # refresh S at a step's converged state when the step needed >= max(6, the fewest since S was last
        # refreshed + excess) iterations, at most every 5 steps (a refactorization costs ~18 iterations on
        # arm_coarse); excess 3 with Anderson acceleration, 0 (>= 6) without
        self._refac_iters, self._refac_excess, self._refac_gap = 6, (3 if anderson_memory else 0), 5
        if (not isinstance(anderson_memory, (int, np.integer)) or isinstance(anderson_memory, bool)
                or anderson_memory < 0):
            raise SoftjaxError(f"anderson_memory must be a non-negative integer, got {anderson_memory!r}")
        self._anderson = _Anderson(model.n, int(anderson_memory))
        # an accelerated correction must at least halve the residual, else the plain one is taken and the step goes
        # on as plain modified Newton (0.8 let one hard step on arm_coarse settle 3.5 mm from the tight solution)
        self._anderson_reject = 0.5
        self._fg = -np.asarray(model.gravity_force(material, self.g))
        self.f_scale = float(np.linalg.norm(self._fg)) or 1.0
        self._own_reference, self._zr = reference_u_given is False, zr
        self._Ss = self.S  # the sensitivities' iteration matrix (the primal's, or a fresher one of their own)

    def static_residual(self, u, z):
        return np.asarray(self.model.residual(jnp.asarray(u), self.material, jnp.asarray(z), self.g))

    def _residual_ok(self, u, z):
        """Static residual and whether the state is admissible (finite energy: no element with J <= 0)."""
        e, r = self.model.energy_and_residual(jnp.asarray(u), self.material, jnp.asarray(z), self.g)
        r = np.asarray(r)
        return r, bool(np.isfinite(float(e)) and np.all(np.isfinite(r)))

    def energy(self, u, v, z=None) -> float:
        """Total energy 1/2 v^T M v + Pi(u) (elastic + gravity + pressure potential at fixed z)."""
        z = np.zeros(self.model.m) if z is None else z
        return float(0.5 * v @ (self.M @ v) + self.model.energy(jnp.asarray(u), self.material, jnp.asarray(z), self.g))

    def _refactor(self, u, z):
        K = self.model.pattern.symmetric_csc(self.model.tangent_values(jnp.asarray(u), self.material, jnp.asarray(z)))
        S = self._Mg.tocsc() + self._c_k * K
        self.S = self._Ss = self._solver.factorize(S)

    def _matrices(self, h, scheme, K):
        """(Mg, S) for step size h and the integrator ``scheme``: Mg = M + g1 h D, S = Mg + b1 h^2 K."""
        cd, ck = scheme.iteration_weights(h)
        Mg = (self.M + cd * self.D).tocsr()
        return Mg, self._solver.factorize((Mg + ck * K).tocsc())

    def _step(self, u, v, a, z1, h, since_refac, *, allow_refresh=True, mats=None, scheme=None):
        """One modified-Newton step of size h. Returns (ok, iterations, refreshed, (u1, v1, a1), cause, refacs)."""
        model = self.model
        scheme = self.scheme if scheme is None else scheme
        ck = scheme.iteration_weights(h)[1]
        Mg, S = (self._Mg, self.S) if mats is None else mats
        us, vs = scheme.predict(h, u, v, a)
        a1 = scheme.first_guess(a)  # the displacement predictor u1 = u0 + h v0
        converged, last, refreshed, refacs = False, np.inf, False, 0
        da = None
        Dvs = self.D @ vs
        rn, scale, it = np.inf, 1.0, 0
        aa = self._anderson
        aa.reset()
        accelerated = plain_only = False  # whether the last correction was Anderson's; whether Anderson is off
        plain = f = None  # the plain modified-Newton iterate and correction beside an accelerated one
        for it in range(1, self.max_iter + 1):
            u1, v1 = scheme.correct(h, us, vs, a1)
            r_static, ok = self._residual_ok(u1, z1)
            cut = 0
            while da is not None and cut < 8 and not ok:
                da = 0.5 * da  # the full correction inverted an element: take half of it
                a1 = a1 - da
                u1, v1 = scheme.correct(h, us, vs, a1)
                r_static, ok = self._residual_ok(u1, z1)
                cut += 1
            R = Mg @ a1 + Dvs + r_static
            rn = float(np.linalg.norm(R))
            if self.residual_log is not None:
                self.residual_log.append((self._k, it, rn))
            # force scale: weight, inertia + damping forces, elastic + pressure forces
            scale = max(self.f_scale, float(np.linalg.norm(R - r_static)), float(np.linalg.norm(r_static - self._fg)))
            if not (ok and np.isfinite(rn)):
                break  # inverted element (even after halving the correction) or non-finite residual
            stalled = rn > 0.5 * last
            if rn <= self.rtol * scale or (stalled and not accelerated and rn <= 1e3 * self.rtol * scale):
                converged = True  # converged, or stalled at the round-off floor just above rtol
                break
            if accelerated and rn > self._anderson_reject * last:
                # Anderson's step did not halve the residual: take the plain correction instead, and plain
                # modified Newton for the rest of this step (a hard step: the iteration matrix far from the tangent)
                a1, da, accelerated, plain_only = plain, f, False, True
                continue
            # a refactorization costs ~18 modified-Newton iterations on arm_coarse: only when contraction is poor
            if allow_refresh and mats is None and it > 1 and (rn > 0.7 * last or it >= 10) and not refreshed:
                self._refactor(u1, z1)  # slow contraction: refresh the iteration matrix here
                Mg, S = self._Mg, self.S
                refacs += 1
                refreshed = True
                aa.reset()  # a new fixed-point map: Anderson's history restarts
            last = rn
            f = -S.solve(R)  # the modified-Newton correction
            if ck * float(np.max(np.abs(f))) <= self.utol and rn <= 1e3 * self.rtol * scale:
                # the displacement correction is below utol: accept the corrected state without another
                # residual evaluation (the residual it came from was already within 1e3 rtol)
                a1 = a1 + f
                u1, v1 = scheme.correct(h, us, vs, a1)
                converged = True
                break
            da = f if plain_only else aa.correction(a1, f)
            accelerated = da is not f
            plain = a1 + f if accelerated else None  # the fallback if the accelerated iterate does not halve R
            a1 = a1 + da
        cause = ""
        if not converged:
            jmin = float(np.min(np.asarray(model.element_jacobians(jnp.asarray(us + ck * a1)))))
            cause = "element inversion (J <= 0)" if not (jmin > 0) else (
                "non-finite residual" if not np.isfinite(rn) else f"residual {rn / scale:.2e} after {it} iterations")
        return converged, it, refreshed, (u1, v1, a1), cause, refacs

    def _substeps_run(self, u, v, a, z1, h, n_sub):
        """The step h as n_sub backward-Euler substeps (iteration matrix for h / n_sub refactorized at each
        substep's start). Backward Euler does not use the acceleration at the step's start (b0 = g0 = 0), which
        is huge right after a sudden pressure change, and is L-stable; it satisfies the equation of motion at the
        step's end like the trapezoidal rule, so the trapezoidal steps continue from its state. Used only to get
        past a step the trapezoidal rule could not take (one O(h^2) local error)."""
        hs = h / n_sub
        its, refacs = 0, 0
        be = integrators.integrator("backward-euler")
        self._substeps = []  # (scheme, h, (Mg, S), (u1, v1)) of each substep, for the sensitivities
        for _ in range(n_sub):
            K = self.model.pattern.symmetric_csc(self.model.tangent_values(jnp.asarray(u), self.material,
                                                                           jnp.asarray(z1)))
            mats = self._matrices(hs, be, K)
            refacs += 1
            ok, it, _, (u, v, a), cause, _ = self._step(u, v, a, z1, hs, 0, allow_refresh=False, mats=mats,
                                                        scheme=be)
            its += it
            if not ok:
                return False, its, refacs, (u, v, a), cause + f" (in {n_sub} substeps)"
            self._substeps.append((be, hs, mats, (u, v)))
        return True, its, refacs, (u, v, a), ""

    # ---------------------------------------------------------------- sensitivities (tangent-linear model)
    SENSITIVITY_PARAMETERS = ("alpha", "beta", "young_modulus")
    # relative residual of each step's sensitivity solve (arm_coarse: 1e-4 gives 3.6 CG iterations per step and
    # 2e-4 relative error of the columns, 1e-6 5.1 iterations; forward differences of step 3e-3 err by 0.2-1 %)
    SENSITIVITY_RTOL = 1e-4

    def _sensitivity_setup(self, names):
        """Jitted products and the damping derivatives for d/d log p, p in ``names``."""
        import jax

        names = tuple(names)
        bad = [k for k in names if k not in self.SENSITIVITY_PARAMETERS]
        if bad or len(set(names)) != len(names):
            raise SoftjaxError(f"sensitivities {names!r}: each one of {', '.join(self.SENSITIVITY_PARAMETERS)}, once")
        model, mat, g = self.model, self.material, self.g
        E = jnp.asarray(float(mat.young_modulus), jnp.float64)
        fns = _sensitivity_functions(model)
        mat_j = Material(E, jnp.asarray(float(mat.poisson_ratio)), jnp.asarray(float(mat.density)))
        self._force_jvp = lambda u, z, Su, dE: fns[0](u, mat_j, z, g, Su, dE)  # noqa: E731
        self._marker_jvp = fns[1]
        self._dE = jnp.asarray([float(E) if k == "young_modulus" else 0.0 for k in names])
        dD = []  # d D / d log p as sparse matrices
        for k in names:
            if k == "alpha":
                dD.append(self.alpha * self.M)
            elif k == "beta":
                dD.append(self.beta * self.K0)
            else:  # D = beta K0(E), K0 = K(u_ref(E); E): d/dlogE = beta (dK/dlogE + dK/du du_ref/dlogE)
                ur, zr = jnp.asarray(self.reference_u), jnp.asarray(self._zr)
                du = np.zeros(model.n)
                if self._own_reference:  # u_ref is this simulator's gravity equilibrium: it moves with E
                    fE = np.asarray(self._force_jvp(ur, zr, jnp.zeros((model.n, 1)), E[None]))[:, 0]
                    du = -self._solver.factorize(self.K0.tocsc()).solve(fE)
                tv = lambda uu, EE: model.tangent_values(uu, mat_j._replace(young_modulus=EE), zr)  # noqa: E731
                dv = jax.jvp(tv, (ur, E), (jnp.asarray(du), E))[1]
                dD.append(self.beta * model.pattern.matrix(dv))
        self._dD = [m.tocsr() for m in dD]
        return names

    def _sensitivity_step(self, sens, scheme, h, Mg, S, u1, v1, z1, *, own=True):
        """Propagate (Su, Sv, Sa) (n, P) through one step: M sa1 + D sv1 + dD v1 + K(u1) su1 + dr/dp = 0 with
        (su1, sv1) = scheme.correct(h, scheme.predict(h, su, sv, sa), sa1), i.e. (Mg + ck K(u1)) sa1 = b, solved by
        conjugate gradients preconditioned with S (the step's iteration matrix; a fresh one at u1 when they
        converge slowly), one column per parameter. Returns (sens, iterations)."""
        Su, Sv, Sa = sens
        Sus, Svs = scheme.predict(h, Su, Sv, Sa)
        ck = scheme.iteration_weights(h)[1]
        u1j, z1j = jnp.asarray(u1), jnp.asarray(z1)
        zero_E = jnp.zeros_like(self._dE)
        const = self.D @ Svs + np.stack([m @ v1 for m in self._dD], 1)
        # start: sa1 = -(b0/b1) sa (the primal's first guess); one product gives the start's residual
        x = -(self.scheme.b0 / self.scheme.b1) * Sa if scheme is self.scheme else np.zeros_like(Sa)
        F = np.asarray(self._force_jvp(u1j, z1j, jnp.asarray(Sus + ck * x), self._dE))
        r = -(const + Mg @ x + F)
        # force scale per column: the damping-force and static-force derivatives, the E column at least its
        # elastic force at the start; an absolute floor of 1e-12 of the weight (a column still all zero)
        scale = np.maximum.reduce([self._sens_floor, np.linalg.norm(const, axis=0), np.linalg.norm(F, axis=0)])
        tol = self.sensitivity_rtol * scale
        zr = S.solve(r)
        p, rz = zr.copy(), np.sum(r * zr, 0)
        for it in range(1, 41):
            act = np.flatnonzero(np.linalg.norm(r, axis=0) > tol)  # the columns still iterating
            if act.size == 0:
                break
            if it == 8 and own:  # slow: an iteration matrix at u1 for this and the next steps, CG restarted
                K = self.model.pattern.symmetric_csc(self.model.tangent_values(u1j, self.material, z1j))
                S = self._Ss = self._solver.factorize((Mg + ck * K).tocsc())
                zr = S.solve(r)
                p, rz = zr.copy(), np.sum(r * zr, 0)
            pa = p[:, act]
            Ap = Mg @ pa + np.asarray(self._force_jvp(u1j, z1j, jnp.asarray(ck * pa), zero_E[act]))
            pAp = np.sum(pa * Ap, 0)
            step = np.where(pAp > 0, rz[act] / np.where(pAp > 0, pAp, 1.0), 0.0)
            x[:, act] += step * pa
            r[:, act] -= step * Ap
            za = S.solve(r[:, act])
            rz_new = np.sum(r[:, act] * za, 0)
            p[:, act] = za + (rz_new / np.where(rz[act] != 0, rz[act], 1.0)) * pa
            rz[act] = rz_new
        else:
            raise ConvergenceError(f"sensitivity solve did not converge at step {self._k}: relative residual "
                                   f"{float(np.max(np.linalg.norm(r, axis=0) / scale)):.2e} after 40 iterations")
        Su1, Sv1 = scheme.correct(h, Sus, Svs, x)
        return (Su1, Sv1, x), it - 1

    def run(self, schedule: PressureSchedule, duration: float, *, initial="equilibrium", u0=None, v0=None,
            stride: int | None = None, progress: bool = False, feedback=None, sensitivities=None) -> Trajectory:
        """Integrate over ``duration`` s. ``initial``: "equilibrium" (static equilibrium under gravity and z(0)),
        "rest" (undeformed, released under gravity), or give ``u0``/``v0`` (free displacements / velocities).
        ``feedback(t, markers) -> z``: closed loop, as in :meth:`LinearSimulator.run`.

        ``sensitivities``: names from ("alpha", "beta", "young_modulus"): the trajectory also carries d markers /
        d log p, the tangent-linear model of the discrete steps (exact derivative of their converged solution, the
        reference equilibrium's and the initial equilibrium's dependence on E included; D's beta K0 moves with E
        through K0). Costs one batched Hessian-vector product and solve per iteration, ~3-5 iterations per step
        (relative residual ``sensitivity_rtol``, default 1e-4). Open loop only."""
        t_start = time.perf_counter()
        model = self.model
        _check_schedule(schedule, model.cavity_names)
        nsteps = n_steps(duration, self.dt)
        h = self.dt
        times = np.arange(nsteps + 1) * h
        Z = schedule.sample(times)
        u0_given = u0 is not None
        if u0 is None:
            if initial == "equilibrium":
                u0 = solve_equilibrium(model, self.material, Z[0], np.asarray(self.g), u0=self.reference_u).u
            elif initial == "rest":
                u0 = np.zeros(model.n)
            else:
                raise SoftjaxError(f"unknown initial state {initial!r} (equilibrium, rest)")
        u = np.array(u0, dtype=np.float64)
        v = np.zeros(model.n) if v0 is None else np.array(v0, dtype=np.float64)
        a = -self._Mf.solve(self.D @ v + self.static_residual(u, Z[0]))
        Y = np.empty((nsteps + 1, len(model.marker_names), 3))
        Y[0] = np.asarray(model.marker_positions(jnp.asarray(u)))
        sens = dY = sens_its = None
        if sensitivities:
            if feedback is not None:
                raise SoftjaxError("sensitivities are for open-loop runs (no feedback)")
            names = self._sensitivity_setup(sensitivities)
            P = len(names)
            Su = np.zeros((model.n, P))
            uj, zj = jnp.asarray(u), jnp.asarray(Z[0])
            fE = np.asarray(self._force_jvp(uj, zj, jnp.zeros((model.n, P)), self._dE))  # dr/dlog p at u0
            # the sensitivity solves' force floor: the E column's elastic force at the start, 1e-12 of the weight
            self._sens_floor = np.maximum(np.linalg.norm(fE, axis=0), 1e-12 * self.f_scale)
            if initial == "equilibrium" and not u0_given:
                # d u0 / d log E = -K(u0)^-1 dr/dlogE; then a0's derivative vanishes (r(u0) = 0 for all E)
                if np.any(fE):
                    K = self.model.pattern.symmetric_csc(self.model.tangent_values(uj, self.material, zj))
                    Su = -self._solver.factorize(K).solve(fE)
            Sv = np.zeros((model.n, P))
            Sa = -self._Mf.solve(np.asarray(self._force_jvp(uj, zj, jnp.asarray(Su), self._dE))
                                 + np.stack([m @ v for m in self._dD], 1))
            sens = (Su, Sv, Sa)
            dY = np.empty(Y.shape + (P,))
            dY[0] = np.asarray(self._marker_jvp(jnp.asarray(u), jnp.asarray(Su)))
            sens_its = np.zeros(nsteps + 1, dtype=np.int32)
            self._Ss = self.S
        iters = np.zeros(nsteps + 1, dtype=np.int32)
        keep, refac, since_refac = [], 0, 0
        fewest = None  # the fewest iterations of a step since the iteration matrix was last refreshed
        bar = _progress(nsteps, progress, "nonlinear")
        retries = 0
        for k in range(1, nsteps + 1):
            if feedback is not None:
                Z[k] = np.asarray(feedback(times[k - 1], Y[k - 1]), dtype=np.float64)
            z1 = Z[k]
            self._k = k
            ok, it, refreshed, (u1, v1, a1), cause, r_refac = self._step(u, v, a, z1, h, since_refac)
            substeps = None
            refac += r_refac
            if r_refac:
                since_refac = 0
            if not ok:
                # retry: the iteration matrix at the current state, then 1, 2, 4, ... 16 backward-Euler substeps
                self._refactor(u, z1)
                refac += 1
                since_refac = 0
                ok, it2, refreshed, (u1, v1, a1), cause, r2 = self._step(u, v, a, z1, h, 0, allow_refresh=False)
                it += it2
                refac += r2
                n_sub = 1
                retries += 0 if ok else 1
                while not ok and n_sub <= 16:
                    ok, it2, r2, (u1, v1, a1), cause = self._substeps_run(u, v, a, z1, h, n_sub)
                    it += it2
                    refac += r2
                    n_sub *= 2
                    substeps = self._substeps if ok else None
                refreshed = True
                if not ok:
                    partial = Trajectory(times[:k], Y[:k], list(model.marker_names), "nonlinear", self.integrator,
                                         h, newton_iterations=iters[:k], refactorizations=refac)
                    err = ElementInversionError if "inversion" in cause else ConvergenceError
                    raise err(f"nonlinear step did not converge at t = {times[k]:.6g} s: {cause} (dt = {h:g} s, also "
                              f"with the tangent refreshed and backward-Euler substeps; max pressure "
                              f"{z1.max() / 1e3:.4g} kPa: a load beyond the model's limit?)", partial)
                self._refactor(u1, z1)  # the original step size again from here on
                refac += 1
            iters[k] = it
            if sens is not None:
                if substeps is None:  # the step as taken (its iteration matrix: the primal's or the sensitivities')
                    sens, sens_its[k] = self._sensitivity_step(sens, self.scheme, h, self._Mg, self._Ss, u1, v1, z1)
                else:
                    for sch, hs, (Mg_s, S_s), (us1, vs1) in substeps:
                        sens, n_it = self._sensitivity_step(sens, sch, hs, Mg_s, S_s, us1, vs1, z1, own=False)
                        sens_its[k] += n_it
                dY[k] = np.asarray(self._marker_jvp(jnp.asarray(u1), jnp.asarray(sens[0])))
            u, v, a = u1, v1, a1
            since_refac += 1
            if refreshed or r_refac:
                fewest = None
            else:
                fewest = it if fewest is None else min(fewest, it)
            if (fewest is not None and it >= max(self._refac_iters, fewest + self._refac_excess)
                    and since_refac >= self._refac_gap):
                fewest = None
                # slow contraction (the configuration moved away from the factorized one): refresh the
                # iteration matrix at the converged state for the following steps
                self._refactor(u, z1)
                refac += 1
                since_refac = 0
            Y[k] = np.asarray(model.marker_positions(jnp.asarray(u)))
            if stride and k % stride == 0:
                keep.append((times[k], u.copy(), v.copy()))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(newton=it, refresh=False)  # drawn with the next update (mininterval)
        if bar is not None:
            bar.close()
        return Trajectory(
            times, Y, list(model.marker_names), "nonlinear", self.integrator, h,
            states_u=np.array([s[1] for s in keep]) if keep else None,
            states_v=np.array([s[2] for s in keep]) if keep else None,
            state_times=np.array([s[0] for s in keep]) if keep else None,
            newton_iterations=iters, refactorizations=refac, seconds=time.perf_counter() - t_start,
            substep_retries=retries, marker_sensitivities=dY,
            sensitivity_names=tuple(sensitivities) if sensitivities else (), sensitivity_iterations=sens_its,
        )
