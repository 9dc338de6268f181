"""The one-step time integrators of every simulator, rollout, snapshot path and ROM (eqs. 1 and 9).

All of softjax steps the second-order form M a + D v + f(d) = H^T z with one family (Newmark's):

    d1 = d0 + h v0 + h^2 (b0 a0 + b1 a1),    v1 = v0 + h (g0 a0 + g1 a1)

written as a *predictor* (the part known at the step's start) and a *corrector* (the part proportional to the
unknown a1):

    ds = d0 + h v0 + b0 h^2 a0,   vs = v0 + g0 h a0;     d1 = ds + b1 h^2 a1,   v1 = vs + g1 h a1

so that the implicit equation for a1 has the iteration matrix S = M + g1 h D + b1 h^2 K.

* ``trapezoidal`` (average acceleration, b0 = b1 = 1/4, g0 = g1 = 1/2): second order, no numerical damping
  (|amplification| = 1 for every undamped linear mode) — the default, so identified damping is physical.
* ``backward-euler`` (b0 = g0 = 0, b1 = g1 = 1; SOFA's EulerImplicitSolver): first order, numerical damping
  |amplification| = 1 / sqrt(1 + (omega h)^2) per step for an undamped mode.

With Rayleigh damping D = alpha M + beta K a linear step needs one mass product instead of D v and K d: the
products (M v, K v, K d, M a, K a) are carried along (:meth:`Newmark.carried_predict` / :meth:`carried_correct`;
K a from S a = rhs) and recomputed exactly now and then by the caller. The methods are plain arithmetic, so they
serve NumPy arrays (host simulators) and JAX arrays (jitted rollouts, batched snapshots) alike.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .errors import SoftjaxError

__all__ = ["INTEGRATORS", "Newmark", "integrator", "integrator_amplification", "n_steps"]

#: (b0, b1, g0, g1) of the one-step family above, by name
INTEGRATORS = {
    "trapezoidal": (0.25, 0.25, 0.5, 0.5),
    "backward-euler": (0.0, 1.0, 0.0, 1.0),
}


class Newmark(NamedTuple):
    """One member of the family: d1 = d0 + h v0 + h^2 (b0 a0 + b1 a1), v1 = v0 + h (g0 a0 + g1 a1)."""

    name: str
    b0: float
    b1: float
    g0: float
    g1: float

    @property
    def coeffs(self) -> tuple[float, float, float, float]:
        """(b0, b1, g0, g1)."""
        return self.b0, self.b1, self.g0, self.g1

    @property
    def needs_initial_acceleration(self) -> bool:
        """Whether a0 enters the step (b0 or g0 nonzero): then a0 must come from the equation of motion."""
        return bool(self.b0 or self.g0)

    def iteration_weights(self, h: float) -> tuple[float, float]:
        """(c_d, c_k) = (g1 h, b1 h^2): S = M + c_d D + c_k K."""
        return self.g1 * h, self.b1 * h * h

    def predict(self, h: float, d, v, a):
        """(ds, vs): the state at the step's end with a1 = 0."""
        return d + h * v + (self.b0 * h * h) * a, v + (self.g0 * h) * a

    def correct(self, h: float, ds, vs, a1):
        """(d1, v1) from the predictor and the new acceleration."""
        return ds + (self.b1 * h * h) * a1, vs + (self.g1 * h) * a1

    def advance(self, h: float, d, v, a0, a1):
        """(d1, v1): one whole step (predictor + corrector)."""
        ds, vs = self.predict(h, d, v, a0)
        return self.correct(h, ds, vs, a1)

    def retreat(self, h: float, d1, v1, a0, a1):
        """(d0, v0) from the state at the step's end: the exact inverse of :meth:`advance` (no solve)."""
        v0 = v1 - h * (self.g0 * a0 + self.g1 * a1)
        d0 = d1 - h * v0 - h * h * (self.b0 * a0 + self.b1 * a1)
        return d0, v0

    def first_guess(self, a0):
        """Newton's start for a1: -(b0/b1) a0, i.e. the displacement predictor d1 = d0 + h v0 (safe after
        sudden pressure changes; follows the step-to-step sign flip of stiff modes under the trapezoidal rule)."""
        return -(self.b0 / self.b1) * a0

    # ---- Rayleigh damping, products carried along (one mass product and one solve per linear step)
    def carried_predict(self, h: float, products):
        """(M vs, K vs, K ds) from the carried (M v, K v, K d, M a, K a)."""
        Mv, Kv, Kd, Ma, Ka = products
        return Mv + (self.g0 * h) * Ma, Kv + (self.g0 * h) * Ka, Kd + h * Kv + (self.b0 * h * h) * Ka

    @staticmethod
    def carried_rhs(force, alpha, beta, predicted):
        """rhs = H^T u - D vs - K ds with D = alpha M + beta K, from :meth:`carried_predict`'s products."""
        Mvs, Kvs, Kds = predicted
        return force - alpha * Mvs - beta * Kvs - Kds

    def carried_correct(self, h: float, alpha, beta, rhs, predicted, Ma1):
        """The carried products at the step's end, given M a1 (S a1 = rhs gives K a1 without a product)."""
        Mvs, Kvs, Kds = predicted
        cd, ck = self.iteration_weights(h)
        Ka1 = (rhs - (1.0 + cd * alpha) * Ma1) / (cd * beta + ck)
        return Mvs + cd * Ma1, Kvs + cd * Ka1, Kds + ck * Ka1, Ma1, Ka1

    def amplification(self, omega_h: float, zeta: float = 0.0) -> complex:
        """Exact one-step amplification (eigenvalue of largest modulus) on x'' + 2 zeta w x' + w^2 x = 0."""
        b0, b1, g0, g1 = self.coeffs
        w = omega_h  # with h = 1
        c = 2 * zeta * w
        # state (d, v, a) -> (d1, v1, a1); a1 from a1 + c v1 + w^2 d1 = 0
        S = 1 + c * g1 + w**2 * b1
        T = np.zeros((3, 3))
        a_row = -np.array([w**2, c + w**2, c * g0 + w**2 * b0]) / S
        T[2] = a_row
        T[0] = np.array([1.0, 1.0, b0]) + b1 * a_row
        T[1] = np.array([0.0, 1.0, g0]) + g1 * a_row
        ev = np.linalg.eigvals(T)
        return complex(ev[np.argmax(np.abs(ev))])


