"""Differentiable, batchable rollouts of the linearized full-order model (eq. 9) in JAX.

``LinearRollout(model, dt)(params, Z)`` returns marker positions (T+1, markers, 3) for pressures Z (T+1, m)
sampled at the step times. Everything from the parameters (E, nu, rho, alpha, beta) to the markers is one
JAX function: q0(E) through the implicit-function-theorem VJP of the equilibrium, K(q0), M, H(q0) by autodiff,
and the time stepping as a ``lax.scan``. Sparse matrix-vector products run in JAX on the fixed CSR pattern;
the sparse solves with the iteration matrix S = M + g1 h D + b1 h^2 K go to CHOLMOD through
``jax.pure_callback`` with a custom VJP:

    x = S^-1 b:   b_bar = S^-1 x_bar  (same factorization, S symmetric),   S_bar_ij = -b_bar_i x_j on the pattern

so the adjoint reuses the forward factorization and never forms a Jacobian. Under ``jax.vmap`` the callback
receives the whole batch and does one multi-right-hand-side solve.

Backward pass of the marker rollout (``adjoint=``): "stored" (default) — a hand-written reverse sweep
(:func:`_linear_adjoint_core`) that keeps only the accelerations (memory T n: 144 MB for 500 steps on arm_paper)
and rebuilds the other states exactly without solves: one solve, two SpMVs and one rank-1 pattern update per
step; "checkpointed" — JAX autodiff of the scan in ``jax.checkpoint``-ed chunks of ``checkpoint`` steps (memory
O((T/c + c) n), one extra forward solve per step).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .integrators import integrator as _integrator
from .equilibrium import equilibrium_function
from ._typing import MarkerTrajectory, PressureSamples
from .errors import SoftjaxError
from .fem import FEModel, Material
from .linalg import FactorRegistry, as_solver, sparse_solve_functions
from .linearize import marker_matrix
from .modes import lowest_modes

__all__ = ["RolloutParams", "LinearRollout", "NonlinearRollout", "ReducedRollout", "FactorRegistry"]


class RolloutParams(NamedTuple):
    """Differentiable parameters of a rollout (SI): E (Pa), nu, rho (kg/m^3), alpha (1/s), beta (s)."""

    young_modulus: float
    poisson_ratio: float
    density: float
    alpha: float
    beta: float

    @property
    def material(self) -> Material:
        """(E, nu, rho) as a :class:`~softjax.fem.Material`."""
        return Material(self.young_modulus, self.poisson_ratio, self.density)


def _symmetric_spmv(rows, cols, n: int):
    """y = A x on the fixed CSR pattern for *symmetric* A, with a VJP that uses the symmetry: x_bar = A y_bar (the
    same sorted segment sum as the forward, instead of the transpose's unsorted scatter-add); A_bar = y_bar x^T
    on the pattern. Reverse mode only (the nonlinear rollout's JVPs use the plain product)."""

    def mv(data, x):
        return jax.ops.segment_sum(data * x[cols], rows, num_segments=n, indices_are_sorted=True)

    @jax.custom_vjp
    def spmv(data, x):
        return mv(data, x)

    def fwd(data, x):
        return mv(data, x), (data, x)

    def bwd(res, ybar):
        data, x = res
        return ybar[rows] * x[cols], mv(data, ybar)

    spmv.defvjp(fwd, bwd)
    return spmv


def _linear_adjoint_core(solve, spmv, rows, cols, scheme, h):
    """Markers of the linear Newmark-family rollout with a hand-written adjoint (reverse sweep).

    ``core(K, Mhat, rho, H, alpha, beta, S, tok, U1, d0, v0, a0, Phi) -> Y (T, p)`` with M = rho Mhat (the mass is
    linear in the density: its cotangent is a scalar, no pattern-sized accumulator), Y_k+1 = Phi d_k+1 and the step
    vs = v + g0 h a, ds = d + h v + b0 h^2 a, S a1 = H^T u - alpha M vs - K (ds + beta vs), S = M + g1 h D + b1 h^2 K.
    The forward pass stores only the accelerations (T x n); the backward sweep rebuilds d_k, v_k from them exactly
    (the update is an explicit sum: no solve) and per step does one solve with the same factorization (S is
    symmetric), two SpMVs and one rank-1 update on the pattern (K_bar; S's and D's dependence on K, M, alpha,
    beta folded in), so a gradient costs about two forward runs instead of three with chunk recomputation.
    """
    b0, g0 = scheme.b0, scheme.g0
    cd, ck = scheme.iteration_weights(h)

    def forward(K, Mh, rho, H, alpha, beta, S, tok, U1, d0, v0, a0, Phi):
        def step(c, uk):
            d, v, a = c
            ds, vs = scheme.predict(h, d, v, a)
            a1 = solve(S, tok, H.T @ uk - (alpha * rho) * spmv(Mh, vs) - spmv(K, ds + beta * vs))
            d1, v1 = scheme.correct(h, ds, vs, a1)
            return (d1, v1, a1), (Phi @ d1, a1)

        (dT, vT, _), (Y, A) = jax.lax.scan(step, (d0, v0, a0), U1)
        return Y, (dT, vT, A)

    @jax.custom_vjp
    def core(K, Mh, rho, H, alpha, beta, S, tok, U1, d0, v0, a0, Phi):
        return forward(K, Mh, rho, H, alpha, beta, S, tok, U1, d0, v0, a0, Phi)[0]

    def fwd(K, Mh, rho, H, alpha, beta, S, tok, U1, d0, v0, a0, Phi):
        Y, (dT, vT, A) = forward(K, Mh, rho, H, alpha, beta, S, tok, U1, d0, v0, a0, Phi)
        return Y, (K, Mh, rho, H, alpha, beta, S, tok, U1, a0, Phi, dT, vT, A)

    def bwd(res, Ybar):
        K, Mh, rho, H, alpha, beta, S, tok, U1, a0, Phi, dT, vT, A = res
        A_prev = jnp.concatenate([a0[None], A[:-1]], axis=0)

        def back(c, xs):
            d1, v1, db, vb, ab, Kb, rhob, Hb, alb, beb = c
            a, a1, u1, yb = xs
            d, v = scheme.retreat(h, d1, v1, a, a1)  # state k from state k+1 (exact inverse of the update)
            ds, vs = scheme.predict(h, d, v, a)
            db = db + Phi.T @ yb
            bb = solve(S, tok, ab + cd * vb + ck * db)  # rhs adjoint (S symmetric)
            Mhbb, Kbb = spmv(Mh, bb), spmv(K, bb)
            Mbb = rho * Mhbb
            w = vs + cd * a1
            Kb = Kb - bb[rows] * (ds + beta * vs + (cd * beta + ck) * a1)[cols]
            rhob = rhob - jnp.dot(Mhbb, alpha * vs + (1.0 + cd * alpha) * a1)
            Hb = Hb + jnp.outer(u1, bb)
            alb = alb - jnp.dot(Mbb, w)
            beb = beb - jnp.dot(Kbb, w)
            vsb = vb - alpha * Mbb - beta * Kbb
            dsb = db - Kbb
            return (d, v, dsb, vsb + h * dsb, (g0 * h) * vsb + (b0 * h * h) * dsb, Kb, rhob, Hb, alb, beb), H @ bb

        z = jnp.zeros_like(dT)
        init = (dT, vT, z, z, z, jnp.zeros_like(K), jnp.zeros_like(rho), jnp.zeros_like(H),
                jnp.zeros_like(alpha), jnp.zeros_like(beta))
        c, Ub = jax.lax.scan(back, init, (A_prev, A, U1, Ybar), reverse=True)
        _, _, db, vb, ab, Kb, rhob, Hb, alb, beb = c
        return (Kb, jnp.zeros_like(Mh), rhob, Hb, alb, beb, jnp.zeros_like(S), None, Ub, db, vb, ab,
                jnp.zeros_like(Phi))

    core.defvjp(fwd, bwd)
    return core


def _checkpointed_scan(step, carry, xs, chunk_len, first):
    """``lax.scan(step, carry, xs)`` in ``jax.checkpoint``-ed chunks of ``chunk_len`` steps (the backward pass
    keeps only chunk boundaries and recomputes inside a chunk); outputs stacked after ``first``."""
    T = xs.shape[0]
    c = max(1, min(chunk_len, T))
    nchunks, rem = divmod(T, c)

    @jax.checkpoint
    def chunk(carry, xc):
        return jax.lax.scan(step, carry, xc)

    outs = [first[None]]
    if nchunks:
        carry, ys = jax.lax.scan(chunk, carry, xs[: nchunks * c].reshape(nchunks, c, *xs.shape[1:]))
        outs.append(ys.reshape(nchunks * c, *ys.shape[2:]))
    if rem:
        carry, ys = jax.lax.scan(step, carry, xs[nchunks * c :])
        outs.append(ys)
    return jnp.concatenate(outs, axis=0)


class LinearRollout:
    """Linear model (eq. 9) around q0(E) under gravity and z0, as a differentiable JAX function.

    Call ``rollout(params, Z, d0=None)``: ``Z`` (T+1, m) pressures in Pa at t_k = k dt; initial state the linear
    static response to Z[0] (``initial="equilibrium"``) or ``"reference"`` (q0). Returns markers (T+1, k, 3) in m.
    """

    def __init__(self, model: FEModel, dt: float, integrator: str = "trapezoidal", *, gravity=None, z0=None,
                 checkpoint: int = 50, solver: str = "auto", equilibrium_rtol: float = 1e-11,
                 adjoint: str = "stored"):
        self.model, self.dt, self.integrator = model, float(dt), integrator
        self.scheme = _integrator(integrator)
        self.coeffs = self.scheme.coeffs
        robot = model.robot
        g = gravity if gravity is not None else (robot.gravity if robot is not None else (0.0, 0.0, 0.0))
        self.g = jnp.asarray(g, dtype=jnp.float64)
        self.z0 = jnp.zeros(model.m) if z0 is None else jnp.asarray(z0, dtype=jnp.float64)
        self.checkpoint = int(checkpoint)
        self.registry = FactorRegistry(model.pattern, solver)
        pat = model.pattern
        self._rows = jnp.asarray(np.repeat(np.arange(pat.n), np.diff(pat.indptr)))
        self._cols = jnp.asarray(pat.indices)
        self.factorize, self.solve = sparse_solve_functions(self.registry, model.n, self._rows, self._cols)
        self.spmv_sym = _symmetric_spmv(self._rows, self._cols, model.n)
        if adjoint not in ("stored", "checkpointed"):
            raise SoftjaxError(f"unknown adjoint {adjoint!r} (stored, checkpointed)")
        self.adjoint = adjoint
        self._core = _linear_adjoint_core(self.solve, self.spmv_sym, self._rows, self._cols, self.scheme, self.dt)
        self.marker_matrix = marker_matrix(model).toarray()  # (3 markers, n): marker displacements
        self.equilibrium = equilibrium_function(model, rtol=equilibrium_rtol, solver=self.registry.solver,
                                                registry=self.registry)
        self._run_jit = jax.jit(self.run, static_argnums=(2, 3))

    def default_params(self) -> RolloutParams:
        r = self.model.robot
        if r is None:
            raise SoftjaxError("model has no robot description: pass RolloutParams explicitly")
        return RolloutParams(r.young_modulus, r.poisson_ratio, r.density, r.rayleigh_alpha, r.rayleigh_beta)

    def spmv(self, data, x):
        return jax.ops.segment_sum(data * x[self._cols], self._rows, num_segments=self.model.n,
                                   indices_are_sorted=True)

    def linearization(self, params: RolloutParams):
        """(u_eq, K_data, M_data, H) at q0(E) — all differentiable."""
        p = RolloutParams(*(jnp.asarray(v, jnp.float64) for v in params))
        mat = p.material
        u_eq = self.equilibrium(mat, self.z0, self.g)
        K = self.model.tangent_values(u_eq, mat, self.z0)
        M = self.model.mass_values(p.density)
        H = self.model.actuation_matrix(u_eq)
        return u_eq, K, M, H

    def __call__(self, params: RolloutParams, Z: PressureSamples, *, initial: str = "equilibrium") -> MarkerTrajectory:
        """Marker positions (T+1, k, 3) in m for pressures Z (T+1, m) in Pa."""
        p = RolloutParams(*(jnp.asarray(v, jnp.float64) for v in params))
        return self._run_jit(p, jnp.asarray(Z), initial, None)

    def states(self, params: RolloutParams, Z, *, stride: int = 1, initial: str = "equilibrium"):
        """Snapshots of the state every ``stride`` steps (eq. 13): dict with "acceleration", "velocity",
        "displacement" (d = q - q0), each (T // stride, n), at t = stride*dt, 2*stride*dt, ..."""
        p = RolloutParams(*(jnp.asarray(v, jnp.float64) for v in params))
        return self._run_jit(p, jnp.asarray(Z), initial, int(stride))

    def run(self, params, Z, initial: str = "equilibrium", stride: int | None = None, lin=None):
        """The rollout as a traceable function (``__call__`` and :meth:`states` are its jitted forms); ``lin`` =
        (u_eq, K, M, H) when the linearization is already known (snapshot jobs fix it once per job), else it is
        computed from ``params`` (differentiably)."""
        p = RolloutParams(*(jnp.asarray(v, jnp.float64) for v in params))
        Z = jnp.asarray(Z, dtype=jnp.float64)
        if Z.ndim != 2 or Z.shape[1] != self.model.m:
            raise SoftjaxError(f"Z must have shape (steps + 1, {self.model.m}), got {Z.shape}")
        scheme, h = self.scheme, self.dt
        cd, ck = scheme.iteration_weights(h)
        u_eq, K, M, H = self.linearization(p) if lin is None else lin
        D = p.alpha * M + p.beta * K
        S = M + cd * D + ck * K
        tokS = self.factorize(S)
        U = Z - self.z0[None, :]
        n = self.model.n
        if initial == "equilibrium":
            d0 = self.solve(K, self.factorize(K), H.T @ U[0])
        elif initial == "reference":
            d0 = jnp.zeros(n)
        else:
            raise SoftjaxError(f"unknown initial state {initial!r} (equilibrium, reference)")
        v0 = jnp.zeros(n)
        if scheme.needs_initial_acceleration:
            a0 = self.solve(M, self.factorize(M), H.T @ U[0] - self.spmv(K, d0))
        else:
            a0 = jnp.zeros(n)
        model = self.model

        def markers(d):
            return model.marker_positions(u_eq + d)

        def step(carry, uk):
            d, v, a = carry
            ds, vs = scheme.predict(h, d, v, a)
            rhs = H.T @ uk - self.spmv_sym(D, vs) - self.spmv_sym(K, ds)
            a1 = self.solve(S, tokS, rhs)
            d1, v1 = scheme.correct(h, ds, vs, a1)
            return (d1, v1, a1), markers(d1)

        T = U.shape[0] - 1
        if stride is not None:
            if stride < 1 or T % stride:
                raise SoftjaxError(f"stride {stride} must divide the number of steps {T}")

            def block(carry, us):
                carry, _ = jax.lax.scan(step, carry, us)
                d, v, a = carry
                return carry, {"acceleration": a, "velocity": v, "displacement": d}

            _, snaps = jax.lax.scan(block, (d0, v0, a0), U[1:].reshape(T // stride, stride, -1))
            return snaps
        if self.adjoint == "stored":
            Mh = jax.lax.stop_gradient(self.model.mass_values(jnp.asarray(1.0)))  # M = rho Mh
            Y = self._core(K, Mh, p.density, H, p.alpha, p.beta, S, tokS, U[1:], d0, v0, a0, jnp.asarray(self.marker_matrix))
            y0 = markers(jnp.zeros(n))
            return jnp.concatenate([markers(d0)[None], y0[None] + Y.reshape(T, *y0.shape)], axis=0)
        return _checkpointed_scan(step, (d0, v0, a0), U[1:], self.checkpoint, markers(d0))


class NonlinearRollout:
    """Nonlinear full-order dynamics (eq. 1) as a differentiable JAX function of (E, nu, rho, alpha, beta, z(t)).

    Starts at the static equilibrium under Z[0] (at rest, v = 0). Each step solves the implicit integrator
    equation R(a1) = M a1 + D v1 + grad Pi(u1; z1) = 0 on the host by modified Newton (iteration matrix
    S = M + g1 h D + b1 h^2 K0 factorized once, K0 = K(q0(E)) as in the damping). The step's VJP uses the
    implicit function theorem: lambda = J^-1 a_bar with the exact step Jacobian J = M + g1 h D + b1 h^2 K(u1),
    solved by S-preconditioned Richardson iterations (the same factorization, Hessian-vector products by
    ``jax.jvp``), then ``jax.vjp`` of R for the parameter and input cotangents. States are checkpointed in chunks.
    """

    def __init__(self, model: FEModel, dt: float, integrator: str = "trapezoidal", *, gravity=None,
                 rtol: float = 1e-9, adjoint_rtol: float = 1e-10, max_iter: int = 40, checkpoint: int = 25,
                 solver: str = "auto"):
        self.lin = LinearRollout(model, dt, integrator, gravity=gravity, checkpoint=checkpoint, solver=solver)
        self.model, self.dt, self.coeffs = model, float(dt), self.lin.coeffs
        self.rtol, self.adjoint_rtol, self.max_iter = rtol, adjoint_rtol, max_iter
        self.checkpoint = checkpoint

    def default_params(self) -> RolloutParams:
        return self.lin.default_params()

    def __call__(self, params: RolloutParams, Z: PressureSamples) -> MarkerTrajectory:
        """Marker positions (T+1, k, 3) in m for pressures Z (T+1, m) in Pa."""
        lin, model = self.lin, self.model
        p = RolloutParams(*(jnp.asarray(v, jnp.float64) for v in params))
        Z = jnp.asarray(Z, dtype=jnp.float64)
        scheme, h = lin.scheme, self.dt
        c_d, c_k = scheme.iteration_weights(h)
        mat = p.material
        u_ref, K0, M, _ = lin.linearization(p)
        D = p.alpha * M + p.beta * K0
        S = M + c_d * D + c_k * K0
        tok = lin.factorize(S)
        g = lin.g
        n = model.n
        spmv = lin.spmv
        rtol, max_iter = self.rtol, self.max_iter

        def R_fn(a1, u0, v0, a0, Mv, Dv, mat_, z1):
            u1, v1 = scheme.advance(h, u0, v0, a0, a1)
            return spmv(Mv, a1) + spmv(Dv, v1) + model.residual(u1, mat_, z1, g)

        def newton_step(u0, v0, a0, Mv, Dv, mat_, z1, S_, tok_):
            """a1 with R(a1) = 0 by modified Newton (the iteration matrix S factorized once), in JAX; the host
            only solves with S."""
            us, vs = scheme.predict(h, u0, v0, a0)
            fgv = model.gravity_force(mat_, g)
            fg = jnp.linalg.norm(fgv)
            fg = jnp.where(fg > 0, fg, 1.0)

            def residual(a1):
                u1, v1 = scheme.correct(h, us, vs, a1)
                r = model.residual(u1, mat_, z1, g)
                Ma = spmv(Mv, a1)
                Rv = Ma + spmv(Dv, v1) + r
                tol = rtol * jnp.maximum(fg, jnp.maximum(jnp.linalg.norm(Ma), jnp.linalg.norm(r + fgv)))
                return Rv, jnp.linalg.norm(Rv), tol

            def cond(c):
                return ~c["done"] & (c["it"] < max_iter)

            def body(c):
                a1 = c["a1"] - lin.solve(S_, tok_, c["R"])
                R, rn, tol = residual(a1)
                # converged, or at the round-off floor
                done = (rn <= tol) | ((rn <= 1e3 * tol) & (rn > 0.5 * c["rn"]))
                return {"a1": a1, "R": R, "rn": rn, "it": c["it"] + 1, "done": done}

            a1 = scheme.first_guess(a0)
            R, rn, tol = residual(a1)
            c = jax.lax.while_loop(cond, body, {"a1": a1, "R": R, "rn": rn, "it": jnp.int32(0), "done": rn <= tol})
            return jax.pure_callback(check_step, jax.ShapeDtypeStruct((n,), jnp.float64), c["a1"], c["done"],
                                     vmap_method="sequential")

        def check_step(a1, done):
            if not bool(done):
                raise SoftjaxError(f"nonlinear rollout step did not converge in {max_iter} modified-Newton iterations "
                                   "(its iteration matrix is the tangent at rest: large motions need the host "
                                   "NonlinearSimulator; to identify from them use simulator='corrected')")
            return np.asarray(a1)

        @jax.custom_vjp
        def step_a(u0, v0, a0, Mv, Dv, mat_, z1, S_, tok_):
            return newton_step(u0, v0, a0, Mv, Dv, mat_, z1, S_, tok_)

        def fwd(u0, v0, a0, Mv, Dv, mat_, z1, S_, tok_):
            a1 = step_a(u0, v0, a0, Mv, Dv, mat_, z1, S_, tok_)
            return a1, (a1, u0, v0, a0, Mv, Dv, mat_, z1, S_, tok_)

        def bwd(res, abar):
            a1, u0, v0, a0, Mv, Dv, mat_, z1, S_, tok_ = res

            def J(x):  # exact step Jacobian dR/da1 (symmetric)
                return jax.jvp(lambda aa: R_fn(aa, u0, v0, a0, Mv, Dv, mat_, z1), (a1,), (x,))[1]

            S_sg = jax.lax.stop_gradient(S_)
            lam0 = lin.solve(S_sg, tok_, abar)
            bn = jnp.linalg.norm(abar) + 1e-300

            def cond(c):
                lam, r, k = c
                return (jnp.linalg.norm(r) > self.adjoint_rtol * bn) & (k < 50)

            def body(c):
                lam, r, k = c
                lam = lam + lin.solve(S_sg, tok_, r)
                return lam, abar - J(lam), k + 1

            lam, _, _ = jax.lax.while_loop(cond, body, (lam0, abar - J(lam0), 0))
            _, vjp = jax.vjp(lambda *xs: R_fn(a1, *xs), u0, v0, a0, Mv, Dv, mat_, z1)
            cots = jax.tree_util.tree_map(lambda c: -c, vjp(lam))
            return (*cots, jnp.zeros_like(S_), None)  # S only preconditions: no derivative

        step_a.defvjp(fwd, bwd)

        u_init = lin.equilibrium(mat, Z[0], g)  # equilibrium under the first pressures

        def step(carry, z1):
            u0, v0, a0 = carry
            a1 = step_a(u0, v0, a0, M, D, mat, z1, S, tok)
            u1, v1 = scheme.advance(h, u0, v0, a0, a1)
            return (u1, v1, a1), model.marker_positions(u1)

        return _checkpointed_scan(step, (u_init, jnp.zeros(n), jnp.zeros(n)), Z[1:], self.checkpoint,
                                  model.marker_positions(u_init))


class ReducedRollout:
    """Linearized model (eq. 9) around q0(E), Galerkin-projected onto a fixed M-orthonormal basis V (eqs. 10-12),
    discretized *exactly* (zero-order hold, matrix exponential): a differentiable rollout without time-step error.

    With d = V xi:  xi'' + (alpha I + beta K_r) xi' + K_r xi = H_r z,  K_r = V^T K(q0(E)) V,  H_r = V^T H(q0(E))^T,
    V^T M V = I. E acts through q0(E) (implicit-function VJP), K and H exactly as in :class:`LinearRollout`; only
    the subspace is frozen. The default basis (:meth:`basis_at`) holds the ``n_modes`` lowest modes and the static
    actuation shapes K^-1 H^T, so the static response to every cavity is exact at the basis' parameters and the
    dynamic truncation error is that of the modes left out (heavily damped by beta). Rebuild the basis at new
    parameters when they move far (the fit does this in rounds).

    ``rollout(params, Z)``: Z (T+1, m) in Pa, Z[k] held on [t_k, t_k+1); start at the static response to Z[0].
    Returns markers (T+1, k, 3) in m, or with ``rates=True`` (markers, marker velocities) for Hermite interpolation.
    """

    def __init__(self, model: FEModel, dt: float, basis=None, *, reference: RolloutParams | None = None,
                 n_modes: int = 16, gravity=None, z0=None, solver: str = "auto"):
        self.lin = LinearRollout(model, dt, gravity=gravity, z0=z0, solver=solver)
        self.model, self.dt, self.n_modes, self.solver = model, float(dt), int(n_modes), solver
        self.marker_matrix = self.lin.marker_matrix  # dense marker matrix (p, n)
        if basis is None:
            basis = self.basis_at(reference if reference is not None else self.lin.default_params())
        self.set_basis(basis)
        self._call_jit = jax.jit(self.run, static_argnums=(2,))

    def default_params(self) -> RolloutParams:
        return self.lin.default_params()

    def basis_at(self, params: RolloutParams) -> np.ndarray:
        """M-orthonormal [lowest ``n_modes`` modes, K^-1 H^T] of the linearization at ``params`` (n, r)."""

        p = RolloutParams(*(float(v) for v in params))
        u, K, M, H = (np.asarray(a) for a in self.lin.linearization(p))
        Km, Mm = self.model.pattern.matrix(K), self.model.pattern.matrix(M)
        _, modes = lowest_modes(Km, Mm, self.n_modes, solver=self.solver)
        static = as_solver(self.solver).factorize(self.model.pattern.symmetric_csc(K)).solve(
            np.ascontiguousarray(H.T))
        W = np.hstack([modes, np.asarray(static).reshape(self.model.n, -1)])
        G = W.T @ (Mm @ W)  # M-orthonormalize by the eigendecomposition of the Gram matrix (drops dependent shapes)
        s = np.sqrt(np.diag(G))
        w, Q = np.linalg.eigh(G / np.outer(s, s))
        keep = w > 1e-10 * w.max()
        return (W / s) @ (Q[:, keep] / np.sqrt(w[keep]))

    def set_basis(self, V) -> None:
        """Freeze the basis ``V`` (n, r); calls without ``basis=`` use it."""
        self.V = self._check_basis(V)

    def _check_basis(self, V):
        V = jnp.asarray(V, dtype=jnp.float64)
        if V.ndim != 2 or V.shape[0] != self.model.n:
            raise SoftjaxError(f"basis must have shape ({self.model.n}, r), got {V.shape}")
        return V

    @property
    def r(self) -> int:
        return int(self.V.shape[1])

    def reduced_matrices(self, params: RolloutParams, basis=None):
        """(u_eq, K_r, M_r, H_r (r, m)) at q0(E), differentiable."""
        V = self.V if basis is None else self._check_basis(basis)
        u_eq, K, M, H = self.lin.linearization(params)
        spmv = self.lin.spmv_sym
        KV = jax.lax.map(lambda v: spmv(K, v), V.T)  # (r, n), one column at a time (memory n + nnz)
        MV = jax.lax.map(lambda v: spmv(M, v), V.T)
        Kr = KV @ V
        Mr = MV @ V
        return u_eq, 0.5 * (Kr + Kr.T), 0.5 * (Mr + Mr.T), (H @ V).T

    def discretization(self, params: RolloutParams, basis=None):
        """(u_eq, Phi_d (2r, 2r), Gamma_d (2r, m), K_r, H_r) of x = (xi, xi') over one step (ZOH, exact)."""
        p = RolloutParams(*(jnp.asarray(v, jnp.float64) for v in params))
        u_eq, Kr, Mr, Hr = self.reduced_matrices(p, basis)
        r, m = Kr.shape[0], Hr.shape[1]
        Minv = jnp.linalg.inv(Mr)  # = I up to round-off for the M-orthonormal basis (kept for a general V)
        A = jnp.block([[jnp.zeros((r, r)), jnp.eye(r)], [-Minv @ Kr, -Minv @ (p.alpha * Mr + p.beta * Kr)]])
        B = jnp.concatenate([jnp.zeros((r, m)), Minv @ Hr], axis=0)
        aug = jnp.zeros((2 * r + m, 2 * r + m)).at[: 2 * r, : 2 * r].set(A).at[: 2 * r, 2 * r :].set(B)
        E = jax.scipy.linalg.expm(aug * self.dt, max_squarings=64)  # stiff, beta-damped shapes: norm up to ~1e6
        return u_eq, E[: 2 * r, : 2 * r], E[: 2 * r, 2 * r :], Kr, Hr

    def __call__(self, params: RolloutParams, Z: PressureSamples, *, rates: bool = False, basis=None):
        V = self.V if basis is None else self._check_basis(basis)
        p = RolloutParams(*(jnp.asarray(v, jnp.float64) for v in params))
        return self._call_jit(p, jnp.asarray(Z), bool(rates), V)

    def run(self, params, Z, rates: bool = False, V=None):
        """The rollout as a traceable function (``__call__`` is its jitted form); ``V`` defaults to the basis."""
        V = self.V if V is None else V
        Z = jnp.asarray(Z, dtype=jnp.float64)
        if Z.ndim != 2 or Z.shape[1] != self.model.m:
            raise SoftjaxError(f"Z must have shape (steps + 1, {self.model.m}), got {Z.shape}")
        u_eq, Ph, Ga, Kr, Hr = self.discretization(params, V)
        U = Z - self.lin.z0[None, :]
        r = V.shape[1]
        x0 = jnp.concatenate([jnp.linalg.solve(Kr, Hr @ U[0]), jnp.zeros(r)])

        def step(x, uk):
            x1 = Ph @ x + Ga @ uk
            return x1, x1

        _, xs = jax.lax.scan(step, x0, U[:-1])
        xs = jnp.concatenate([x0[None], xs], axis=0)
        k = len(self.model.marker_names)
        PhiV = jnp.asarray(self.marker_matrix) @ V  # marker displacement per reduced coordinate (p, r)
        Y = self.model.marker_positions(u_eq)[None] + (xs[:, :r] @ PhiV.T).reshape(-1, k, 3)
        if rates:
            return Y, (xs[:, r:] @ PhiV.T).reshape(-1, k, 3)
        return Y
