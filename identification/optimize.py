"""The optimizer of the fit: optax L-BFGS directions (``scale_by_lbfgs``) with a weak-Wolfe line search in Python on
one compiled value_and_grad (default), or optax Adam; stopping on the gradient or a stalled loss; rounds of the
reduced model (the basis rebuilt at the estimate until the parameters settle); for "corrected" the rounds are a
trust-region method on the nonlinear model (each round minimises the first-order surrogate inside a box about its
correction point; the nonlinear loss decides whether the step is taken); checkpoint and resume.

Checkpoint file: a pickle of {"signature", "theta", "state", "history", "it", "round", "basis_at", "trust"}, written
atomically after every iteration and round; a rerun of the same fit (same recordings and settings:
:func:`signature`) resumes from it, any other ignores it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import pickle
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from softjax.errors import SoftjaxError

__all__ = ["NoDecrease", "signature", "Checkpoint", "Descent", "Stopping", "OptimizerRun", "optimize"]


log = logging.getLogger(__name__)


class NoDecrease(SoftjaxError):
    """The line search found no decrease of the loss: the optimizer stops (fit reported not converged)."""


def signature(recs, settings) -> str:
    """Hash of the recordings' markers and pressure logs and of ``settings``: the fit a checkpoint belongs to."""
    h = hashlib.sha256(repr(settings).encode())
    for r in recs:
        h.update(np.ascontiguousarray(r.markers.positions).tobytes())
        h.update(np.ascontiguousarray(r.pressures.values).tobytes())
    return h.hexdigest()[:16]


@dataclasses.dataclass
class OptimizerRun:
    """Where the optimizer is: ``theta`` (whitened coordinates), the optax ``state``, the ``history`` (one dict per
    iteration), iterations ``it`` so far, the basis ``round`` and the parameters its basis was built at
    (``basis_at``; None: the starting values), and how it ended."""

    theta: object
    state: object
    history: list = dataclasses.field(default_factory=list)
    it: int = 0
    round: int = 1
    basis_at: dict | None = None
    small: int = 0  # consecutive iterations with a relative loss change below ftol
    stopped: str = ""  # why the optimizer stopped early (a line search without decrease), if it did
    rounds: list = dataclasses.field(default_factory=list)  # per round: iterations so far, parameters at its end
    converged: bool = False
    at_bounds: list = dataclasses.field(default_factory=list)
    # "corrected": the trust region: radius (log p), the correction point's phi and nonlinear loss (mm^2), and per
    # round the step (proposed parameters, nonlinear and predicted loss, ratio, accepted)
    trust: dict | None = None


class Checkpoint:
    """The optimizer state in file ``path`` (None: no checkpoint) for the fit with ``signature``."""

    def __init__(self, path, signature: str):
        self.path = Path(path) if path else None
        self.signature = signature

    def load(self) -> dict | None:
        """The saved state of this fit, or None (no file, unreadable, or another fit's)."""
        if self.path is None or not self.path.exists():
            return None
        try:
            saved = pickle.loads(self.path.read_bytes())
        except Exception:
            saved = None
        if saved and saved.get("signature") == self.signature:
            return saved
        return None

    def save(self, run: OptimizerRun) -> None:
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        tmp.write_bytes(pickle.dumps({"signature": self.signature, "theta": np.asarray(run.theta),
                                      "state": run.state, "history": run.history, "it": run.it,
                                      "round": run.round, "basis_at": run.basis_at,
                                      "trust": run.trust}))
        tmp.replace(self.path)


