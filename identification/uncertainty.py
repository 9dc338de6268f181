"""Uncertainty of the fitted parameters: Gauss-Newton / Fisher approximation at the optimum.

Cov = s^2 (J^T J)^-1 with s^2 = SSR / (N - P) and J the residual Jacobian over *all* fitted quantities (physical
columns by central differences of the simulation, geometric columns by central differences of the residuals), so
the transform's uncertainty is accounted for. Standard errors are delta-method (p * sd(log p)); pairs with
|rho| > 0.95 are flagged as not separately identifiable. :func:`marginals` and :func:`correlated_pairs` also serve
the predicted (Cramér-Rao) uncertainty of :mod:`identification.design`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float

__all__ = ["IDENTIFIABLE_CORRELATION", "residual_jacobian", "covariance", "marginals", "correlated_pairs",
           "standard_errors"]

IDENTIFIABLE_CORRELATION = 0.95  # |rho| above this: the pair is not separately identifiable


def residual_jacobian(problem, theta: Float[np.ndarray, "p"], Ys, V, *, h_phys: float = 1e-3,
                      h_geo: float = 1e-4) -> Float[np.ndarray, "N q"]:
    """d residuals / d theta at ``theta`` (a :class:`~identification.problem.Problem`'s full parameter vector)
    over the physical parameters and the fitted geometric entries: physical columns by central differences of the
    simulation (basis ``V``), geometric columns by central differences of the residuals of the simulation ``Ys``
    at ``theta`` (no re-simulation)."""
    sp = problem.space
    nphys = sp.nphys
    active = np.nonzero(np.concatenate([np.ones(nphys), sp.geo_mask[nphys:]]))[0]
    cols = []
    for i in range(nphys):
        e = np.zeros_like(theta)
        e[i] = h_phys
        rp = np.asarray(problem.residuals(problem.sim.jitted(sp.floats_of(theta + e), V), theta + e))
        rm = np.asarray(problem.residuals(problem.sim.jitted(sp.floats_of(theta - e), V), theta - e))
        cols.append((rp - rm) / (2 * h_phys))
    geo_idx = [a for a in active if a >= nphys]
    gcols = []
    res_j = jax.jit(problem.residuals)
    for a in geo_idx:
        e = np.zeros_like(theta)
        e[a] = h_geo
        gcols.append((np.asarray(res_j(Ys, jnp.asarray(theta + e)))
                      - np.asarray(res_j(Ys, jnp.asarray(theta - e)))) / (2 * h_geo))
    Jg = np.stack(gcols, 1) if gcols else np.zeros((len(cols[0]), 0))
    return np.hstack([np.stack(cols, 1), Jg])


def covariance(J: Float[np.ndarray, "N q"], r: Float[np.ndarray, "N"]) -> Float[np.ndarray, "q q"]:
    """s^2 (J^T J)^-1 with s^2 = |r|^2 / (N - P) (inf where J^T J is singular)."""
    N, P = J.shape
    s2 = float(np.sum(r ** 2) / max(N - P, 1))
    try:
        return s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return np.full((P, P), np.inf)


def marginals(cov: Float[np.ndarray, "q q"], n: int) -> tuple[Float[np.ndarray, "n"], Float[np.ndarray, "n n"]]:
    """(standard deviations, correlation matrix) of the first ``n`` quantities of ``cov``."""
    sd = np.sqrt(np.clip(np.diag(cov)[:n], 0.0, None))
    return sd, cov[:n, :n] / np.outer(sd, sd)


def correlated_pairs(names, corr: Float[np.ndarray, "n n"]) -> list[str]:
    """The pairs "a,b" (a before b in ``names``) with |correlation| > :data:`IDENTIFIABLE_CORRELATION`."""
    return [f"{a},{b}" for i, a in enumerate(names) for j, b in enumerate(names)
            if j > i and abs(corr[i, j]) > IDENTIFIABLE_CORRELATION]


def standard_errors(problem, theta: Float[np.ndarray, "p"], phys: dict, Ys, r: Float[np.ndarray, "N"],
                    mask: np.ndarray, V, *, details: dict | None = None) -> tuple[dict, Float[np.ndarray, "n n"]]:
    """({parameter: standard error}, correlation matrix of the fitted physical parameters) at the optimum
    ``theta`` with the residuals ``r`` of the simulation ``Ys``; ``mask`` (N / 3,) the visible samples.

    With the "corrected" simulator the surrogate's derivatives at the estimate are the nonlinear model's (its
    first-order correction), so the covariance is the nonlinear model's Fisher matrix; ``details`` (a dict) then
    receives the reduced model's own ("std_fisher_reduced": the correction's slope left out) for comparison."""
    fit = problem.space.fit
    rows = mask.repeat(3)
    J = residual_jacobian(problem, theta, Ys, V)[rows]
    cov = covariance(J, r[rows])
    if getattr(problem.sim, "corrected", False) and details is not None:
        V_red = V._replace(defects=[(c, cd, 0 * D, 0 * Dd) for c, cd, D, Dd in V.defects])
        sd_r, _ = marginals(covariance(residual_jacobian(problem, theta, Ys, V_red)[rows], r[rows]), len(fit))
        details["std_fisher_reduced"] = {k: phys[k] * sd_r[i] for i, k in enumerate(fit)}
    sd, corr = marginals(cov, len(fit))
    return {k: phys[k] * sd[i] for i, k in enumerate(fit)}, corr
