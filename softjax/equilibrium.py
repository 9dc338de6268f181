"""Static equilibrium q0 under gravity and cavity pressures z0 (paper eq. 2), differentiable.

Solves grad Pi(u) = F(q) - P - H(q)^T z0 = 0 by Newton's method with a backtracking line search
on the total potential, element-inversion guard (steps that make any J <= 0 are shortened) and
adaptive load stepping (the load factor is cut on failure and grown on success).

Convergence (documented tolerance): ||r||_2 <= rtol * ||f_ext||_2 with f_ext = f_g + H^T z the
external load at the current state (default rtol = 1e-10). Because element forces cancel in
floating point, the attainable floor is ~1e-11 for large deformations; an iterate within 1e3 rtol
whose Newton step no longer halves the residual is accepted as converged at that floor.
With no load the rest state is returned.

Tangent solves use CHOLMOD LL^T; when the tangent is indefinite (LL^T fails), an LU direction (up to
``LU_MAX_DOFS`` free DOFs), and where that is not a descent direction (or the model is larger) the Newton step is
taken with the projected (PSD) element Hessians.

One implementation serves both entry points: the whole iteration (load stepping, Newton, line search) is a jitted
JAX program (``lax.while_loop``) whose only host work is the sparse solve (NumPy/CHOLMOD in ``jax.pure_callback``);
:func:`solve_equilibrium` runs it and reports, :func:`equilibrium_function` makes it differentiable.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from .errors import ConvergenceError, ElementInversionError, SoftjaxError
from .fem import FEModel, Material
from .kinematics import cavity_volume_change
from .linalg import (FactorRegistry, NoGilSolver, NotPositiveDefinite, Solver, SparseSolver, as_solver,
                     sparse_solve_functions, superlu)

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


def _as_material(model: FEModel, material) -> Material:
    if material is None:
        if model.robot is None:
            raise SoftjaxError("material not given and the model has no robot description")
        return model.robot.material
    return Material(*(jnp.asarray(v, dtype=jnp.float64) for v in material))


# ---------------------------------------------------------------------------------------- the Newton program (JAX)
# failure reasons (the program's integer code -> the message)
_REASONS = {
    1: "non-finite residual at the start of the load step",
    2: "Newton diverging (residual above its start after 10 iterations)",
    3: "line search failed",
    4: "element inversion (J <= 0) on every step length",
    5: "no convergence in the Newton iterations allowed",
}
_METHODS = ("cholmod", "superlu", "projected")

#: above this many free DOFs an indefinite tangent goes straight to the projected (PSD) Hessian, factorized by the
#: Cholesky solver, instead of an LU: SuperLU's fill on 3D meshes of 1e5+ DOF makes one LU minutes long (the P2
#: curved arm, 175k DOF: one cavity equilibrium spent > 15 min in SuperLU, docs/mesh_convergence.md); the projected
#: direction always descends, it converges linearly instead of quadratically where the tangent is indefinite.
LU_MAX_DOFS = 100_000


def _solver_key(solver) -> object:
    """Solvers of softjax's own classes with the same method are interchangeable (one compiled program for them);
    any other solver object gets its own."""
    if type(solver) in (SparseSolver, NoGilSolver):
        return type(solver).__name__, solver.method
    return id(solver)


def _newton_program(model: FEModel, solver):
    """The jitted equilibrium solver of ``model`` (one per model and solver): adaptive load stepping around Newton
    with a backtracking line search, all in JAX (``lax.while_loop``); the only host work is the sparse direction
    solve (NumPy/CHOLMOD in ``jax.pure_callback``, never JAX)."""
    key = ("equilibrium", _solver_key(solver))
    progs = model.programs
    if key in progs:
        return progs[key]
    n, pattern = model.n, model.pattern

    def host_direction(data, r):
        """(du, method): the Newton direction -K^-1 r by LL^T, else LU if it descends; method 2 = use the
        projected (PSD) Hessian instead."""
        A = pattern.symmetric_csc(np.asarray(data))
        r = np.asarray(r)
        zero = np.zeros_like(r)
        try:
            f = solver.factorize(A, positive_definite=True)
            du, code = -f.solve(r), 1 if f.method == "superlu" else 0
        except NotPositiveDefinite:  # indefinite tangent: LU, kept only if it gives a descent direction
            if n > LU_MAX_DOFS:
                return zero, np.int32(2)
            du, code = -superlu(A).solve(r), 1
            if not np.dot(du, r) < 0:
                du, code = zero, 2
        if code != 2 and not (np.all(np.isfinite(du)) and np.dot(du, r) < 0):
            du, code = zero, 2
        return du, np.int32(code)

    def host_projected(data, r):
        A = pattern.symmetric_csc(np.asarray(data))
        A = A + 1e-12 * abs(A.diagonal()).max() * sp.identity(A.shape[0], format="csr")
        return -solver.factorize(A).solve(np.asarray(r))

    vec = jax.ShapeDtypeStruct((n,), jnp.float64)

    def direction(u, r, mat, z):
        du, code = jax.pure_callback(host_direction, (vec, jax.ShapeDtypeStruct((), jnp.int32)),
                                     model.tangent_values(u, mat, z), r, vmap_method="sequential")
        return jax.lax.cond(
            code == 2,
            lambda: (jax.pure_callback(host_projected, vec, model.projected_tangent_values(u, mat, z), r,
                                       vmap_method="sequential"), code),
            lambda: (du, code))

    def line_search(u, du, r, rn, e, mat, z, g):
        slope = jnp.dot(r, du)

        def cond(c):
            return ~c["accepted"] & (c["s"] >= 1.0 / 2**12)

        def body(c):
            s = c["s"]
            cand = u + s * du
            jok = jnp.min(model.element_jacobians(cand)) > 0.0

            def evaluate():
                e_new, r_new = model.energy_and_residual(cand, mat, z, g)
                rn_new = jnp.linalg.norm(r_new)
                ok = jnp.isfinite(e_new) & jnp.isfinite(rn_new) & (
                    (e_new <= e + 1e-4 * s * slope) | (rn_new < (1.0 - 1e-4 * s) * rn))
                return e_new, r_new, rn_new, ok

            e_new, r_new, rn_new, ok = jax.lax.cond(jok, evaluate, lambda: (e, r, rn, jnp.bool_(False)))
            return {"s": jnp.where(ok, s, 0.5 * s), "accepted": ok, "inverted": c["inverted"] | ~jok,
                    "u": jnp.where(ok, cand, c["u"]), "e": e_new, "r": r_new, "rn": rn_new}

        c0 = {"s": jnp.float64(1.0), "accepted": jnp.bool_(False), "inverted": jnp.bool_(False), "u": u, "e": e,
              "r": r, "rn": rn}
        return jax.lax.while_loop(cond, body, c0)

    def newton(u, mat, z, g, rtol, max_it):
        """Newton at fixed load -> dict(u, conv, it, res (relative), reason, counts)."""
        f_ref = jnp.maximum(jnp.linalg.norm(model.gravity_force(mat, g) + model.actuation_matrix(u).T @ z), 1e-300)
        e, r = model.energy_and_residual(u, mat, z, g)
        rn = jnp.linalg.norm(r)
        finite = jnp.isfinite(rn)
        c0 = {"u": u, "r": r, "rn": rn, "e": e, "it": jnp.int32(0), "done": ~finite, "conv": jnp.bool_(False),
              "reason": jnp.where(finite, 0, 1).astype(jnp.int32), "counts": jnp.zeros(3, jnp.int32),
              "rn_start": rn}

        def cond(c):
            return ~c["done"] & (c["it"] < max_it)

        def step(c):
            du, code = direction(c["u"], c["r"], mat, z)
            ls = line_search(c["u"], du, c["r"], c["rn"], c["e"], mat, z, g)
            counts = c["counts"].at[code].add(1)
            it = c["it"] + 1
            floor = 1e3 * rtol * f_ref
            # the round-off floor of the internal forces: within 1e3 rtol, a step that no longer halves the residual
            # (or finds no decrease at all) ends the iteration as converged
            at_floor = ~ls["accepted"] & (c["rn"] <= floor)
            failed = ~ls["accepted"] & ~at_floor
            stalled = (ls["accepted"] & (ls["rn"] > 0.5 * c["rn"]) & (ls["rn"] <= floor)) | at_floor
            return {"u": ls["u"], "r": jnp.where(failed, c["r"], ls["r"]), "rn": jnp.where(failed, c["rn"], ls["rn"]),
                    "e": jnp.where(failed, c["e"], ls["e"]), "it": it, "done": failed | stalled, "conv": stalled,
                    "reason": jnp.where(failed, jnp.where(ls["inverted"], 4, 3), 0).astype(jnp.int32),
                    "counts": counts, "rn_start": c["rn_start"]}

        def body(c):
            converged = c["rn"] <= rtol * f_ref
            diverging = (c["it"] + 1 > 10) & (c["rn"] > c["rn_start"])
            stop = dict(c, done=jnp.bool_(True), conv=converged,
                        reason=jnp.where(converged, 0, 2).astype(jnp.int32))
            return jax.lax.cond(converged | diverging, lambda: stop, lambda: step(c))

        c = jax.lax.while_loop(cond, body, c0)
        conv = jnp.where(c["done"], c["conv"], c["rn"] <= rtol * f_ref)
        reason = jnp.where(c["done"] | conv, c["reason"], 5).astype(jnp.int32)
        return {"u": c["u"], "conv": conv, "it": c["it"], "res": c["rn"] / f_ref, "reason": reason,
                "counts": c["counts"]}

    def program(u_start, has_start, mat, z, g, rtol, max_iter, min_inc):
        """Warm start at the full load (if ``has_start``), else adaptive load stepping from rest: the increment is
        halved on failure (never reaching the failed load factor again from the same start) and doubled on
        success."""
        first = jax.lax.cond(has_start, lambda: newton(u_start, mat, z, g, rtol, max_iter),
                             lambda: {"u": u_start, "conv": jnp.bool_(False), "it": jnp.int32(0),
                                      "res": jnp.float64(jnp.inf), "reason": jnp.int32(0),
                                      "counts": jnp.zeros(3, jnp.int32)})
        step_iter = jnp.minimum(max_iter, 20)  # a converging load step needs ~5-15 iterations
        inc0 = jnp.where(has_start, 0.5, 1.0)
        c0 = {"lam": jnp.float64(0.0), "inc": inc0, "failed_at": jnp.where(has_start, 1.0, 1.0 + inc0),
              "u": jnp.zeros_like(u_start), "steps": jnp.int32(0), "it": first["it"], "res": jnp.float64(jnp.inf),
              "reason": jnp.int32(0), "counts": first["counts"], "failed": jnp.bool_(False),
              "target": jnp.float64(1.0)}

        def cond(c):
            return (c["lam"] < 1.0) & ~c["failed"]

        def body(c):
            lam, inc, failed_at = c["lam"], c["inc"], c["failed_at"]
            target = jnp.minimum(1.0, lam + inc)
            bisect = target >= failed_at
            target = jnp.where(bisect, lam + 0.5 * (failed_at - lam), target)
            inc = jnp.where(bisect, target - lam, inc)
            its = jnp.where((target < 1.0) | has_start, step_iter, max_iter)
            r = newton(c["u"], mat, target * z, target * g, rtol, its)
            ok = r["conv"]
            inc_new = jnp.where(ok, jnp.minimum(2.0 * inc, 1.0), 0.5 * inc)
            return {"lam": jnp.where(ok, target, lam), "inc": inc_new,
                    # a failure is evidence against a target only from the start it was tried from: a success
                    # forgets it (else the steps bisect towards it without end, Zeno-like, measured)
                    "failed_at": jnp.where(ok, 2.0, jnp.minimum(failed_at, target)),
                    "u": jnp.where(ok, r["u"], c["u"]), "steps": c["steps"] + ok.astype(jnp.int32),
                    "it": c["it"] + r["it"], "res": r["res"], "reason": jnp.where(ok, 0, r["reason"]),
                    "counts": c["counts"] + r["counts"], "failed": ~ok & (inc_new < min_inc), "target": target}

        def continuation():
            return jax.lax.while_loop(cond, body, c0)

        def warm():
            return dict(c0, lam=jnp.float64(1.0), u=first["u"], steps=jnp.int32(1), res=first["res"])

        return jax.lax.cond(first["conv"], warm, continuation)

    prog = jax.jit(program)
    progs[key] = prog
    return prog


def _run_program(model, solver, material, z, g, u0, rtol, max_iter, min_load_increment):
    prog = _newton_program(model, solver)
    start = jnp.zeros(model.n) if u0 is None else jnp.asarray(u0, jnp.float64)
    out = prog(start, jnp.bool_(u0 is not None), material, jnp.asarray(z, jnp.float64), jnp.asarray(g, jnp.float64),
               jnp.float64(rtol), jnp.int32(max_iter), jnp.float64(min_load_increment))
    return jax.device_get(out)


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
    solver: str | Solver = "auto",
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
        gravity = model.robot.gravity if model.robot is not None else (0.0, 0.0, 0.0)
    g = np.asarray(gravity, dtype=np.float64)
    solver = as_solver(solver)
    if not np.any(z) and not np.any(g):
        return EquilibriumResult(np.zeros(model.n), True, 0, 0.0, 1.0, 0, {}, time.perf_counter() - t0)
    out = _run_program(model, solver, material, z, g, u0, rtol, max_iter, min_load_increment)
    stats = {name: int(k) for name, k in zip(_METHODS, out["counts"]) if k}
    u, lam = np.asarray(out["u"]), float(out["lam"])
    result = EquilibriumResult(u, not bool(out["failed"]), int(out["it"]), float(out["res"]), lam,
                               int(out["steps"]), stats, time.perf_counter() - t0)
    if not out["failed"]:
        return result
    why = _REASONS.get(int(out["reason"]), "no convergence")
    target, res = float(out["target"]), float(out["res"])
    err = ElementInversionError if int(out["reason"]) == 4 else ConvergenceError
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


def _volume_growth(model: FEModel, u):
    """(name, relative volume change) of the most inflated cavity at ``u``, or None without cavities."""
    if not model.m:
        return None
    g = cavity_volume_change(model, jnp.asarray(u))
    i = int(np.argmax(g))
    return model.cavity_names[i], float(g[i])


def equilibrium_function(model: FEModel, *, rtol: float = 1e-11, solver: str | Solver = "auto",
                         registry: FactorRegistry | None = None, max_iter: int = 25,
                         min_load_increment: float = 1.0 / 256):
    """Differentiable map ``u0(material, z, g) -> u`` (free displacements at equilibrium), for use under
    ``jax.jit`` / ``jax.grad``.

    Forward: the JAX Newton program of :func:`solve_equilibrium` (warm-started from the previous solution of this
    function; the host only solves the sparse systems). A failure raises :class:`ConvergenceError` from the
    computation. Backward: implicit function theorem, K(u0) lambda = u_bar (factorized through ``registry``: the
    factorization is shared with a rollout that factorizes the same K), then theta_bar = -(d r / d theta)^T lambda
    by ``jax.vjp`` of the residual. JVP (forward mode) is not defined.
    """
    solver = as_solver(solver)
    prog = _newton_program(model, solver)
    registry = FactorRegistry(model.pattern, solver) if registry is None else registry
    pat = model.pattern
    rows = jnp.asarray(np.repeat(np.arange(pat.n), np.diff(pat.indptr)))
    factorize, solve = sparse_solve_functions(registry, model.n, rows, jnp.asarray(pat.indices))
    n = model.n
    last: dict = {}
    vec = jax.ShapeDtypeStruct((n,), jnp.float64)

    def host_start():
        u = last.get("u")
        return (np.zeros(n) if u is None else u), np.bool_(u is not None)

    def host_accept(u, failed, reason, lam, res):
        if bool(failed):
            raise ConvergenceError(
                f"equilibrium did not converge: {_REASONS.get(int(reason), 'no convergence')} (reached load factor "
                f"{float(lam):.4g}, relative residual {float(res):.3g}, rtol {rtol:g})")
        last["u"] = np.array(u)
        return np.asarray(u)

    @jax.custom_vjp
    def u0(material, z, g):
        m = Material(*(jnp.asarray(v, jnp.float64) for v in material))
        start, has_start = jax.pure_callback(host_start, (vec, jax.ShapeDtypeStruct((), jnp.bool_)),
                                             vmap_method="sequential")
        out = prog(start, has_start, m, jnp.asarray(z, jnp.float64), jnp.asarray(g, jnp.float64), jnp.float64(rtol),
                   jnp.int32(max_iter), jnp.float64(min_load_increment))
        return jax.pure_callback(host_accept, vec, out["u"], out["failed"], out["reason"], out["lam"], out["res"],
                                 vmap_method="sequential")

    def fwd(material, z, g):
        u = u0(material, z, g)
        return u, (u, material, z, g)

    def bwd(res, ubar):
        u, material, z, g = res
        m = Material(*(jnp.asarray(v, jnp.float64) for v in material))
        K = jax.lax.stop_gradient(model.tangent_values(u, m, jnp.asarray(z, jnp.float64)))
        lam = solve(K, factorize(K), ubar)
        _, vjp = jax.vjp(lambda mm, zz, gg: model.residual(u, mm, zz, gg), material, z, g)
        return vjp(-lam)

    u0.defvjp(fwd, bwd)
    return u0