class Descent:
    """One optimizer iteration on ``loss(theta, V)`` (V: the reduced basis): ``optimizer`` "lbfgs" (optax's L-BFGS
    direction, weak-Wolfe line search on the compiled loss) or "adam" (``learning_rate``). ``scale`` converts the
    loss to mm^2 in messages."""

    def __init__(self, loss, optimizer: str, learning_rate: float, scale: float):
        self.value_and_grad = jax.jit(jax.value_and_grad(loss))  # the one compiled evaluation
        if optimizer == "lbfgs":
            self.opt = optax.scale_by_lbfgs()
        elif optimizer == "adam":
            self.opt = optax.adam(learning_rate)
        else:
            raise SoftjaxError(f"unknown optimizer {optimizer!r} (lbfgs, adam)")
        self.kind = optimizer
        self.update = jax.jit(self.opt.update)
        self.scale = scale

    def evaluate(self, theta, V):
        v, g = self.value_and_grad(theta, V)
        return float(v), g

    def fresh_state(self, theta):
        with jax.numpy_dtype_promotion("standard"):
            st = self.opt.init(theta)
            # optax's init and update disagree on some counters' dtypes under x64: cast to what update returns so
            # that the jitted update is compiled once, not twice
            out = jax.eval_shape(self.opt.update, theta, st, theta)[1]
        return jax.tree_util.tree_map(lambda x, o: jnp.asarray(x, o.dtype), st, out)

    def step(self, theta, state, V, value, grad):
        """One iteration from (theta, value, grad): returns (theta, state, value, grad) at the new point."""
        upd, state = self.update(grad, state, theta)
        if self.kind == "adam":
            th = theta - upd
            v, g = self.evaluate(th, V)
            return th, state, v, g
        d = -upd  # descent direction
        slope = float(jnp.vdot(grad, d))
        if not slope < 0:  # memory gave an ascent direction: restart from steepest descent
            d, slope = -grad, -float(jnp.vdot(grad, grad))
        th, v, g = self._line_search(theta, d, slope, V, value)
        return th, state, v, g

    def _line_search(self, theta, d, slope, V, value):
        """Weak Wolfe (Armijo c1 = 1e-4, curvature c2 = 0.9) by bisection / doubling along ``d``; else the best
        decrease seen (:class:`NoDecrease` when there was none)."""
        t, lo_t, hi_t = 1.0, 0.0, np.inf
        best = None
        for _ in range(30):
            th = theta + t * d
            v, g = self.evaluate(th, V)
            if np.isfinite(v) and (best is None or v < best[1]):
                best = (th, v, g)
            if not np.isfinite(v) or v > value + 1e-4 * t * slope:
                hi_t = t
            elif float(jnp.vdot(g, d)) < 0.9 * slope:
                lo_t = t
            else:
                return th, v, g
            t = 0.5 * (lo_t + hi_t) if np.isfinite(hi_t) else 2.0 * t
        if best is None or best[1] > value:
            raise NoDecrease(f"the line search found no decrease of the loss from {value * self.scale:.6g} mm^2")
        return best


@dataclasses.dataclass
class Stopping:
    """When the optimizer stops: ``max_iter`` iterations in all; a round ends when the gradient's max norm is
    <= ``gtol`` (1 + loss) or the relative loss change stays below ``ftol`` twice; at most ``max_rounds`` rounds,
    done when the parameters moved by less than ``round_rtol`` over one ("corrected": a proposed step that moves
    them by less, or whose predicted chi^2 decrease is <= ``chi2_tol``, i.e. a step of < sqrt(chi2_tol) standard
    deviations in the Mahalanobis norm of the Fisher covariance: the correction point is the estimate, the
    proposal is not simulated)."""

    max_iter: int
    gtol: float
    ftol: float
    max_rounds: int
    round_rtol: float
    trust_radius: float = 1.0  # "corrected": the first trust region, +- in log p
    chi2_tol: float = 0.01  # "corrected": a step worth < 0.1 sigma ends the fit
    # "corrected" with secant updates: at the fine step the first proposal worth <= refresh_chi2 (a step within
    # ~5 sigma) or the first rejected step recomputes the derivative at the correction point by sensitivities (the
    # secant updates know it only along the steps taken: the end game and the reported sigma need it whole)
    refresh_chi2: float = 25.0


def _resume(run: OptimizerRun, saved: dict, sim) -> None:
    run.theta, run.state = jnp.asarray(saved["theta"]), saved["state"]
    run.history, run.it = saved["history"], saved["it"]
    run.round, run.basis_at = saved.get("round", 1), saved.get("basis_at")
    run.trust = saved.get("trust")
    if getattr(sim, "corrected", False) and run.trust is not None:  # the step size and surrogate form it was at
        sim.nonlinear_dt = run.trust.get("nonlinear_dt") or sim.nonlinear_dt
        sim.surrogate = run.trust.get("surrogate") or sim.surrogate
    if sim.reduced and run.basis_at is not None:
        sim.rebuild_basis(run.basis_at)
        if run.trust is not None:
            _set_trust_region(sim, run)


