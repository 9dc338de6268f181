"""Static equilibrium q0 under gravity and cavity pressures z0 (paper eq. 2), differentiable.

Solves grad Pi(u) = F(q) - P - H(q)^T z0 = 0 by Newton's method with a backtracking line search
on the total potential, element-inversion guard (steps that make any J <= 0 are shortened) and
adaptive load stepping (the load factor is cut on failure and grown on success).

Convergence (documented tolerance): ||r||_2 <= rtol * ||f_ext||_2 with f_ext = f_g + H^T z the
external load at the current state (default rtol = 1e-10). Because element forces cancel in
floating point, the attainable floor is ~1e-11 for large deformations; an iterate within 1e3 rtol
whose Newton step no longer halves the residual is accepted as converged at that floor.
With no load the rest state is returned.

Tangent solves use CHOLMOD LL^T; when the tangent is indefinite (LL^T fails) or the LU direction
is not a descent direction, the Newton step is taken with the projected (PSD) element Hessians.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ConvergenceError, ElementInversionError, SoftjaxError
from .fem import FEModel, Material
from .linalg import NotPositiveDefinite, SparseSolver

__all__ = ["EquilibriumResult", "solve_equilibrium", "equilibrium_function"]


@dataclasses.dataclass
class EquilibriumResult:
    """Outcome of :func:`solve_equilibrium`. ``u``: free displacements (n,)."""

    u: np.ndarray
    converged: bool
    iterations: int
    residual: float  # final ||r||_2 / ||f_ext||_2
    load_factor: float
    load_steps: int
    solver_methods: dict
    seconds: float
    factorization: object = None
    history: list = dataclasses.field(default_factory=list)


def _as_material(model: FEModel, material) -> Material:
    if material is None:
        r = getattr(model, "robot", None)
        if r is None:
            raise SoftjaxError("material not given and the model has no robot description")
        return Material(r.young_modulus, r.poisson_ratio, r.density)
    return Material(*(jnp.asarray(v, dtype=jnp.float64) for v in material))


def _newton(model, solver, material, z, g, u, *, rtol, max_iter, stats, history, lam):
    """Newton iterations at fixed load. Returns (u, converged, iterations, rel_residual, factor, reason)."""
    zj = jnp.asarray(z)
    gj = jnp.asarray(g)
    u = jnp.asarray(u)
    f_ref = float(jnp.linalg.norm(model.gravity_force(material, gj) + model.actuation_matrix(u).T @ zj))
    f_ref = max(f_ref, 1e-300)
    r = model.residual(u, material, zj, gj)
    rn = float(jnp.linalg.norm(r))
    if not np.isfinite(rn):
        return u, False, 0, np.inf, None, "non-finite residual at the start of the load step"
    energy = float(model.energy(u, material, zj, gj))
    factor = None
    rn_start = rn
    for it in range(1, max_iter + 1):
        if rn <= rtol * f_ref:
            return u, True, it - 1, rn / f_ref, factor, ""
        if it > 10 and rn > rn_start:
            return u, False, it - 1, rn / f_ref, factor, "Newton diverging (residual above its start after 10 iterations)"
        A = model.pattern.symmetric_csc(model.tangent_values(u, material, zj))
        du = None
        try:
            factor = solver.factorize(A, positive_definite=True)
            du = -factor.solve(np.asarray(r))
            stats["cholmod" if factor.method == "cholmod" else factor.method] = stats.get(factor.method, 0) + 1
        except NotPositiveDefinite:
            # indefinite tangent: try LU, keep it only if it gives a descent direction
            from .linalg import _superlu

            lu = _superlu(A)
            cand = -lu.solve(np.asarray(r))
            if np.dot(cand, np.asarray(r)) < 0:
                du, factor = cand, lu
                stats["superlu"] = stats.get("superlu", 0) + 1
        if du is None or not np.all(np.isfinite(du)) or np.dot(du, np.asarray(r)) >= 0:
            Ap = model.pattern.symmetric_csc(model.projected_tangent_values(u, material, zj))
            Ap = Ap + 1e-12 * abs(Ap.diagonal()).max() * _eye(Ap.shape[0])
            factor = solver.factorize(Ap)
            du = -factor.solve(np.asarray(r))
            stats["projected"] = stats.get("projected", 0) + 1
        du = jnp.asarray(du)
        slope = float(jnp.dot(r, du))
        s, accepted = 1.0, False
        inverted_seen = False
        while s >= 1.0 / 2**12:
            cand = u + s * du
            if float(jnp.min(model.element_jacobians(cand))) <= 0.0:
                inverted_seen = True
                s *= 0.5
                continue
            e_new = float(model.energy(cand, material, zj, gj))
            r_new = model.residual(cand, material, zj, gj)
            rn_new = float(jnp.linalg.norm(r_new))
            if np.isfinite(e_new) and np.isfinite(rn_new) and (
                e_new <= energy + 1e-4 * s * slope or rn_new < (1.0 - 1e-4 * s) * rn
            ):
                accepted = True
                break
            s *= 0.5
        history.append({"load_factor": lam, "iteration": it, "residual": rn / f_ref, "step": s if accepted else 0.0})
        if not accepted:
            why = "element inversion (J <= 0) on every step length" if inverted_seen else "line search failed"
            return u, False, it, rn / f_ref, factor, why
        stalled = rn_new > 0.5 * rn and rn_new <= 1e3 * rtol * f_ref
        u, r, rn, energy = cand, r_new, rn_new, e_new
        if stalled:  # round-off floor of the internal forces reached
            return u, True, it, rn / f_ref, factor, ""
    conv = rn <= rtol * f_ref
    return u, conv, max_iter, rn / f_ref, factor, "" if conv else f"no convergence in {max_iter} Newton iterations"


def _eye(n):
    import scipy.sparse as sp

    return sp.identity(n, format="csr")


def solve_equilibrium(
    model: FEModel,
    material: Material | None = None,
    pressures=None,
    gravity=None,
    *,
    u0=None,
    rtol: float = 1e-10,
    max_iter: int = 25,
    min_load_increment: float = 1.0 / 256,
    solver: str | SparseSolver = "auto",
    raise_on_failure: bool = True,
) -> EquilibriumResult:
    """Equilibrium displacement u0 (free DOFs) under gravity ``g`` and cavity pressures ``z`` (eq. 2).

    ``pressures``: (m,) array in Pa (default zeros); ``gravity``: (3,) m/s^2 (default: the robot's).
    Starts from ``u0`` (or rest) and applies the full load; on failure it restarts from rest with
    adaptive load stepping. Raises :class:`ConvergenceError` (with the partial result attached) on failure.
    """
    t0 = time.perf_counter()
    material = _as_material(model, material)
    z = np.zeros(model.m) if pressures is None else np.asarray(pressures, dtype=np.float64)
    if z.shape != (model.m,):
        raise SoftjaxError(f"pressures must have shape ({model.m},) (one per actuator), got {z.shape}")
    if not np.all(np.isfinite(z)):
        raise SoftjaxError("pressures contain NaN/inf")
    if gravity is None:
        r = getattr(model, "robot", None)
        gravity = r.gravity if r is not None else (0.0, 0.0, 0.0)
    g = np.asarray(gravity, dtype=np.float64)
    solver = solver if isinstance(solver, SparseSolver) else SparseSolver(solver)
    stats, history = {}, []
    zero = np.zeros(model.n)
    if not np.any(z) and not np.any(g):
        return EquilibriumResult(zero, True, 0, 0.0, 1.0, 0, stats, time.perf_counter() - t0, None, history)

    total_it = 0
    inc = 1.0
    if u0 is not None:
        u, conv, it, res, fac, why = _newton(
            model, solver, material, z, g, u0, rtol=rtol, max_iter=max_iter, stats=stats, history=history, lam=1.0
        )
        total_it += it
        if conv:
            return EquilibriumResult(np.asarray(u), True, total_it, res, 1.0, 1, stats, time.perf_counter() - t0, fac, history)
        inc = 0.5  # the full load was just tried: continue from rest with half of it

    lam, steps = 0.0, 0
    u = jnp.zeros(model.n)
    fac, res, why = None, np.inf, ""
    step_iter = min(max_iter, 20)  # a converging load step needs ~5-15 iterations; fail fast past a limit point
    failed_at = 1.0 + inc if u0 is None else 1.0  # smallest load factor that failed (bisection towards it)
    while lam < 1.0:
        target = min(1.0, lam + inc)
        if target >= failed_at:
            target = lam + 0.5 * (failed_at - lam)
            inc = target - lam
        u_new, conv, it, res, fac_new, why = _newton(
            model, solver, material, target * z, target * g, u,
            rtol=rtol, max_iter=step_iter if target < 1.0 or u0 is not None else max_iter, stats=stats,
            history=history, lam=target,
        )
        total_it += it
        if conv:
            lam, u, fac, steps = target, u_new, fac_new, steps + 1
            inc = min(2.0 * inc, 1.0)
        else:
            failed_at = min(failed_at, target)
            inc *= 0.5
            if inc < min_load_increment:
                result = EquilibriumResult(
                    np.asarray(u), False, total_it, res, lam, steps, stats, time.perf_counter() - t0, fac, history
                )
                err = ElementInversionError if "inversion" in why else ConvergenceError
                msg = f"equilibrium did not converge: {why} at load factor {target:.4g} (reached {lam:.4g} of the load"
                if np.any(z):
                    msg += f", i.e. pressures up to {lam * float(np.max(z)) / 1e3:.4g} kPa of the {float(np.max(z)) / 1e3:.4g} kPa asked"
                    vol = _volume_growth(model, u)
                    if vol is not None:
                        msg += f"; cavity {vol[0]} volume {vol[1]:+.0%} there"
                msg += f"; relative residual {res:.3g}, rtol {rtol:g}). "
                if np.any(z) and lam > 0.0:
                    msg += ("Beyond this load the cavities likely balloon past their limit point (no equilibrium "
                            "exists under pressure control): reduce the pressures or check the material.")
                else:
                    msg += "Reduce the load or check the material parameters."
                if raise_on_failure:
                    raise err(msg, result)
                return result
    return EquilibriumResult(np.asarray(u), True, total_it, res, 1.0, steps, stats, time.perf_counter() - t0, fac, history)


def _volume_growth(model: FEModel, u):
    """(name, relative volume change) of the most inflated cavity at ``u``, or None without cavities."""
    from .kinematics import cavity_volume_change

    if not model.m:
        return None
    g = cavity_volume_change(model, jnp.asarray(u))
    i = int(np.argmax(g))
    return model.cavity_names[i], float(g[i])


def equilibrium_function(model: FEModel, *, rtol: float = 1e-11, solver: str = "auto", **kw):
    """Differentiable map ``u0(material, z, g) -> u`` (free displacements at equilibrium).

    Forward: Newton on the host (``jax.pure_callback``). Backward: implicit function theorem,
    K(u0) lambda = u_bar (the converged factorization is reused), then
    theta_bar = -(d r / d theta)^T lambda by ``jax.vjp`` of the residual. Works under
    ``jax.grad`` / ``jax.jit``; JVP (forward mode) is not defined.
    """
    sparse_solver = SparseSolver(solver)
    cache: dict = {}
    n = model.n

    def _key(u):
        return hash(np.asarray(u).tobytes())

    def host_solve(E, nu, rho, z, g):
        mat = Material(float(E), float(nu), float(rho))
        res = solve_equilibrium(
            model, mat, np.asarray(z), np.asarray(g), u0=cache.get("last"), rtol=rtol, solver=sparse_solver, **kw
        )
        cache["last"] = res.u
        if res.factorization is not None:
            cache[_key(res.u)] = res.factorization
            # keep the cache bounded
            keys = [k for k in cache if k != "last"]
            for k in keys[:-4]:
                cache.pop(k, None)
        return np.asarray(res.u, dtype=np.float64)

    def host_adjoint(u, E, nu, rho, z, ubar):
        fac = cache.get(_key(u))
        if fac is None or fac.method != "cholmod":
            mat = Material(float(E), float(nu), float(rho))
            A = model.pattern.symmetric_csc(model.tangent_values(jnp.asarray(u), mat, jnp.asarray(z)))
            fac = sparse_solver.factorize(A)
        return np.asarray(fac.solve(np.asarray(ubar)), dtype=np.float64)

    shape = jax.ShapeDtypeStruct((n,), jnp.float64)

    @jax.custom_vjp
    def u0(material, z, g):
        m = Material(*(jnp.asarray(v, jnp.float64) for v in material))
        return jax.pure_callback(host_solve, shape, m.young_modulus, m.poisson_ratio, m.density,
                                 jnp.asarray(z, jnp.float64), jnp.asarray(g, jnp.float64))

    def fwd(material, z, g):
        u = u0(material, z, g)
        return u, (u, material, z, g)

    def bwd(res, ubar):
        u, material, z, g = res
        m = Material(*(jnp.asarray(v, jnp.float64) for v in material))
        lam = jax.pure_callback(host_adjoint, shape, u, m.young_modulus, m.poisson_ratio, m.density,
                                jnp.asarray(z, jnp.float64), ubar)
        _, vjp = jax.vjp(lambda mm, zz, gg: model.residual(u, mm, zz, gg), material, z, g)
        return vjp(-lam)

    u0.defvjp(fwd, bwd)
    return u0
