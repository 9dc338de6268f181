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

The pieces: :mod:`identification.problem` (recordings, simulation, registration, parameters, loss),
:mod:`identification.optimize` (optimizer, stopping, checkpoint) and :mod:`identification.uncertainty`; this
module composes them (:func:`fit_parameters`) and holds the result (:class:`FitResult`).
"""

from __future__ import annotations

import dataclasses
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float

import softjax as sj
from softjax.errors import SoftjaxError

from .optimize import Checkpoint, Descent, Stopping, optimize, signature
from .problem import (
    PARAMETERS, ParameterSpace, Problem, Recording, Simulation, WhitenedLoss, check_recordings,
    initial_registration, marker_positions_at, parameter_bounds, parse_parameters, presearch_young_modulus,
    starting_values, time_offsets,
)
from .registration import rotation_matrix
from .uncertainty import correlated_pairs, standard_errors

__all__ = ["Recording", "FitResult", "fit_parameters", "PARAMETERS"]


@dataclasses.dataclass
class FitResult:
    """Outcome of :func:`fit_parameters`; p = number of fitted parameters (``names``), per recording F frames of k
    markers."""

    values: dict
    std: dict
    correlation: Float[np.ndarray, "p p"]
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
    # "corrected": the reduced model's Fisher standard errors (std: the nonlinear model's)
    std_details: dict = dataclasses.field(default_factory=dict)
    # per recording (F, k, 3) model frame
    simulated: list[Float[np.ndarray, "F k 3"]] = dataclasses.field(default_factory=list, repr=False)
    # registered measurements (F, k, 3)
    measured: list[Float[np.ndarray, "F k 3"]] = dataclasses.field(default_factory=list, repr=False)
    times: list[Float[np.ndarray, "F"]] = dataclasses.field(default_factory=list, repr=False)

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
        for key, sd in self.std_details.items():
            out[key] = {k: float(v) for k, v in sd.items()}
        return out


class _Laps:
    """Seconds per phase: each call books the time since the previous one under ``name``."""

    def __init__(self, t_start: float):
        self.timings: dict = {}
        self._last = t_start

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.timings[name] = self.timings.get(name, 0.0) + now - self._last
        self._last = now


def _mode1(model, phys: dict):
    """(frequency in Hz, Rayleigh damping ratio) of the lowest mode at the fitted values; None for what could not
    be computed (the equilibrium or the eigensolve failed)."""
    f1 = zeta = None
    try:
        mat = sj.Material(phys["young_modulus"], model.robot.poisson_ratio, model.robot.density)
        eq = sj.solve_equilibrium(model, mat)
        lin = sj.linearize(model, eq.u, None, mat, alpha=phys["alpha"], beta=phys["beta"])
        f, _ = sj.lowest_modes(lin.K, lin.M, 1)
        f1 = float(f[0])
        zeta = float(sj.modal_damping_ratios(f, phys["alpha"], phys["beta"])[0])
    except SoftjaxError:
        pass
    return f1, zeta


def _registrations(problem: Problem, theta: np.ndarray, methods, recs):
    """Per recording the fitted transform (dict), clock offset and the measurements registered into the model
    frame."""
    sp = problem.space
    transforms, offsets, registered = [], [], []
    for i in range(len(problem.observed)):
        j = sp.offset(i)
        w = theta[j:j + 3]
        R = np.asarray(rotation_matrix(jnp.asarray(w)))
        t = theta[j + 3:j + 6] * 1e-3
        transforms.append({"R": R, "t": t, "rotation_deg": np.degrees(w), "translation_m": t, "method": methods[i]})
        offsets.append(problem.taus[i] + (theta[j + 6] * 1e-2 if sp.fit_time_offset else 0.0))
        registered.append(recs[i].markers.positions @ R.T + t)
    return transforms, offsets, registered


def _reduction_check(sim: Simulation, phys: dict, Ys) -> float:
    """Reduced model: the max marker change of the same simulation with twice the modes in the basis."""
    Y2 = sim.jitted(phys, sim.basis_at(phys, 2 * sim.n_modes))
    return max(float(np.max(np.abs(np.asarray(a[0]) - np.asarray(Y)))) for a, (Y, _) in zip(Y2, Ys))


def fit_parameters(model, recordings, *, fit=PARAMETERS, initial: dict | None = None, dt: float = 0.01,
                   integrator: str = "trapezoidal", simulator: str = "reduced", frame: str = "auto",
                   time_offset="auto", fit_time_offset: bool | None = None, max_offset: float = 0.5,
                   optimizer: str = "lbfgs", max_iter: int = 60, learning_rate: float = 0.05, gtol: float = 1e-6,
                   ftol: float = 1e-7, bounds: dict | None = None, checkpoint=None, progress: bool = True,
                   compute_std: bool = True, n_modes: int = 16, max_rounds: int | None = None,
                   round_rtol: float | None = None, nonlinear_dt: float | None = None,
                   surrogate: str = "auto", coarse_start: bool = True,
                   jacobian_update: str = "broyden") -> FitResult:
    """Fit ``fit`` (subset of alpha, beta, young_modulus) to ``recordings`` (list of :class:`Recording`).

    ``initial``: starting values (default: the robot's). ``frame``: "auto" or "fit" (the closed-form optimal rigid
    transform per recording, translation only when the markers are collinear), or "fixed" (identity: the mocap
    frame is the model frame).
    ``time_offset``: "auto" (grid search with the initial parameters), a number (s; pressure clock = marker clock
    + offset), per recording a list; ``fit_time_offset`` refines it in the fit (default: when "auto").
    ``checkpoint``: file for the optimizer state; rerunning the same fit resumes from it.

    ``simulator``: "reduced" (default: the linearized model projected on the ``n_modes`` lowest modes + static
    actuation shapes, exact ZOH discretization, so the fitted damping carries no time-step error; the basis is
    rebuilt at the estimate after each round until the parameters move by less than ``round_rtol``), "linear"
    (full-order linearized model, ``integrator`` with step ``dt``), "nonlinear" (full-order eq. 1, differentiated
    through its modified-Newton steps: small and moderate motions) or "corrected" (large motions: the reduced
    model plus the first-order defect of the full-order nonlinear model at a correction point, simulated on the
    host at ``nonlinear_dt``, default dt / 4; trust-region rounds until a proposed step moves the parameters by
    less than ``round_rtol``: the nonlinear model's own least-squares estimate and Fisher covariance; see
    :class:`~identification.problem.Simulation` and :mod:`identification.optimize`). Its derivatives are the
    nonlinear simulator's sensitivities; ``surrogate`` "auto" (the reduced model's curvature while a round cuts the
    nonlinear loss by more than 20 %, then the nonlinear model's Gauss-Newton model), "reduced" or "linear";
    ``coarse_start``: the first rounds' simulations at the fit's dt, then (once they stall) at ``nonlinear_dt``.
    ``jacobian_update``: "broyden" (default: the nonlinear derivative by sensitivities at the first correction
    point, then Broyden's secant update from each step's plain simulation, carried over to the fine step; recomputed
    whole by sensitivities before a step to a parameter bound is simulated, after a rejected step or one it
    mispredicted (rho < 0.25), and once near the end, at the first fine-step proposal worth <= 25 in chi^2) or
    "sensitivities" (a simulation with sensitivities at every accepted point). Same estimates on the arm's 5 s
    designed recording and on reproduce's 2 s demo; "broyden" 2x faster on the first, as fast on the second:
    docs/large_motion_identification.md.
    ``max_rounds`` / ``round_rtol`` default to 4 / 1e-3, for "corrected" to 15 / 1e-4.
    """
    t_start = time.perf_counter()
    lap = _Laps(t_start)
    if fit_time_offset is None:  # an estimated offset is refined in the fit (the grid search used wrong parameters)
        fit_time_offset = isinstance(time_offset, str) and time_offset == "auto"
    fit = parse_parameters(fit)
    recordings = list(recordings)
    if not recordings:
        raise SoftjaxError("no recordings to fit")
    robot = model.robot
    if robot is None:
        raise SoftjaxError("the model has no robot description (use FEModel.from_robot)")
    p0 = starting_values(robot, initial)
    p_user = dict(p0)
    lo_hi = parameter_bounds(p0, bounds)
    offs = time_offsets(time_offset, len(recordings))
    recs = check_recordings(model, recordings, offs, max_offset)
    corrected = simulator == "corrected"
    max_rounds = (15 if corrected else 4) if max_rounds is None else max_rounds
    round_rtol = (1e-4 if corrected else 1e-3) if round_rtol is None else round_rtol
    sim = Simulation(model, recs, offs, p0, simulator=simulator, dt=dt, integrator=integrator, n_modes=n_modes,
                     max_offset=max_offset, nonlinear_dt=nonlinear_dt, fit=fit, surrogate=surrogate,
                     coarse_start=coarse_start, jacobian_update=jacobian_update)
    lap("setup (reduced basis)" if sim.reduced else "setup")

    # ---- starting values: E from a coarse grid (when fitted), then frame and offset per recording
    presearch = []
    if "young_modulus" in fit:
        p0["young_modulus"], sim0, presearch = presearch_young_modulus(sim, recs, offs, p0, max_offset=max_offset,
                                                                       frame=frame)
        if not (bounds and "young_modulus" in bounds):
            lo_hi["young_modulus"] = (p0["young_modulus"] / 10.0, p0["young_modulus"] * 10.0)
    else:
        sim0 = sim.jitted(p0, sim.basis)
    lap("start values (E grid, frame, offset)")
    Y0 = [np.asarray(y) for y, _ in sim0]
    reg = initial_registration(recs, Y0, offs, sim.steps, frame=frame, dt=dt, max_offset=max_offset)
    offset_method = ("given" if all(o != "auto" for o in offs) else "grid search on the initial simulation") + (
        ", then fitted" if fit_time_offset else "")
    if reg.n_samples < len(fit) + 7:
        raise SoftjaxError("too few visible marker samples in the recordings for this fit")

    # ---- the loss in whitened coordinates, and the optimizer (with checkpoint / resume)
    rot_fit = frame != "fixed"
    space = ParameterSpace(fit, p0, lo_hi, reg, rot_fit=rot_fit, fit_time_offset=fit_time_offset)
    problem = Problem(sim, reg, space, rot_fit=rot_fit)
    objective = WhitenedLoss(problem, sim0)
    descent = Descent(objective, optimizer, learning_rate, objective.L0)
    settings = (tuple(fit), dt, integrator, simulator, frame, str(offs), fit_time_offset, optimizer, tuple(
        sorted(p0.items())), n_modes if sim.reduced else None) + (
        (sim.fine_dt, coarse_start, surrogate, jacobian_update) if corrected else ())
    run = optimize(objective, descent, sim, Stopping(max_iter, gtol, ftol, max_rounds, round_rtol),
                   Checkpoint(checkpoint, signature(recs, settings)), progress=progress, t_start=t_start)
    if run.at_bounds:
        warnings.warn(f"identification stopped at the bounds of {', '.join(run.at_bounds)} (x/÷ 10 of the start "
                      "unless given): the fit is not converged; check the recordings, units and starting values",
                      stacklevel=2)
    lap("optimization")

    # ---- results at the optimum (with the frames at their closed-form optimum)
    theta = jax.jit(problem.optimum)(objective.to_theta(run.theta), sim.basis)
    theta_np = np.asarray(theta)
    phys = space.floats_of(theta)
    Ys = sim.jitted(phys, sim.basis)
    r = np.asarray(problem.residuals(Ys, theta))
    nrm = np.linalg.norm(r.reshape(-1, 3), axis=1)
    maskall = np.concatenate([np.asarray(d.mask).reshape(-1) for d in problem.observed]) > 0
    std, corr = {k: float("nan") for k in fit}, np.full((len(fit), len(fit)), np.nan)
    std_details: dict = {}
    if compute_std:
        std, corr = standard_errors(problem, theta_np, phys, Ys, r, maskall, sim.basis, details=std_details)
    transforms, offsets_out, meas_reg = _registrations(problem, theta_np, reg.methods, recs)
    lap("standard errors")
    f1, zeta = _mode1(model, phys)
    lap("modes")
    sims = [np.asarray(marker_positions_at(Y, Yd, d.times + tau, dt, d.steps))
            for d, (Y, Yd), tau in zip(problem.observed, Ys, offsets_out)]
    reduction_check = _reduction_check(sim, phys, Ys) if sim.reduced else None
    lap("reduction check")
    return FitResult(values={k: phys[k] for k in PARAMETERS}, std=std, correlation=corr, names=list(fit),
                     rmse_m=float(np.sqrt(np.mean(nrm[maskall] ** 2))), max_error_m=float(nrm[maskall].max()),
                     iterations=run.it, converged=run.converged, transforms=transforms, time_offsets=offsets_out,
                     offset_method=offset_method, damping_ratio_mode1=zeta, frequency_mode1_hz=f1,
                     not_identifiable=correlated_pairs(fit, corr), history=run.history,
                     seconds=time.perf_counter() - t_start, initial={k: p_user[k] for k in PARAMETERS},
                     presearch=presearch, simulator=simulator, rounds=run.rounds, reduction_check_m=reduction_check,
                     timings=dict(lap.timings, **({"nonlinear simulations (within the phases)":
                                                   sim.nonlinear_seconds,
                                                   "nonlinear simulations (count)": sim.nonlinear_runs}
                                                  if corrected else {})),
                     at_bounds=run.at_bounds, std_details=std_details, simulated=sims, measured=meas_reg,
                     times=[np.asarray(d.times) for d in problem.observed])