def _iterate_round(run: OptimizerRun, objective, descent: Descent, sim, stop: Stopping, checkpoint: Checkpoint,
                   bar, t_start: float) -> bool:
    """Iterations of one round on the current basis; whether the round converged."""
    value, grad = descent.evaluate(run.theta, sim.basis)  # the loss changes with the basis: re-evaluate
    L0 = objective.L0
    while run.it < stop.max_iter:
        run.it += 1
        try:
            with jax.numpy_dtype_promotion("standard"):  # optax's L-BFGS mixes int32/int64 counters under x64
                new, run.state, new_value, grad = descent.step(run.theta, run.state, sim.basis, value, grad)
        except NoDecrease as e:  # stalled: the round ends here (a reduced fit: reported as not converged)
            run.stopped = str(e)
            run.history.append({"iteration": run.it, "round": run.round, "stopped": run.stopped})
            return False
        if not np.isfinite(new_value):
            raise SoftjaxError(f"loss became non-finite at iteration {run.it} (parameters "
                               f"{objective.parameters(new)})")
        if not np.all(np.isfinite(np.asarray(grad))):
            raise SoftjaxError(f"non-finite gradient at iteration {run.it}: {np.asarray(grad)}")
        gn = float(jnp.max(jnp.abs(grad)))
        rel = abs(value - new_value) / max(abs(new_value), 1e-300)
        run.small = run.small + 1 if rel < stop.ftol else 0
        run.theta, value = new, new_value
        run.history.append({"iteration": run.it, "round": run.round, "loss_mm2": value * L0, "grad_inf": gn,
                            "elapsed_s": time.perf_counter() - t_start,
                            **{k: v for k, v in objective.parameters(run.theta).items()
                               if k in objective.problem.space.fit}})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{value * L0:.4g} mm2", round=run.round, refresh=False)
        checkpoint.save(run)
        if gn <= stop.gtol * (1.0 + value) or run.small >= 2:
            return True
    return False


def _end_of_round(run: OptimizerRun, objective, sim, stop: Stopping, round_done: bool) -> bool:
    """Bookkeeping at the end of a round; whether the fit is over (then ``run.converged`` is set)."""
    fit = objective.problem.space.fit
    cur = objective.parameters(run.theta)
    run.at_bounds = objective.at_bounds(run.theta)
    if run.at_bounds:  # the loss is flat outside the bounds: a "converged" fit there is no minimum
        round_done = False
    run.rounds.append({"round": run.round, "iterations": run.it, **{k: cur[k] for k in fit}})
    if not sim.reduced:
        run.converged = round_done and not run.stopped
        return True
    ref = run.basis_at
    moved = ref is None or max(abs(cur[k] / ref[k] - 1) for k in fit) > stop.round_rtol
    if round_done and not moved:
        run.converged = True
        return True
    if run.it >= stop.max_iter or run.round >= stop.max_rounds or run.at_bounds or run.stopped:
        run.converged = False
        return True
    run.basis_at, run.round, run.small = cur, run.round + 1, 0
    return False


def _set_trust_region(sim, run: OptimizerRun) -> None:
    """The box of the next round: +- the trust radius (log p) about the correction point ``run.basis_at``."""
    a = np.log(np.asarray([run.basis_at[k] for k in sim.fit]))
    r = run.trust["radius"]
    sim.basis = sim.basis._replace(lo=jnp.asarray(a - r), hi=jnp.asarray(a + r))


def start_trust_region(run: OptimizerRun, objective, sim, stop: Stopping) -> None:
    """"corrected": the first correction point at the start (phi = 0, nonlinear simulations there) and the first
    trust region about it (the plain reduced fit's optimum is biased on large motions, often further from the
    truth than the start: measured on the cube and the arm)."""
    cur = objective.parameters(run.theta)
    sim.correct_at(cur)
    th = objective.to_theta(run.theta)
    actual = float(objective.problem.loss_of_jit(sim.jitted(cur, sim.basis), th))
    run.trust = {"radius": stop.trust_radius, "phi": np.asarray(run.theta), "loss": actual, "steps": [],
                 "nonlinear_dt": getattr(sim, "nonlinear_dt", None), "surrogate": getattr(sim, "surrogate", None)}
    run.basis_at = cur
    run.rounds.append({"round": 0, "iterations": run.it, **{k: cur[k] for k in objective.problem.space.fit},
                       "nonlinear_loss_mm2": actual, "accepted": True})
    log.info("correction at the start: nonlinear loss %.6g mm^2", actual)
    _set_trust_region(sim, run)


