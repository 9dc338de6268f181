"""Numerical solution of the synthesis LMIs (the certificate's eqs. 19-20 and the observer's eq. 17): every
semidefinite program of :mod:`softjax.control` goes through :func:`solve_lmi`, which tries Clarabel and then SCS
at tight tolerances and raises :class:`~softjax.control.errors.InfeasibleLMI` naming the LMI when neither returns
an (inaccurate) optimum. cvxpy is imported on first use only (a slow import that plain simulation never needs)."""

from __future__ import annotations

from .errors import InfeasibleLMI

__all__ = ["solve_lmi"]


def solve_lmi(prob, what):
    """Solve the cvxpy problem ``prob`` (Clarabel, fallback SCS); returns the solver name. ``what`` names the LMI
    in the error."""
    import cvxpy as cp

    opts = {"CLARABEL": dict(tol_feas=1e-7, tol_gap_abs=1e-7, tol_gap_rel=1e-7), "SCS": dict(eps=1e-7, max_iters=20000)}
    last = None
    for solver in ("CLARABEL", "SCS"):
        try:
            prob.solve(solver=solver, **opts[solver])
        except (cp.error.SolverError, Exception) as exc:  # noqa: BLE001 — try the fallback solver
            last = exc
            continue
        if prob.status in ("optimal", "optimal_inaccurate"):
            return solver
        last = prob.status
    raise InfeasibleLMI(f"{what}: no solution (solver status {last}); relax the requested rate or weights")
