"""Linearization at an equilibrium (q0, z0): M, K, D, H, C and the state space (A, B, C) of eq. (9).

    x = (v, d),  d = q - q0,  u = z - z0
    x' = [[-M^-1 D, -M^-1 K], [I, 0]] x + [[M^-1 H^T], [0]] u,   y = C x
with Rayleigh damping D = alpha M + beta K (eq. 5), K = K(q0, z0) including pressure-load stiffness.
C (p x 2n, p = 3 x markers, marker-major) interpolates marker displacements barycentrically:
y is the marker displacement from the equilibrium position (positions = markers_q0 + y).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from jaxtyping import Float, Int
import scipy.io
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import SoftjaxError
from .fem import FEModel, Material
from .linalg import SparseSolver, as_solver

__all__ = ["Linearization", "linearize", "load_linearization", "save_linearization", "marker_matrix"]

_SPARSE_KEYS = ("M", "K", "D", "H", "C")


@dataclasses.dataclass(eq=False)
class Linearization:
    """Linear model around (q0, z0); matrices restricted to free DOFs (scipy sparse)."""

    M: sp.csr_matrix  # (n, n) mass
    K: sp.csr_matrix  # (n, n) tangent stiffness at q0
    D: sp.csr_matrix  # (n, n) Rayleigh damping alpha M + beta K
    H: sp.csr_matrix  # (m, n) actuation dV/dq
    C: sp.csr_matrix  # (p, 2n) marker output of (v, d)
    free_dofs: Int[np.ndarray, "n"]
    q0: Float[np.ndarray, "N 3"]  # equilibrium positions
    rest: Float[np.ndarray, "N 3"]  # rest positions
    z0: Float[np.ndarray, "m"]
    alpha: float
    beta: float
    actuator_names: list
    marker_names: list
    markers_q0: Float[np.ndarray, "p"] | None = None  # marker positions at q0 in m, marker-major
    element: str = "P1"  # "P1" or "P2": nodes 0..vertex_nodes-1 are the vertices, the rest (P2) edge nodes
    vertex_nodes: int | None = None
    cells: Int[np.ndarray, "E nodes"] | None = None  # element connectivity (P2: VTK tetra10 order)
    # cache of static_gain(); not an __init__ argument, so dataclasses.replace (new K, H or C) starts without it
    _static_gain: np.ndarray | None = dataclasses.field(default=None, init=False, repr=False, compare=False)

    @property
    def n(self) -> int:
        return self.M.shape[0]

    def static_gain(self, factor=None) -> np.ndarray:
        """Marker displacement per pressure (p x m, m/Pa): C_d K^-1 H^T (one K factorization, or ``factor``, a
        factorization of K at hand; then cached)."""
        if self._static_gain is None:
            Kf = factor if factor is not None else SparseSolver("auto").factorize(self.K.tocsc())
            X = Kf.solve(self.H.T.toarray())
            self._static_gain = np.asarray(self.C[:, self.n:] @ X)
        return self._static_gain

    def operators(self, solver: str = "auto"):
        """(A, B) as scipy LinearOperators (M factorized once; never forms M^-1)."""
        n, m = self.n, self.H.shape[0]
        Mf = as_solver(solver).factorize(self.M)
        K, D, Ht = self.K, self.D, self.H.T.tocsr()

        def a_mv(x):
            x = np.asarray(x).reshape(-1)
            v, d = x[:n], x[n:]
            return np.concatenate([-Mf.solve(D @ v + K @ d), v])

        def a_rmv(y):  # A^T y
            y = np.asarray(y).reshape(-1)
            w = Mf.solve(y[:n])  # M symmetric
            return np.concatenate([-(D @ w) + y[n:], -(K @ w)])

        def b_mv(u):
            return np.concatenate([Mf.solve(Ht @ np.asarray(u).reshape(-1)), np.zeros(n)])

        def b_rmv(y):
            return self.H @ Mf.solve(np.asarray(y).reshape(-1)[:n])

        A = spla.LinearOperator((2 * n, 2 * n), matvec=a_mv, rmatvec=a_rmv, dtype=np.float64)
        B = spla.LinearOperator((2 * n, m), matvec=b_mv, rmatvec=b_rmv, dtype=np.float64)
        return A, B

    def dense_state_space(self, max_n: int = 6000):
        """Dense (A, B, C) for small models (refuses n > max_n)."""
        n = self.n
        if n > max_n:
            raise SoftjaxError(f"dense state space refused for n = {n} > {max_n}; use operators()")
        Md = self.M.toarray()
        MiK = np.linalg.solve(Md, self.K.toarray())
        MiD = np.linalg.solve(Md, self.D.toarray())
        A = np.block([[-MiD, -MiK], [np.eye(n), np.zeros((n, n))]])
        B = np.vstack([np.linalg.solve(Md, self.H.T.toarray()), np.zeros((n, self.H.shape[0]))])
        return A, B, self.C.toarray()

    def save(self, path) -> None:
        save_linearization(self, path)


def marker_matrix(model: FEModel) -> sp.csr_matrix:
    """Phi (p x n): marker displacements = Phi @ d (shape-function weights, free DOFs only)."""
    rows, cols, vals = [], [], []
    for k, (nodes, w) in enumerate(zip(model.marker_nodes, model.marker_weights)):
        for a in range(len(nodes)):
            node = nodes[a]
            for c in range(3):
                j = model.dof_map[3 * node + c]
                if j >= 0 and w[a] != 0.0:
                    rows.append(3 * k + c)
                    cols.append(j)
                    vals.append(w[a])
    p = 3 * len(model.marker_names)
    return sp.csr_matrix((vals, (rows, cols)), shape=(p, model.n))


def linearize(
    model: FEModel,
    u0,
    z0=None,
    material: Material | None = None,
    *,
    alpha: float | None = None,
    beta: float | None = None,
) -> Linearization:
    """Linearization at the equilibrium ``u0`` (free displacements) under pressures ``z0`` (eq. 9)."""
    robot = model.robot
    if material is None:
        if robot is None:
            raise SoftjaxError("material not given and the model has no robot description")
        material = robot.material
    alpha = robot.rayleigh_alpha if alpha is None and robot is not None else (alpha or 0.0)
    beta = robot.rayleigh_beta if beta is None and robot is not None else (beta or 0.0)
    z0 = np.zeros(model.m) if z0 is None else np.asarray(z0, dtype=np.float64)
    u0 = jnp.asarray(u0, dtype=jnp.float64)
    M = model.mass_matrix(material.density)
    K = model.stiffness(u0, material, z0)
    D = (alpha * M + beta * K).tocsr()
    H = sp.csr_matrix(model.H(u0))
    H.eliminate_zeros()
    Phi = marker_matrix(model)
    C = sp.hstack([sp.csr_matrix(Phi.shape), Phi]).tocsr()
    lin = Linearization(
        M=M, K=K, D=D, H=H, C=C,
        free_dofs=model.free_dofs.copy(),
        q0=model.deformed_points(u0), rest=model.mesh.points.copy(), z0=z0,
        alpha=float(alpha), beta=float(beta),
        actuator_names=list(model.cavity_names), marker_names=list(model.marker_names),
        markers_q0=np.asarray(model.marker_positions(u0)).reshape(-1),
        element=model.element.name, vertex_nodes=int(model.mesh.tets.max()) + 1,
        cells=np.asarray(model.mesh.element_nodes, dtype=np.int64),
    )
    return lin


def save_linearization(lin: Linearization, path) -> None:
    """Write .mat (MATLAB v5, sparse kept sparse) or .npz (CSR triplets) with the contract's keys."""
    path = Path(path)
    common = {
        "free_dofs": np.asarray(lin.free_dofs, dtype=np.int64),
        "q0": lin.q0, "rest": lin.rest, "z0": np.asarray(lin.z0, dtype=np.float64),
        "alpha": float(lin.alpha), "beta": float(lin.beta),
        "actuator_names": np.array(lin.actuator_names, dtype=object if path.suffix == ".mat" else str),
        "marker_names": np.array(lin.marker_names, dtype=object if path.suffix == ".mat" else str),
        "markers_q0": lin.markers_q0 if lin.markers_q0 is not None else np.zeros(0),
        "element": str(lin.element),
        "vertex_nodes": int(lin.vertex_nodes if lin.vertex_nodes is not None else lin.rest.shape[0]),
    }
    if lin.cells is not None:
        common["cells"] = np.asarray(lin.cells, dtype=np.int64)
    if path.suffix == ".mat":
        d = dict(common)
        for k in _SPARSE_KEYS:
            d[k] = sp.csc_matrix(getattr(lin, k))
        scipy.io.savemat(path, d, do_compression=True, oned_as="column")
    elif path.suffix == ".npz":
        d = dict(common)
        for k in _SPARSE_KEYS:
            A = sp.csr_matrix(getattr(lin, k))
            d[f"{k}_data"], d[f"{k}_indices"], d[f"{k}_indptr"] = A.data, A.indices, A.indptr
            d[f"{k}_shape"] = np.array(A.shape, dtype=np.int64)
        np.savez_compressed(path, **d)
    else:
        raise SoftjaxError(f"unknown linearization format {path.suffix!r}: use .mat or .npz")