def _end_of_corrected_round(run: OptimizerRun, objective, sim, stop: Stopping, round_done: bool) -> bool:
    """"corrected": the trust-region step at the end of a round; whether the fit is over.

    The first correction point is the start (:func:`start_trust_region`). Each round minimises the surrogate
    (equal to the nonlinear model in value and slope at the correction point) within the box; one nonlinear
    simulation at the proposed point, with its sensitivities, gives the actual loss: accepted when it decreases (the
    correction rebuilt there from that simulation; with ``surrogate_policy`` "auto" in the Gauss-Newton form once
    a step cut the loss by < 20 %; the radius doubled when the prediction held, rho > 0.75, at the box, halved when
    rho < 0.25), otherwise rejected (the radius cut to a quarter of the step, the round repeated from the
    correction point). Converged: a proposed step whose predicted chi^2 decrease is <= ``chi2_tol`` or that moves
    every parameter by less than ``round_rtol``: the correction point is the estimate (the nonlinear model's
    stationary point, J_nl^T r = 0, to < 0.1 sigma), not simulated again.

    With the simulation's coarse start (``sim.coarse``: the nonlinear steps at the fit's dt), the first such stop,
    or an accepted step cutting the loss by < 20 %, switches to the fine step instead (:func:`_refine`): one
    simulation at the correction point there, and the rounds go on."""
    problem = objective.problem
    fit = problem.space.fit
    if run.stopped:  # a line search without decrease ends the round (near the surrogate's optimum), not the fit
        run.stopped, round_done = "", True
    run.theta = objective.inside_bounds(run.theta)  # where its theta is (the clipped loss is flat outside the box)
    th = objective.to_theta(run.theta)
    cur = objective.parameters(run.theta)
    loss = problem.loss_of_jit
    predicted = float(loss(sim.jitted(cur, sim.basis), th))
    run.at_bounds = objective.at_bounds(run.theta)
    entry = {"round": run.round, "iterations": run.it, **{k: cur[k] for k in fit}}
    tr = run.trust
    ref = run.basis_at
    # "broyden": the derivative follows by secant updates, the simulations are plain
    secant = bool(getattr(sim, "updates_by_secant", False))
    jac = getattr(sim, "derivatives", "") == "sensitivities" and not secant
    step = max(abs(np.log(cur[k] / ref[k])) for k in fit)
    moved = max(abs(cur[k] / ref[k] - 1) for k in fit)
    pred_dec = tr["loss"] - predicted
    # the predicted decrease in chi^2 units (sum r^2 / s^2 with the noise variance s^2 ~ the loss per sample): for
    # a Gauss-Newton step, the squared Mahalanobis length of the step in the Fisher covariance
    n_total = getattr(problem, "n_total", None)
    chi2 = float(pred_dec * n_total / tr["loss"]) if (n_total and tr["loss"] > 0) else float("inf")
    coarse = bool(getattr(sim, "coarse", False))
    # secant updates: the derivative at the correction point recomputed whole (by sensitivities, at most once per
    # correction point) before a proposal is simulated that leans on its unknown directions: one on a parameter
    # bound, or (once, in the fine step's end game) the first within ~5 sigma; and after a step it mispredicted
    # (rejected: at the correction point; accepted with rho < 0.25: at the new one)
    stale = secant and not sim.jacobian_is_fresh(ref)
    why = ""
    if stale and run.at_bounds:
        why = f"proposed step to the bound of {', '.join(run.at_bounds)}"
    elif stale and not coarse and not sim.secant_refreshed and chi2 <= stop.refresh_chi2:
        why = f"proposed step worth chi^2 {chi2:.3g}"
    if why:  # the derivative at the correction point by sensitivities, the round repeated there
        _refresh_jacobian(run, sim, ref, why)
        run.theta = jnp.asarray(tr["phi"])
        run.rounds.append(dict(entry, proposed_only=True, predicted_chi2_decrease=chi2, refreshed_jacobian=True,
                               accepted=False))
        return _next_round(run, sim, stop)
    if moved <= stop.round_rtol or chi2 <= stop.chi2_tol:
        # the surrogate (exact in value and slope at the correction point) proposes a step worth < sqrt(chi2_tol)
        # sigma, or none: the correction point is the estimate at this step size, no simulation needed
        run.theta = jnp.asarray(tr["phi"])
        run.at_bounds = objective.at_bounds(run.theta)
        run.rounds.append(dict(entry, proposed_only=True, predicted_chi2_decrease=chi2))
        tr["steps"].append({"round": run.round, **{k: cur[k] for k in fit}, "predicted_loss_mm2": predicted,
                            "predicted_chi2_decrease": chi2, "simulated": False})
        if coarse:  # the end game at the fine step from this point
            _refine(run, objective, sim, ref, "the coarse step's estimate (proposed step: chi^2 decrease "
                                               f"{chi2:.3g})")
            return _next_round(run, sim, stop)
        log.info("round %d: proposed step worth chi^2 %.3g (moved %.2g): converged at the correction point",
                 run.round, chi2, moved)
        if getattr(sim, "surrogate", "reduced") == "linear":  # the reported model in the reduced form
            sim.surrogate = "reduced"
            sim.correct_at(ref, sim.nonlinear(ref, jacobian=jac),  # cached: no simulation
                           jacobian=sim.J_nl if secant else True)
        run.converged = round_done and not run.at_bounds
        return True
    base = sim.nonlinear(cur, jacobian=jac)  # for the next correction
    actual = float(loss(base, th))
    act_dec = tr["loss"] - actual
    rho = act_dec / pred_dec if pred_dec > 0 else (1.0 if act_dec >= 0 else -np.inf)
    accepted = actual <= tr["loss"]
    tr["steps"].append({"round": run.round, **{k: cur[k] for k in fit}, "nonlinear_loss_mm2": actual,
                        "predicted_loss_mm2": predicted, "rho": float(rho), "accepted": bool(accepted),
                        "predicted_chi2_decrease": chi2, "simulated": True, "nonlinear_dt": sim.nonlinear_dt})
    run.rounds.append(dict(entry, nonlinear_loss_mm2=actual, accepted=bool(accepted)))
    log.info("round %d: %s, nonlinear loss %.6g mm^2 (predicted %.6g, at the point %.6g; chi^2 decrease %.3g), "
             "rho %.3g, %s; radius %.3g", run.round, ", ".join(f"{k} {cur[k]:.6g}" for k in fit), actual, predicted,
             tr["loss"], chi2, rho, "accepted" if accepted else "rejected", tr["radius"])
    if accepted and coarse and act_dec < 0.2 * tr["loss"]:
        # the coarse step's rounds have stalled: the end game at the fine step from the accepted point
        run.basis_at = cur
        if secant:
            sim.advance_jacobian(cur, base)
        _refine(run, objective, sim, cur, f"the loss fell by {100 * act_dec / tr['loss']:.3g} %")
        return _next_round(run, sim, stop)
    if accepted:
        if (getattr(sim, "surrogate_policy", "reduced") == "auto" and sim.surrogate == "reduced"
                and act_dec < 0.2 * tr["loss"]):
            # the end game: the nonlinear model's own Gauss-Newton model from here on (with the reduced model's
            # curvature the rounds crept up on alpha on the arm, 0.039 -> 0.047 -> 0.057 -> 0.064 -> 0.065: measured)
            sim.surrogate = tr["surrogate"] = "linear"
            log.info("round %d: the loss fell by %.3g %%: the linear (Gauss-Newton) surrogate from here on",
                     run.round, 100 * act_dec / tr["loss"])
        if secant and rho < 0.25:  # the secant derivative mispredicted the step: the whole one at the new point
            _refresh_jacobian(run, sim, cur, f"rho {rho:.3g}", base)
            run.rounds[-1]["refreshed_jacobian"] = True
        else:
            sim.correct_at(cur, base, jacobian=sim.secant_jacobian(cur, base) if secant else True)
        if rho > 0.75 and step > 0.9 * tr["radius"]:
            tr["radius"] *= 2.0
        elif rho < 0.25:
            tr["radius"] *= 0.5
        run.basis_at = cur
        tr.update(loss=actual, phi=np.asarray(run.theta))
    else:
        if stale:  # the secant derivative misled the step: the whole derivative at the correction point
            _refresh_jacobian(run, sim, ref, "step rejected")
        # (a derivative computed whole at the correction point is kept: within the cut trust region its steps are
        # right to first order; a secant update along the rejected step would trade that for a long chord)
        tr["radius"] = 0.25 * min(tr["radius"], step)
        run.theta = jnp.asarray(tr["phi"])
        if tr["radius"] < stop.round_rtol:
            run.stopped = (f"trust region collapsed (radius {tr['radius']:.2g} in log p): the surrogate "
                           "predicts no decrease the nonlinear model confirms")
    return _next_round(run, sim, stop)


