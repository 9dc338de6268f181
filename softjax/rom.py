"""Reduced-order linear model (paper eqs. 10-12, 16) from a POD basis, its discretization and its error.

With a basis T (n x k) of the displacement/velocity space, V_r = blockdiag(T, T) (eq. 16) and x = V_r x_r + x_rbar.
Two projections W_r (both satisfy W_r^T V_r = I):

* ``"galerkin"`` (default): T made M-orthonormal (T^T M T = I) and W_r = blockdiag(M T, M T). Then
  W_r^T A V_r = [[-T^T D T, -T^T K T], [I, 0]], W_r^T B = [[T^T H^T], [0]]: the Galerkin projection of the
  second-order equations, with symmetric positive definite reduced K_r, D_r, so the ROM is stable for any basis
  and its energy 1/2 (v_r^T v_r + d_r^T K_r d_r) is the full model's energy restricted to span V_r. Default
  for that guarantee (the controller certificate builds on the same energy).
* ``"orthogonal"`` (the paper's literal choice): T orthonormal (T^T T = I), W_r = V_r, A_r = V_r^T A V_r with
  A of eq. 9, i.e. [[-T^T M^-1 D T, -T^T M^-1 K T], [I, 0]]; not stability-preserving in general (checked).

Outputs y = C V_r x_r (eq. 12 without the neglected part) are marker *positions* y0 + C V_r x_r here.
Discretization (:meth:`ReducedModel.discretize`) matches the full-order integrators of :mod:`softjax.dynamics`:
``"trapezoidal"`` (Tustin with input averaging, x1 = Ad x0 + B0 u0 + B1 u1 — the same map as Newmark average
acceleration on the second-order form), ``"backward-euler"``, ``"zoh"`` (exact for piecewise-constant input,
for digital control) or ``"foh"`` (exact for piecewise-linear input, the pressure schedules' ``"linear"``
interpolation; used by the dynamic feedforward). The neglected-state couplings W_r^T A V_rbar, W_rbar^T A V_r, W_rbar^T A V_rbar, C V_rbar
are available as matrix-free operators (:meth:`ReducedModel.coupling_operators`), with x_rbar represented by its
full-space image V_rbar x_rbar = (I - V_r W_r^T) x; nothing 2n x 2n is formed.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
from jaxtyping import Float
import scipy.io
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import SoftjaxError
from .integrators import n_steps
from .dynamics import LinearSimulator
from .linalg import as_solver, factorize
from .modes import lowest_modes

__all__ = ["ReducedModel", "DiscreteROM", "reduce_linearization", "load_rom", "reduction_error",
           "output_compliance_basis"]


@dataclasses.dataclass
class DiscreteROM:
    """x_{k+1} = Ad x_k + B0 u_k + B1 u_{k+1},  y_k = y0 + C x_k (u = z - z0 in Pa, y in m)."""

    Ad: np.ndarray
    B0: np.ndarray
    B1: np.ndarray
    C: np.ndarray
    y0: np.ndarray
    dt: float
    method: str

    def simulate(self, U, x0=None) -> np.ndarray:
        """Outputs (T+1, p) for inputs U (T+1, m) (numpy; see :meth:`jax_simulator` for speed)."""
        U = np.asarray(U, dtype=np.float64)
        r = self.Ad.shape[0]
        x = np.zeros(r) if x0 is None else np.asarray(x0, dtype=np.float64)
        V = U[:-1] @ self.B0.T + U[1:] @ self.B1.T
        X = np.empty((U.shape[0], r))
        X[0] = x
        Ad = self.Ad
        for k in range(V.shape[0]):
            x = Ad @ x + V[k]
            X[k + 1] = x
        return X @ self.C.T + self.y0

    def jax_simulator(self, *, unroll: int = 8):
        """Jitted ``f(U, x0) -> Y`` (lax.scan); vmap it for batches of schedules."""
        import jax
        import jax.numpy as jnp

        Ad, B0, B1, C, y0 = (jnp.asarray(a) for a in (self.Ad, self.B0, self.B1, self.C, self.y0))

        def run(U, x0):
            V = U[:-1] @ B0.T + U[1:] @ B1.T

            def step(x, vk):
                x = Ad @ x + vk
                return x, x

            _, X = jax.lax.scan(step, x0, V, unroll=unroll)
            X = jnp.concatenate([x0[None], X])
            return X @ C.T + y0

        return jax.jit(run)

    def jax_batch_simulator(self, *, time_major: bool = False, dtype=None):
        """Jitted ``f(U, x0) -> Y`` for a batch of schedules, faster than ``vmap(jax_simulator())``.

        U (B, T+1, m) -> Y (B, T+1, p), or with ``time_major`` U (T+1, m, B) -> Y (T+1, p, B) (no transposes: the
        fastest layout). The state is carried as (r, B), so each step is two small GEMMs along the batch, and the
        next-input term is folded in: w_k = x_k - B1 u_k gives w_{k+1} = Ad w_k + (Ad B1 + B0) u_k,
        y_k = C w_k + C B1 u_k + y0 (one pass over the inputs, no (T, B, r) intermediate). ``dtype``
        (e.g. ``jnp.float32``) runs in that precision (outputs cast back to float64 by the caller if needed).
        x0 (r,) is shared by the batch. Shard U over the batch axis to use several devices."""
        import jax
        import jax.numpy as jnp

        dt = jnp.float64 if dtype is None else dtype
        Ad, B0, B1, C, y0 = (jnp.asarray(a, dt) for a in (self.Ad, self.B0, self.B1, self.C, self.y0))
        G, Dd = Ad @ B1 + B0, C @ B1

        def run_tm(Ut, x0):
            Ut = Ut.astype(dt)
            W0 = jnp.asarray(x0, dt)[:, None] - B1 @ Ut[0]

            def step(W, u):
                return Ad @ W + G @ u, C @ W + Dd @ u + y0[:, None]

            _, Y = jax.lax.scan(step, W0, Ut)
            return Y

        if time_major:
            return jax.jit(run_tm)
        return jax.jit(lambda U, x0: jnp.transpose(run_tm(jnp.transpose(U, (1, 2, 0)), x0), (2, 0, 1)))


@dataclasses.dataclass(eq=False)
class ReducedModel:
    """Continuous-time reduced model x_r' = A x_r + B u, y = y0 + C x_r (eq. 12), x_r = (v_r, d_r) in R^r, r = 2k."""

    A: Float[np.ndarray, "r r"]
    B: Float[np.ndarray, "r m"]
    C: Float[np.ndarray, "p r"]
    basis: Float[np.ndarray, "n k"]  # T
    test_basis: Float[np.ndarray, "n k"]  # M T (galerkin) or T (orthogonal): x_r = blockdiag(W, W)^T x
    y0: Float[np.ndarray, "p"]
    z0: Float[np.ndarray, "m"]
    projection: str
    actuator_names: list
    marker_names: list
    free_dofs: np.ndarray
    singular_values: np.ndarray | None = None
    energy_fraction: float | None = None
    quantity: str | None = None
    inner_product: str | None = None
    alpha: float | None = None
    beta: float | None = None

    @property
    def k(self) -> int:
        return self.basis.shape[1]

    @property
    def r(self) -> int:
        return 2 * self.k

    def eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.A)

    def is_stable(self) -> bool:
        return bool(np.max(self.eigenvalues().real) < 0)

    def reduce_state(self, v, d) -> np.ndarray:
        """x_r = W_r^T x for a full state (v, d) (eq. 11)."""
        return np.concatenate([self.test_basis.T @ np.asarray(v), self.test_basis.T @ np.asarray(d)])

    def lift(self, xr) -> tuple[np.ndarray, np.ndarray]:
        """(v, d) = V_r x_r (eq. 10 without the neglected part)."""
        xr = np.asarray(xr)
        return self.basis @ xr[: self.k], self.basis @ xr[self.k :]

    def equilibrium(self, u) -> np.ndarray:
        """Reduced static state for a constant input u = z - z0: x_r = -A^-1 B u."""
        return -np.linalg.solve(self.A, self.B @ np.asarray(u, dtype=np.float64))

    def discretize(self, dt: float, method: str = "trapezoidal") -> DiscreteROM:
        r, h = self.r, float(dt)
        I = np.eye(r)
        if method == "trapezoidal":
            lu = sla.lu_factor(I - 0.5 * h * self.A)
            Ad = sla.lu_solve(lu, I + 0.5 * h * self.A)
            B0 = B1 = sla.lu_solve(lu, 0.5 * h * self.B)
        elif method == "backward-euler":
            lu = sla.lu_factor(I - h * self.A)
            Ad = sla.lu_solve(lu, I)
            B0, B1 = np.zeros_like(self.B), sla.lu_solve(lu, h * self.B)
        elif method == "zoh":
            m = self.B.shape[1]
            E = sla.expm(np.block([[self.A, self.B], [np.zeros((m, r + m))]]) * h)
            Ad, B0, B1 = E[:r, :r], E[:r, r:], np.zeros_like(self.B)
        elif method == "foh":  # u linear between samples: x1 = e^{Ah} x0 + (Ga - Gb) u0 + Gb u1
            m = self.B.shape[1]
            Z = np.zeros
            E = sla.expm(np.block([[self.A, self.B, Z((r, m))], [Z((m, r + m)), np.eye(m)], [Z((m, r + 2 * m))]]) * h)
            Ga, Gb = E[:r, r:r + m], E[:r, r + m:] / h
            Ad, B0, B1 = E[:r, :r], Ga - Gb, Gb
        else:
            raise SoftjaxError(f"unknown discretization {method!r} (trapezoidal, backward-euler, zoh, foh)")
        return DiscreteROM(Ad, B0, B1, self.C, self.y0, h, method)

    def simulate(self, schedule, duration: float, dt: float, *, method: str = "trapezoidal", initial="reference"):
        """Marker positions (T+1, markers, 3) for a :class:`~softjax.schedule.PressureSchedule`."""
        nsteps = n_steps(duration, dt)
        times = np.arange(nsteps + 1) * dt
        U = schedule.sample(times) - self.z0[None, :]
        x0 = self.equilibrium(U[0]) if initial == "equilibrium" else np.zeros(self.r)
        Y = self.discretize(dt, method).simulate(U, x0)
        return times, Y.reshape(nsteps + 1, -1, 3)

    def to_statespace(self):
        """python-control ``StateSpace`` (continuous; outputs are displacements y - y0)."""
        import control

        return control.ss(self.A, self.B, self.C, np.zeros((self.C.shape[0], self.B.shape[1])))

    def coupling_operators(self, lin, solver: str = "auto") -> dict:
        """Matrix-free couplings with the neglected state (eq. 12), x_rbar given by its image V_rbar x_rbar in R^2n:

        ``"Ar_rbar"``: W_r^T A V_rbar (2n -> r), ``"Arbar_r"``: V_rbar W_rbar^T A V_r (r -> 2n),
        ``"Arbar"``: V_rbar W_rbar^T A V_rbar (2n -> 2n), ``"Brbar"``: V_rbar W_rbar^T B (m -> 2n),
        ``"Crbar"``: C V_rbar (2n -> p), and ``"complement"``: the projector I - V_r W_r^T (2n -> 2n).
        """
        A, Bop = lin.operators(solver)
        n, r, k, m = lin.n, self.r, self.k, self.B.shape[1]
        T, W = self.basis, self.test_basis
        C = lin.C.tocsr()

        def comp(x):
            x = np.asarray(x).reshape(-1)
            v, d = x[:n], x[n:]
            return np.concatenate([v - T @ (W.T @ v), d - T @ (W.T @ d)])

        def wr(x):
            x = np.asarray(x).reshape(-1)
            return np.concatenate([W.T @ x[:n], W.T @ x[n:]])

        def vr(xr):
            xr = np.asarray(xr).reshape(-1)
            return np.concatenate([T @ xr[:k], T @ xr[k:]])

        L = spla.LinearOperator
        return {
            "complement": L((2 * n, 2 * n), matvec=comp, dtype=np.float64),
            "Ar_rbar": L((r, 2 * n), matvec=lambda x: wr(A @ comp(x)), dtype=np.float64),
            "Arbar_r": L((2 * n, r), matvec=lambda xr: comp(A @ vr(xr)), dtype=np.float64),
            "Arbar": L((2 * n, 2 * n), matvec=lambda x: comp(A @ comp(x)), dtype=np.float64),
            "Brbar": L((2 * n, m), matvec=lambda u: comp(Bop @ np.asarray(u).reshape(-1)), dtype=np.float64),
            "Crbar": L((C.shape[0], 2 * n), matvec=lambda x: C @ comp(x), dtype=np.float64),
        }

    # ----------------------------------------------------------------- files
    def arrays(self) -> dict:
        """The arrays :meth:`save` writes (name -> value), e.g. to embed the ROM in a controller file."""
        d = {
            "A": self.A, "B": self.B, "C": self.C, "T": self.basis, "W": self.test_basis, "y0": self.y0,
            "z0": self.z0, "r": self.r, "projection": self.projection, "free_dofs": self.free_dofs,
            "actuator_names": np.array(self.actuator_names), "marker_names": np.array(self.marker_names),
        }
        for key, val in (("singular_values", self.singular_values), ("energy_fraction", self.energy_fraction),
                         ("quantity", self.quantity), ("inner_product", self.inner_product),
                         ("alpha", self.alpha), ("beta", self.beta)):
            if val is not None:
                d[key] = val
        return d

    def save(self, path) -> Path:
        """``.npz`` or ``.mat`` (MATLAB v5): A, B, C (continuous, eq. 12), T, W, y0 (m), z0 (Pa), r, projection,
        free_dofs, actuator_names, marker_names, singular_values, energy_fraction, quantity, inner_product."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix == ".mat":
            scipy.io.savemat(path, self.arrays(), do_compression=True)
        elif path.suffix == ".npz":
            np.savez(path, **self.arrays())
        else:
            raise SoftjaxError(f"{path}: ROM file must end in .npz or .mat")
        return path


def load_rom(path) -> ReducedModel:
    """Read a ROM written by :meth:`ReducedModel.save`."""
    path = Path(path)
    if not path.exists():
        raise SoftjaxError(f"{path}: ROM file not found")
    if path.suffix == ".mat":
        raw = scipy.io.loadmat(path, squeeze_me=False)
    else:
        with np.load(path, allow_pickle=False) as f:
            raw = {k: f[k] for k in f.files}
    missing = [k for k in ("A", "B", "C", "T", "W", "y0", "z0") if k not in raw]
    if missing:
        raise SoftjaxError(f"{path}: not a softjax ROM file (missing {', '.join(missing)})")

    def arr(k, ndim):
        a = np.asarray(raw[k], dtype=np.float64)
        return a.reshape(-1) if ndim == 1 else a.reshape(a.shape[0], -1) if a.ndim > 1 else a

    def s(k, default=None):
        if k not in raw:
            return default
        v = np.asarray(raw[k]).reshape(-1)
        return str(v[0]).strip() if v.size else default

    def names(k):
        return [str(x).strip() for x in np.asarray(raw[k]).reshape(-1)] if k in raw else []

    def f(k):
        return float(np.asarray(raw[k]).reshape(-1)[0]) if k in raw else None

    return ReducedModel(
        A=arr("A", 2), B=arr("B", 2), C=arr("C", 2), basis=arr("T", 2), test_basis=arr("W", 2), y0=arr("y0", 1),
        z0=arr("z0", 1), projection=s("projection", "galerkin"), actuator_names=names("actuator_names"),
        marker_names=names("marker_names"), free_dofs=np.asarray(raw.get("free_dofs", np.zeros(0))).reshape(-1).astype(np.int64),
        singular_values=arr("singular_values", 1) if "singular_values" in raw else None,
        energy_fraction=f("energy_fraction"), quantity=s("quantity"), inner_product=s("inner_product"),
        alpha=f("alpha"), beta=f("beta"),
    )


def reduce_linearization(lin, basis, r: int | None = None, *, projection: str = "galerkin", pod=None,
                         solver: str = "auto") -> ReducedModel:
    """ROM of eq. 12 from a linearization and a basis (n, >= r/2) — POD vectors or any other (e.g. modes).

    ``r`` is the reduced state dimension (the paper's r = 10: x_r = (T^T v, T^T d) with 5 basis vectors); it must
    be even. Default: all columns of ``basis``.
    """
    T = np.asarray(basis, dtype=np.float64)
    if T.ndim != 2 or T.shape[0] != lin.n:
        raise SoftjaxError(f"basis must have shape ({lin.n}, k), got {T.shape}")
    if r is None:
        r = 2 * T.shape[1]
    if r % 2 or r < 2:
        raise SoftjaxError(f"reduced state dimension r = {r} must be even and >= 2 (x_r = (v_r, d_r), r/2 vectors)")
    k = r // 2
    if k > T.shape[1]:
        raise SoftjaxError(f"r = {r} needs {k} basis vectors, only {T.shape[1]} available")
    T = T[:, :k]
    M, K, D = lin.M.tocsr(), lin.K.tocsr(), lin.D.tocsr()
    Ht = lin.H.T.toarray() if sp.issparse(lin.H) else np.asarray(lin.H).T
    n = lin.n
    if projection == "galerkin":
        G = T.T @ (M @ T)
        try:
            R = np.linalg.cholesky(0.5 * (G + G.T))
        except np.linalg.LinAlgError:
            raise SoftjaxError("basis is rank deficient (T^T M T not positive definite)") from None
        T = sla.solve_triangular(R, T.T, lower=True).T  # T R^-T: T^T M T = I
        W = M @ T
        Kr, Dr = T.T @ (K @ T), T.T @ (D @ T)
        Kr, Dr = 0.5 * (Kr + Kr.T), 0.5 * (Dr + Dr.T)
        Bv = T.T @ Ht
        A = np.block([[-Dr, -Kr], [np.eye(k), np.zeros((k, k))]])
    elif projection == "orthogonal":
        T, Rq = np.linalg.qr(T)
        if np.min(np.abs(np.diag(Rq))) < 1e-12 * np.max(np.abs(np.diag(Rq))):
            raise SoftjaxError("basis is rank deficient")
        W = T
        Mf = as_solver(solver).factorize(M.tocsc())
        MiDT, MiKT = Mf.solve(D @ T), Mf.solve(K @ T)
        A = np.block([[-T.T @ MiDT, -T.T @ MiKT], [np.eye(k), np.zeros((k, k))]])
        Bv = T.T @ Mf.solve(Ht)
    else:
        raise SoftjaxError(f"unknown projection {projection!r} (galerkin, orthogonal)")
    B = np.vstack([Bv, np.zeros((k, Bv.shape[1]))])
    Cm = lin.C.tocsr()
    C = np.hstack([Cm[:, :n] @ T, Cm[:, n:] @ T])
    y0 = np.asarray(lin.markers_q0, dtype=np.float64).reshape(-1) if lin.markers_q0 is not None else np.zeros(C.shape[0])
    rom = ReducedModel(A, B, C, T, W, y0, np.asarray(lin.z0, dtype=np.float64), projection, list(lin.actuator_names),
                       list(lin.marker_names), np.asarray(lin.free_dofs), alpha=lin.alpha, beta=lin.beta)
    if pod is not None:
        rom.singular_values = pod.singular_values
        rom.energy_fraction = pod.energy_fraction(k)
        rom.quantity, rom.inner_product = pod.quantity, pod.inner_product
    return rom


def output_compliance_basis(lin, *, n_modes: int = 2, markers=("tip",), solver: str = "auto") -> np.ndarray:
    """Output-aware basis: the ``n_modes`` lowest modes and the compliance shapes K^-1 C_m^T of the given markers
    (3 per marker). n_modes = 2 with the tip gives 5 vectors, the paper's r = 10.

    With span(T) containing K^-1 C^T, the Galerkin ROM reproduces the static marker response to *any* load exactly:
    K^-1 C^T = T a gives C = a^T T^T K, so C T (T^T K T)^-1 T^T f = a^T T^T f = C K^-1 f. The modes add the
    dominant dynamics. On held-out schedules (tests/test_rom.py's) the r = 10 tip error is 0.5 % / 2.8 % of the tip
    excursion on arm_paper (5 lowest modes: 13.7 % / 6.2 %; 5 displacement-POD vectors: 55-58 %)."""

    names = list(lin.marker_names)
    rows = []
    for mk in markers:
        if mk not in names:
            raise SoftjaxError(f"no marker {mk!r} (markers: {', '.join(names)})")
        i = names.index(mk)
        rows.extend(range(3 * i, 3 * i + 3))
    Cd = lin.C.tocsr()[rows][:, lin.n:].toarray()
    Y = factorize(lin.K.tocsc(), solver).solve(Cd.T)
    parts = [Y]
    if n_modes > 0:
        _, V = lowest_modes(lin.K, lin.M, n_modes, solver=solver)
        parts.insert(0, V)
    return np.hstack(parts)


def reduction_error(lin, roms: dict, schedules: dict, *, duration: float, dt: float, integrator="trapezoidal",
                    nonlinear: dict | None = None, length: float | None = None) -> list[dict]:
    """Marker errors of ROMs against the full-order linear model (and nonlinear trajectories, if given).

    ``roms``: name -> ReducedModel; ``schedules``: name -> PressureSchedule (held-out inputs, starting at z0);
    ``nonlinear``: schedule name -> marker positions (T+1, markers, 3) of the nonlinear full-order model on the same
    time grid. Returns rows with max / RMS error over all markers and steps (m), the tip's max error, the largest
    tip excursion, and errors relative to ``length`` (arm length) and to the excursion.
    """

    full = LinearSimulator(lin, dt, integrator)
    rows = []
    for sname, sched in schedules.items():
        t0 = time.perf_counter()
        ref = full.run(sched, duration, initial="reference").markers
        t_full = time.perf_counter() - t0
        exc = float(np.max(np.linalg.norm(ref[:, -1] - ref[0, -1], axis=1)))
        refs = {"linear": ref}
        if nonlinear and sname in nonlinear:
            refs["nonlinear"] = np.asarray(nonlinear[sname])
        for rname, rom in roms.items():
            t0 = time.perf_counter()
            _, Y = rom.simulate(sched, duration, dt, method=integrator)
            t_rom = time.perf_counter() - t0
            for against, R in refs.items():
                err = np.linalg.norm(Y - R, axis=2)
                tip = float(err[:, -1].max())
                row = {"schedule": sname, "rom": rname, "r": rom.r, "against": against,
                       "max_error_m": float(err.max()), "rms_error_m": float(np.sqrt(np.mean(err**2))),
                       "tip_max_error_m": tip, "tip_excursion_m": exc,
                       "tip_error_over_excursion": tip / exc if exc > 0 else float("nan"),
                       "seconds_full": t_full, "seconds_rom": t_rom}
                if length:
                    row["max_error_over_length"] = row["max_error_m"] / length
                rows.append(row)
    return rows
