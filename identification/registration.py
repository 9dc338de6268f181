"""Rigid registration of the motion-capture frame to the model frame and time alignment of the logs."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Float

__all__ = ["kabsch", "rotation_matrix", "rotation_vector", "non_collinear", "interpolate_markers",
           "estimate_frame_and_offset"]


def kabsch(P, Q, w=None):
    """(R, t) minimising sum_i w_i |R P_i + t - Q_i|^2 over rotations (det R = +1). P, Q: (N, 3); numpy or JAX
    arrays (traceable: the fit calls it inside its loss)."""
    P, Q = jnp.asarray(P, jnp.float64), jnp.asarray(Q, jnp.float64)
    w = jnp.ones(P.shape[0]) if w is None else jnp.asarray(w, jnp.float64)
    w = w / jnp.sum(w)
    pc, qc = w @ P, w @ Q
    H = (P - pc).T @ ((Q - qc) * w[:, None])
    U, _, Vt = jnp.linalg.svd(H)
    d = jnp.sign(jnp.linalg.det(Vt.T @ U.T))
    R = Vt.T @ jnp.diag(jnp.array([1.0, 1.0, 1.0]).at[2].set(jnp.where(d == 0, 1.0, d))) @ U.T
    return R, qc - R @ pc


def _kabsch_np(P, Q):
    """:func:`kabsch` with unit weights in NumPy (no JAX dispatch: the offset grid search calls it ~100 times)."""
    pc, qc = P.mean(0), Q.mean(0)
    U, _, Vt = np.linalg.svd((P - pc).T @ (Q - qc))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, 1.0 if d == 0 else d]) @ U.T
    return R, qc - R @ pc


def rotation_matrix(w):
    """Rodrigues: rotation by |w| rad about w/|w| (numpy or jax arrays)."""
    th2 = jnp.dot(w, w)
    small = th2 < 1e-12
    th2s = jnp.where(small, 1.0, th2)  # keep the unused branch finite (its gradient would be NaN at w = 0)
    th = jnp.sqrt(th2s)
    K = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    return jnp.eye(3) + a * K + b * (K @ K)


def rotation_vector(R):
    """Inverse of :func:`rotation_matrix` (angle < pi); numpy or JAX arrays (traceable)."""
    R = jnp.asarray(R, jnp.float64)
    c = jnp.clip((jnp.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = jnp.arccos(c)
    v = jnp.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    small = th < 1e-8
    ths = jnp.where(small, 1.0, th)
    return jnp.where(small, 0.5, ths / (2.0 * jnp.sin(ths))) * v


def non_collinear(points, tol=1e-3) -> bool:
    """Whether >= 3 points span a plane (second singular value of the centred cloud > tol * first)."""
    P = np.asarray(points, float)
    if len(P) < 3:
        return False
    s = np.linalg.svd(P - P.mean(0), compute_uv=False)
    return bool(s[1] > tol * s[0])


def interpolate_markers(Y: Float[np.ndarray, "T+1 k 3"], dt: float,
                        s: Float[np.ndarray, "F"]) -> Float[np.ndarray, "F k 3"]:
    """Marker positions ``Y`` (T+1, k, 3) on the step grid t_j = j dt, linearly interpolated at the times ``s``
    (F,); NaN outside [0, T dt]. NumPy (the offset search and the experiment design's Jacobian)."""
    T = Y.shape[0] - 1
    x = s / dt
    i = np.clip(np.floor(x).astype(int), 0, T - 1)
    w = (x - i)[:, None, None]
    out = (1 - w) * Y[i] + w * Y[i + 1]
    out[(x < 0) | (x > T)] = np.nan
    return out


def estimate_frame_and_offset(times, measured, Ysim, dt, *, max_offset=0.5, step=None, offset=None, rigid=True):
    """Rigid transform (mocap -> model) and time offset (pressure clock = marker clock + offset) from a simulated
    marker trajectory ``Ysim`` (T+1, k, 3) on t_k = k dt: for each candidate offset, Kabsch over all visible
    (frame, marker) pairs; the offset with the least residual wins. ``offset`` given: only the transform.
    ``rigid=False``: the frames coincide (identity transform), only the offset is searched.
    Returns (R, t, offset, rms_m, method)."""
    vis = np.all(np.isfinite(measured), axis=2)
    # rotation is determined when the visible points of all frames together are not on one line: markers on
    # one line at rest (as on the arm) still fix it once the arm bends
    can_rotate = non_collinear(measured[vis])
    cands = [float(offset)] if offset is not None else list(
        np.arange(-max_offset, max_offset + 1e-12, step or float(np.median(np.diff(times)))))
    best = None
    for tau in cands:
        S = interpolate_markers(Ysim, dt, times + tau)
        ok = vis & np.all(np.isfinite(S), axis=2)
        if ok.sum() < 3:
            continue
        P, Q = measured[ok], S[ok]
        if not rigid:
            R, t = np.eye(3), np.zeros(3)
        elif can_rotate:
            R, t = _kabsch_np(P, Q)
        else:
            R, t = np.eye(3), (Q - P).mean(0)
        res = np.sqrt(np.mean(np.sum((P @ R.T + t - Q) ** 2, axis=1)))
        if best is None or res < best[3]:
            best = (R, t, tau, res)
    if best is None:
        raise ValueError("no overlap between the marker frames and the simulated time span")
    method = ("identity (frames coincide)" if not rigid else "kabsch over all visible frames" if can_rotate
              else "translation only (markers collinear or < 3)")
    return (*best, method)