def _refresh_jacobian(run: OptimizerRun, sim, phys: dict, why: str, base=None) -> None:
    """Secant updates: the correction at ``phys`` (its plain simulation ``base``, if there is one) rebuilt with the
    derivative recomputed whole by the nonlinear simulator's sensitivities (before a step to a bound, after a
    rejected or mispredicted step, once in the fine step's end game); the secant updates go on from it. At the fine
    step this is the end game's refresh (``sim.secant_refreshed``)."""
    if not sim.coarse:
        sim.secant_refreshed = True
    sim.correct_at(phys, base, jacobian=True)
    log.info("round %d: %s: the derivative at the correction point by sensitivities", run.round, why)


def _next_round(run: OptimizerRun, sim, stop: Stopping) -> bool:
    """"corrected": the next round's box, or the end of the fit (out of rounds / iterations, or stopped)."""
    if run.it >= stop.max_iter or run.round >= stop.max_rounds or run.stopped:
        run.converged = False
        return True
    _set_trust_region(sim, run)
    run.round, run.small = run.round + 1, 0
    return False


def _refine(run: OptimizerRun, objective, sim, phys: dict, why: str) -> None:
    """"corrected": the switch from the coarse start step to the fine step at ``phys`` (the current correction
    point, ``run.basis_at``): one simulation there at the fine step (with sensitivities) becomes the correction,
    the trust region's loss is its loss; with the "auto" surrogate the Gauss-Newton form from here on (the coarse
    rounds' estimate is near the fine one: what is left is the time-step error, mostly in alpha)."""
    secant = bool(getattr(sim, "updates_by_secant", False))
    sim.refine()
    if getattr(sim, "surrogate_policy", "reduced") == "auto":
        sim.surrogate = "linear"
    if secant:  # the derivative carried over to the fine step (its secant updates go on there): a plain run
        sim.correct_at(phys, sim.nonlinear(phys), jacobian=sim.J_nl)
    else:
        sim.correct_at(phys)
    tr = run.trust
    th = objective.to_theta(run.theta)
    tr["loss"] = float(objective.problem.loss_of_jit(sim.jitted(phys, sim.basis), th))
    tr["phi"] = np.asarray(run.theta)
    tr["nonlinear_dt"], tr["surrogate"] = sim.nonlinear_dt, sim.surrogate
    run.basis_at = phys
    run.rounds.append({"round": run.round, "iterations": run.it, **{k: phys[k] for k in objective.problem.space.fit},
                       "nonlinear_loss_mm2": tr["loss"], "accepted": True, "refined_to_dt": sim.nonlinear_dt})
    log.info("round %d: %s: from here on the nonlinear step %.4g s%s; nonlinear loss there %.6g mm^2", run.round,
             why, sim.nonlinear_dt, " and the linear (Gauss-Newton) surrogate" if sim.surrogate == "linear" else "",
             tr["loss"])