def _names(x) -> list:
    arr = np.asarray(x).ravel()
    out = []
    for v in arr:
        while isinstance(v, np.ndarray):
            v = v.ravel()[0] if v.size else ""
        out.append(str(v).strip())
    return out


def load_linearization(path) -> Linearization:
    """Read a linearization written by ``softjax linearize`` (.mat or .npz)."""
    path = Path(path)
    if not path.is_file():
        raise SoftjaxError(f"linearization file not found: {path}")
    if path.suffix == ".mat":
        d = scipy.io.loadmat(path)
        mats = {k: sp.csr_matrix(d[k]) for k in _SPARSE_KEYS}
        scal = lambda k: float(np.asarray(d[k]).ravel()[0])  # noqa: E731
    elif path.suffix == ".npz":
        d = dict(np.load(path, allow_pickle=False))
        mats = {}
        for k in _SPARSE_KEYS:
            if f"{k}_data" in d:
                mats[k] = sp.csr_matrix(
                    (d[f"{k}_data"], d[f"{k}_indices"], d[f"{k}_indptr"]), shape=tuple(d[f"{k}_shape"])
                )
            elif k in d:
                mats[k] = sp.csr_matrix(d[k])
            else:
                raise SoftjaxError(f"{path}: missing key {k!r}")
        scal = lambda k: float(np.asarray(d[k]).ravel()[0])  # noqa: E731
    else:
        raise SoftjaxError(f"unknown linearization format {path.suffix!r}: use .mat or .npz")
    lin = Linearization(
        **mats,
        free_dofs=np.asarray(d["free_dofs"]).ravel().astype(np.int64),
        q0=np.asarray(d["q0"]), rest=np.asarray(d["rest"]), z0=np.asarray(d["z0"], dtype=np.float64).ravel(),
        alpha=scal("alpha"), beta=scal("beta"),
        actuator_names=_names(d["actuator_names"]), marker_names=_names(d["marker_names"]),
    )
    mq = np.asarray(d.get("markers_q0", np.zeros(0)), dtype=np.float64).ravel()
    lin.markers_q0 = mq if mq.size else None
    if "element" in d:
        lin.element = _names(d["element"])[0]
    if "vertex_nodes" in d:
        lin.vertex_nodes = int(np.asarray(d["vertex_nodes"]).ravel()[0])
    if "cells" in d:
        lin.cells = np.asarray(d["cells"], dtype=np.int64)
    return lin