def integrator(name) -> Newmark:
    """The integrator called ``name`` (``"trapezoidal"``, ``"backward-euler"``); a :class:`Newmark` passes through."""
    if isinstance(name, Newmark):
        return name
    if name not in INTEGRATORS:
        raise SoftjaxError(f"unknown integrator {name!r}; choose {' or '.join(INTEGRATORS)}")
    return Newmark(name, *INTEGRATORS[name])


def integrator_amplification(name: str, omega_h: float, zeta: float = 0.0) -> complex:
    """Exact one-step amplification of integrator ``name`` on x'' + 2 zeta w x' + w^2 x = 0 (w h = ``omega_h``)."""
    return integrator(name).amplification(omega_h, zeta)


def n_steps(duration: float, dt: float) -> int:
    """Number of steps of size ``dt`` in ``duration`` (both s); an error unless it divides exactly."""
    if not (dt > 0 and np.isfinite(dt)):
        raise SoftjaxError(f"time step must be > 0 s, got {dt}")
    if not (duration > 0 and np.isfinite(duration)):
        raise SoftjaxError(f"duration must be > 0 s, got {duration}")
    n = int(round(duration / dt))
    if abs(n * dt - duration) > 1e-9 * max(1.0, duration):
        raise SoftjaxError(f"duration {duration} s is not a multiple of dt = {dt} s")
    return n