def optimize(objective, descent: Descent, sim, stop: Stopping, checkpoint: Checkpoint, *, progress: bool,
             t_start: float) -> OptimizerRun:
    """Minimise ``objective`` (a :class:`~identification.problem.WhitenedLoss`) from phi = 0, or from the
    checkpoint of the same fit, over rounds of the reduced basis of ``sim`` (one round for a full-order model)."""
    theta = jnp.zeros(len(objective.problem.space.opt_idx))  # phi: whitened coordinates
    run = OptimizerRun(theta, descent.fresh_state(theta))
    saved = checkpoint.load()
    if saved is not None:
        _resume(run, saved, sim)
    bar = tqdm(total=stop.max_iter, initial=run.it, desc="identify", unit="it", leave=False) if progress else None
    corrected = getattr(sim, "corrected", False)
    if corrected and run.trust is None:
        start_trust_region(run, objective, sim, stop)
        checkpoint.save(run)
    while True:
        round_done = _iterate_round(run, objective, descent, sim, stop, checkpoint, bar, t_start)
        end = _end_of_corrected_round if corrected else _end_of_round
        if end(run, objective, sim, stop, round_done):
            break
        if not corrected:  # next round: the reduced basis at the estimate
            sim.rebuild_basis(run.basis_at)
        run.state = descent.fresh_state(run.theta)  # a fresh L-BFGS memory
        checkpoint.save(run)
    if bar is not None:
        bar.close()
    return run
