"""Experiment design for identification: which pressure schedule to record so that E, alpha and beta are
separately identifiable, from the predicted Cramér–Rao bound.

The model is the one the default fit uses (:class:`softjax.ReducedRollout`: the linearization about rest under
gravity, exactly discretized), so the prediction holds for small motions. For a candidate schedule z(t) the marker
trajectories y(t; theta) are simulated at the nominal parameters and the Jacobian with respect to log theta is taken by
central differences (as the fit's standard errors); the nuisance parameters of a real session — the rigid mocap
frame (3 rotations, 3 translations) and the pressure log's clock offset — are added as columns (their derivatives
are exact: e_k x y, e_k, and dy/dt). With independent marker noise sigma per coordinate at ``rate`` Hz, the Fisher
matrix is F = J^T J / sigma^2 and cov(log theta) >= F^-1 (Cramér–Rao): ``std`` is relative (sigma of log theta).

Why steps do not separate alpha and beta: a Rayleigh damping ratio zeta_i = alpha / (2 omega_i) + beta omega_i / 2
is seen only through the modes a recording excites; a step excites mostly the first bending pair, so only
zeta_1 = alpha / (2 omega_1) + beta omega_1 / 2 is pinned down and alpha, beta trade off along that line. A
schedule with content near a second, higher mode (omega_3 ~ 5 omega_1 on the arm) gives a second, independent
combination.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from scipy.linalg import eigh

from softjax.errors import SoftjaxError
from softjax.rollout import ReducedRollout
from softjax.schedule import PressureSchedule

from .problem import PARAMETERS, parse_parameters, rollout_params
from .registration import interpolate_markers
from .uncertainty import correlated_pairs, marginals

__all__ = ["predicted_uncertainty", "step_schedule", "multisine_schedule", "chirp_schedule", "design_experiment",
           "ExperimentDesign"]


def _rollout(model, dt, n_modes):
    return ReducedRollout(model, dt, n_modes=n_modes)


def predicted_uncertainty(model, schedule: PressureSchedule, duration: float, *, fit=PARAMETERS,
                          parameters: dict | None = None, noise_m: float = 2e-4, rate: float = 120.0,
                          dt: float = 0.01, n_modes: int = 16, nuisance: bool = True, rollout=None) -> dict:
    """Cramér–Rao prediction for a recording of ``schedule`` over ``duration`` s: ``std`` (relative, sigma of log
    theta per fitted parameter), ``correlation`` ("a,b" -> rho), ``not_identifiable`` (pairs with |rho| > 0.95).
    ``parameters``: the nominal values (default: the robot's). All markers visible; nuisance = frame + clock."""
    fit = parse_parameters(fit, action="predict for")
    if duration <= 0 or noise_m <= 0 or rate <= 0:
        raise SoftjaxError("duration, noise and rate must be > 0")
    robot = model.robot
    nominal = {"alpha": robot.rayleigh_alpha, "beta": robot.rayleigh_beta, "young_modulus": robot.young_modulus}
    nominal.update(parameters or {})
    for k in fit:
        if not nominal[k] > 0:
            raise SoftjaxError(f"{k} = {nominal[k]}: the prediction is for log {k}, which needs a positive value")
    ro = rollout if rollout is not None else _rollout(model, dt, n_modes)
    dt = ro.dt
    T = int(np.ceil(duration / dt)) + 1
    Z = jnp.asarray(schedule.sample(np.arange(T + 1) * dt))
    t_mk = np.arange(0.0, duration + 1e-12, 1.0 / rate)

    def markers(par):
        # (T+1, k, 3) on t = j dt -> marker times
        return interpolate_markers(np.asarray(ro(rollout_params(robot, par), Z)), dt, t_mk)

    Y0 = markers(nominal)
    cols, h = [], 1e-3
    for k in fit:
        up, dn = dict(nominal), dict(nominal)
        up[k] *= np.exp(h)
        dn[k] *= np.exp(-h)
        cols.append(((markers(up) - markers(dn)) / (2 * h)).reshape(-1))
    if nuisance:
        for e in np.eye(3):
            cols.append(np.cross(e, Y0).reshape(-1))  # small rotation about e: y -> y + theta e x y
        for e in np.eye(3):
            cols.append(np.broadcast_to(e, Y0.shape).reshape(-1))  # translation
        cols.append(np.gradient(Y0, t_mk, axis=0).reshape(-1))  # clock offset: y(t + tau)
    J = np.stack(cols, 1)
    F = J.T @ J / noise_m ** 2
    try:
        cov = np.linalg.inv(F)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(F)
    sd, corr = marginals(cov, len(fit))
    pairs = {f"{a},{b}": float(corr[i, j]) for i, a in enumerate(fit) for j, b in enumerate(fit) if j > i}
    return {"std": {k: float(sd[i]) for i, k in enumerate(fit)}, "correlation": pairs,
            "not_identifiable": correlated_pairs(fit, corr), "parameters": nominal,
            "noise_m": noise_m, "rate_hz": rate, "duration_s": duration,
            "tip_excursion_m": float(np.max(np.linalg.norm(Y0[:, -1] - Y0[0, -1], axis=1)))}


# ------------------------------------------------------------------------------------------- candidate schedules
def _cavities(model, cavities):
    names = list(model.cavity_names)
    if cavities is None:  # one cavity per segment, each in another column (the shipped examples' choice)
        k = 4 if len(names) % 4 == 0 and len(names) >= 4 else 1
        cavities = [names[s * k + s % k] for s in range(len(names) // k)] if k > 1 else names[:1]
    unknown = [c for c in cavities if c not in names]
    if unknown:
        raise SoftjaxError(f"unknown cavities {unknown}; the robot has {names}")
    return list(cavities)


def step_schedule(model, duration, *, amplitude, cavities=None, hold: float = 0.8) -> PressureSchedule:
    """Plain multi-step schedule: every ``hold`` s one of the cavities (in turn) steps to ``amplitude`` Pa, the
    others to 0 (the kind of recording the README's demo uses)."""
    cav = _cavities(model, cavities)
    t = np.arange(0.0, duration + 1e-12, hold)
    cols = {c: np.zeros(t.size) for c in cav}
    for i in range(t.size - 1):
        cols[cav[i % len(cav)]][i] = amplitude
    return PressureSchedule.from_dict(t, cols, model.cavity_names, source="step design")


def multisine_schedule(model, duration, *, amplitude, band_hz, cavities=None, rate: float = 50.0, n_lines: int = 12,
                       seed: int = 0) -> PressureSchedule:
    """Multisine per cavity: ``n_lines`` log-spaced frequencies in ``band_hz`` = (f_lo, f_hi) with random phases
    (``seed``), mapped to [0, amplitude] Pa, sampled (zero-order hold) at ``rate`` Hz. ``f_hi`` is where the valves' bandwidth ends."""
    cav = _cavities(model, cavities)
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration + 1e-12, 1.0 / rate)
    f = np.geomspace(band_hz[0], band_hz[1], n_lines)
    cols = {}
    for c in cav:
        s = np.sum(np.sin(2 * np.pi * f[:, None] * t[None, :] + rng.uniform(0, 2 * np.pi, (n_lines, 1))), axis=0)
        cols[c] = amplitude * (0.5 + 0.5 * s / np.max(np.abs(s)))
    return PressureSchedule.from_dict(t, cols, model.cavity_names, source="multisine design")


def resonant_schedule(model, duration, *, amplitude, frequencies_hz, cavities=None, rate: float = 50.0,
                      spread: float = 0.05, seed: int = 0) -> PressureSchedule:
    """Sines at and around (x (1 - spread), 1, 1 + spread) the given natural frequencies — each mode's damping ratio
    seen at resonance — on every cavity with random phases, mapped to [0, amplitude] Pa."""
    cav = _cavities(model, cavities)
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration + 1e-12, 1.0 / rate)
    f = np.concatenate([np.asarray(frequencies_hz, float) * x for x in (1 - spread, 1.0, 1 + spread)])
    cols = {}
    for c in cav:
        s = np.sum(np.sin(2 * np.pi * f[:, None] * t[None, :] + rng.uniform(0, 2 * np.pi, (f.size, 1))), axis=0)
        cols[c] = amplitude * (0.5 + 0.5 * s / np.max(np.abs(s)))
    return PressureSchedule.from_dict(t, cols, model.cavity_names, source="resonant design")


def chirp_schedule(model, duration, *, amplitude, band_hz, cavities=None, rate: float = 50.0) -> PressureSchedule:
    """Logarithmic chirp from f_lo to f_hi (Hz) on each cavity (staggered phases), mapped to [0, amplitude] Pa."""
    cav = _cavities(model, cavities)
    t = np.arange(0.0, duration + 1e-12, 1.0 / rate)
    f0, f1 = band_hz
    k = np.log(f1 / f0) / max(duration, 1e-9)
    phase = 2 * np.pi * f0 * (np.exp(k * t) - 1) / k
    cols = {c: amplitude * (0.5 - 0.5 * np.cos(phase + 2 * np.pi * j / len(cav))) for j, c in enumerate(cav)}
    return PressureSchedule.from_dict(t, cols, model.cavity_names, source="chirp design")


def _sum(a: PressureSchedule, b: PressureSchedule) -> PressureSchedule:
    """a + b on the union of their sample times (zero-order hold)."""
    t = np.union1d(a.times, b.times)
    return PressureSchedule(t, a.sample(t) + b.sample(t), a.actuator_names, "zoh", f"{a.source} + {b.source}")


@dataclasses.dataclass
class ExperimentDesign:
    schedule: PressureSchedule
    name: str
    predicted: dict  # predicted_uncertainty of the proposed schedule
    baseline: dict  # the same for the plain step schedule of the same length
    candidates: list  # (name, predicted) of every schedule compared

    def to_json(self) -> dict:
        return {"design": self.name, "predicted": self.predicted, "step_baseline": self.baseline,
                "candidates": [{"name": n, **p} for n, p in self.candidates]}


def design_experiment(model, duration: float, *, valve_bandwidth_hz: float = 15.0, amplitude_fraction: float = 0.1,
                      fit=PARAMETERS, noise_m: float = 2e-4, rate: float = 120.0, dt: float = 0.01,
                      cavities=None, seed: int = 0, n_modes: int = 16, progress: bool = False,
                      max_correlation: float = 0.9) -> ExperimentDesign:
    """Propose the pressure schedule (steps, multisines or chirps within ``amplitude_fraction`` x the smallest
    max_pressure and up to ``valve_bandwidth_hz``) that minimises the predicted relative Cramér–Rao sigma of the
    worst-determined fitted parameter, among candidates whose predicted |correlation| stays <= ``max_correlation``
    where possible (else <= 0.95, else any). The prediction is the linearized model's; 0.9 leaves a margin below
    the 0.95 line of "not identifiable" for the nonlinear model's correlation on large motions (measured on
    arm_coarse at 80 % of max_pressure: predicted -0.948, the nonlinear fit's own -0.950)."""
    if not 0 < max_correlation < 1:
        raise SoftjaxError(f"max_correlation must be in (0, 1), got {max_correlation}")
    if duration <= 0:
        raise SoftjaxError(f"duration must be > 0 s, got {duration}")
    if not 0 < amplitude_fraction <= 1:
        raise SoftjaxError(f"amplitude_fraction must be in (0, 1], got {amplitude_fraction}")
    if valve_bandwidth_hz <= 0:
        raise SoftjaxError(f"valve bandwidth must be > 0 Hz, got {valve_bandwidth_hz}")
    if valve_bandwidth_hz > 0.5 / dt:
        raise SoftjaxError(f"valve bandwidth {valve_bandwidth_hz:g} Hz is above the simulation's Nyquist frequency "
                           f"{0.5 / dt:g} Hz (dt = {dt:g} s)")
    amp = amplitude_fraction * float(np.min(model.robot.max_pressures))
    ro = _rollout(model, dt, n_modes)
    # natural frequencies from the rollout's reduced model: its basis holds the lowest modes, so Rayleigh-Ritz on it
    # returns them (no second equilibrium / eigensolve)
    _, Kr, Mr, _ = ro.reduced_matrices(ro.default_params())
    f_modes = np.sqrt(np.clip(eigh(np.asarray(Kr), np.asarray(Mr), eigvals_only=True), 0, None))[:6] / (2 * np.pi)
    f1 = float(f_modes[0])
    cands = [("steps", step_schedule(model, duration, amplitude=amp, cavities=cavities))]
    for hi in sorted({min(valve_bandwidth_hz, x * f1) for x in (1.5, 3.0, 6.0)}):
        band = (0.5 * f1, hi)
        cands.append((f"multisine {band[0]:.2g}-{band[1]:.3g} Hz",
                       multisine_schedule(model, duration, amplitude=amp, band_hz=band, cavities=cavities, seed=seed)))
        cands.append((f"chirp {band[0]:.2g}-{band[1]:.3g} Hz",
                      chirp_schedule(model, duration, amplitude=amp, band_hz=band, cavities=cavities)))
    distinct = [float(f_modes[0])] + [float(x) for x in f_modes[1:] if x > 1.5 * f_modes[0]]  # one per pair
    within = [x for x in distinct if x <= valve_bandwidth_hz]
    if len(within) >= 2:
        cands.append((f"resonant {', '.join(f'{x:.3g}' for x in within[:2])} Hz",
                      resonant_schedule(model, duration, amplitude=amp, frequencies_hz=within[:2], cavities=cavities,
                                        seed=seed)))
        cands.append((f"resonant {within[1]:.3g} Hz + steps", _sum(
            step_schedule(model, duration, amplitude=0.5 * amp, cavities=cavities),
            resonant_schedule(model, duration, amplitude=0.5 * amp, frequencies_hz=within[1:2], cavities=cavities,
                              seed=seed))))
    results = []
    for name, sched in cands:
        p = predicted_uncertainty(model, sched, duration, fit=fit, noise_m=noise_m, rate=rate, rollout=ro)
        results.append((name, sched, p))
        if progress:
            print(f"  {name:24s} sigma " + ", ".join(f"{k} {100 * v:.2g} %" for k, v in p["std"].items())
                  + ("   corr " + ", ".join(f"{k} {v:+.3f}" for k, v in p["correlation"].items())), flush=True)

    def score(item):
        _, _, p = item
        worst = max((abs(v) for v in p["correlation"].values()), default=0.0)
        return (len(p["not_identifiable"]) > 0, worst > max_correlation, max(p["std"].values()))

    best = min(results, key=score)
    return ExperimentDesign(best[1], best[0], best[2], results[0][2], [(n, p) for n, _, p in results])
