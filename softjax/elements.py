"""Tetrahedral Lagrange elements (P1: 4 nodes, P2: 10 nodes) and the quadrature rules they are integrated with.

An element is a strategy object used by :class:`~softjax.fem.FEModel`: shape functions and their gradients in
barycentric coordinates, the rule that integrates the energy, the mass and the gravity load, and the matching
surface element (3- or 6-node triangles) and rule for the cavity volumes (divergence theorem).

Node order (VTK, = meshio's ``tetra10``/``triangle6``): corners 0-3, then the edge nodes of (0,1), (1,2), (2,0),
(0,3), (1,3), (2,3); for triangles corners 0-2, then (0,1), (1,2), (2,0).

Quadrature degrees (straight-sided elements; integrands for curved P2 elements are rational and the same rules
are used):

- P1: energy, gravity 1 point (the integrands are constant / linear); mass exact (degree 2).
- P2: energy 4 points, degree 2 (the small-strain stiffness grad N . grad N is degree 2, so K at rest is exact;
  the neo-Hookean energy is not polynomial: that one degree more changes nothing measurable is tested);
  gravity degree 2 (exact); mass degree 4 (exact, 27-point conical product). Cavity volume: 6-node triangles
  with a degree-4 rule (x . (x_xi x x_eta) is degree 4: exact for the quadratic surface).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
from scipy.special import roots_jacobi

__all__ = ["TetElement", "P1", "P2", "ELEMENTS", "element", "tet_rule", "triangle_rule"]


# ---------------------------------------------------------------- quadrature rules (barycentric points, weights sum 1)
@functools.lru_cache(maxsize=None)
def _conical_tet(n: int):
    """Stroud conical product rule on the unit tet with n^3 points (exact to degree 2n - 1), positive weights."""
    x0, w0 = roots_jacobi(n, 2.0, 0.0)
    x1, w1 = roots_jacobi(n, 1.0, 0.0)
    x2, w2 = roots_jacobi(n, 0.0, 0.0)
    a, b, c = (x0 + 1) / 2, (x1 + 1) / 2, (x2 + 1) / 2
    wa, wb, wc = w0 / 8, w1 / 4, w2 / 2
    pts, wts = [], []
    for i in range(n):
        for j in range(n):
            for k in range(n):
                xi = a[i]
                eta = b[j] * (1 - a[i])
                zeta = c[k] * (1 - a[i]) * (1 - b[j])
                pts.append((xi, eta, zeta))
                wts.append(wa[i] * wb[j] * wc[k])
    p = np.asarray(pts)
    w = np.asarray(wts)
    return _bary(p), w / w.sum()


@functools.lru_cache(maxsize=None)
def _conical_triangle(n: int):
    """Collapsed Gauss-Jacobi rule on the unit triangle with n^2 points (exact to degree 2n - 1)."""
    x0, w0 = roots_jacobi(n, 1.0, 0.0)
    x1, w1 = roots_jacobi(n, 0.0, 0.0)
    a, b = (x0 + 1) / 2, (x1 + 1) / 2
    pts = [(a[i], b[j] * (1 - a[i])) for i in range(n) for j in range(n)]
    w = np.asarray([w0[i] * w1[j] for i in range(n) for j in range(n)])
    p = np.asarray(pts)
    return np.column_stack([1 - p.sum(1), p]), w / w.sum()


def _bary(p):
    return np.column_stack([1 - p.sum(1), p])


def tet_rule(degree: int):
    """(points (Q, 4) barycentric, weights (Q,) summing to 1) exact for polynomials of ``degree`` on a tet."""
    if degree <= 1:
        return np.full((1, 4), 0.25), np.ones(1)
    if degree == 2:  # the classical 4-point rule
        a, b = 0.5854101966249685, 0.1381966011250105
        return np.array([[a, b, b, b], [b, a, b, b], [b, b, a, b], [b, b, b, a]]), np.full(4, 0.25)
    return _conical_tet((degree + 2) // 2)


def triangle_rule(degree: int):
    """(points (Q, 3) barycentric, weights (Q,) summing to 1) exact for polynomials of ``degree`` on a triangle."""
    if degree <= 1:
        return np.full((1, 3), 1.0 / 3.0), np.ones(1)
    return _conical_triangle((degree + 2) // 2)


# ---------------------------------------------------------------- elements
# reference derivatives of the barycentrics (lambda_0 = 1 - xi - eta - zeta) with respect to (xi, eta, zeta)
_DL_TET = np.array([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
_DL_TRI = np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]])
TET_EDGES = np.array([[0, 1], [1, 2], [2, 0], [0, 3], [1, 3], [2, 3]])
TRI_EDGES = np.array([[0, 1], [1, 2], [2, 0]])


def _lagrange(lam, order, edges):
    """Values (Q, nen) of the P1/P2 Lagrange basis at barycentric points lam (Q, d+1)."""
    if order == 1:
        return lam.copy()
    corner = lam * (2 * lam - 1)
    edge = 4 * lam[:, edges[:, 0]] * lam[:, edges[:, 1]]
    return np.concatenate([corner, edge], axis=1)


def _lagrange_grad(lam, order, edges, dl):
    """Reference gradients (Q, nen, dim) of the basis at barycentric points lam."""
    q = lam.shape[0]
    if order == 1:
        return np.broadcast_to(dl, (q,) + dl.shape).copy()
    corner = (4 * lam - 1)[:, :, None] * dl[None]
    i, j = edges[:, 0], edges[:, 1]
    edge = 4 * (lam[:, j, None] * dl[None, i] + lam[:, i, None] * dl[None, j])
    return np.concatenate([corner, edge], axis=1)


@dataclasses.dataclass(frozen=True)
class TetElement:
    """A Lagrange tetrahedron of polynomial ``order`` (1 or 2) and its quadrature degrees."""

    name: str
    order: int
    energy_degree: int  # quadrature degree of the energy (and internal force, K)
    mass_degree: int
    load_degree: int
    surface_degree: int  # cavity volume rule on the surface triangles

    @property
    def nodes(self) -> int:
        return 4 if self.order == 1 else 10

    @property
    def surface_nodes(self) -> int:
        return 3 if self.order == 1 else 6

    def shape(self, lam):
        """N (Q, nodes) at barycentric points lam (Q, 4)."""
        return _lagrange(np.atleast_2d(lam), self.order, TET_EDGES)

    def shape_grad(self, lam):
        """dN/d(xi, eta, zeta) (Q, nodes, 3) at barycentric points lam (Q, 4)."""
        return _lagrange_grad(np.atleast_2d(lam), self.order, TET_EDGES, _DL_TET)

    def surface_shape(self, lam):
        """Triangle basis (Q, surface_nodes) at barycentric points lam (Q, 3)."""
        return _lagrange(np.atleast_2d(lam), self.order, TRI_EDGES)

    def surface_shape_grad(self, lam):
        """Triangle basis derivatives d/d(xi, eta) (Q, surface_nodes, 2)."""
        return _lagrange_grad(np.atleast_2d(lam), self.order, TRI_EDGES, _DL_TRI)

    def geometry(self, X_e, degree: int | None = None):
        """Per element and quadrature point: physical gradients dN/dX (E, Q, nodes, 3), weights w |J| (E, Q) in m^3,
        and det J of the reference map (E, Q). ``X_e`` (E, nodes, 3) are the rest positions of the element nodes."""
        lam, w = tet_rule(self.energy_degree if degree is None else degree)
        dN = self.shape_grad(lam)  # (Q, a, 3)
        Jr = np.einsum("eai,qaj->eqij", X_e, dN)  # dX/dxi
        det = np.linalg.det(Jr)
        with np.errstate(divide="ignore", invalid="ignore"):
            Jinv = np.linalg.inv(np.where(np.abs(det)[..., None, None] > 0, Jr, np.eye(3)))
        grads = np.einsum("qak,eqkj->eqaj", dN, Jinv)
        return grads, w[None, :] * det / 6.0, det

    def mass_blocks(self, X_e):
        """Scalar consistent mass blocks int N_a N_b dV (E, nodes, nodes) in m^3 (times density and I3 later)."""
        lam, w = tet_rule(self.mass_degree)
        N = self.shape(lam)
        dN = self.shape_grad(lam)
        det = np.linalg.det(np.einsum("eai,qaj->eqij", X_e, dN))
        return np.einsum("q,eq,qa,qb->eab", w / 6.0, det, N, N)

    def load_shares(self, X_e):
        """int N_a dV (E, nodes) in m^3: consistent body-force shares (negative at P2 corners, by design)."""
        lam, w = tet_rule(self.load_degree)
        N = self.shape(lam)
        dN = self.shape_grad(lam)
        det = np.linalg.det(np.einsum("eai,qaj->eqij", X_e, dN))
        return np.einsum("q,eq,qa->ea", w / 6.0, det, N)

    def interpolation_weights(self, X_e, lam0, *, iterations: int = 20):
        """Shape-function weights (nodes,) of the point with linear barycentrics lam0 in an element with nodes X_e.

        For a curved (isoparametric) element the point's reference coordinates are refined by Newton on x(xi) = p,
        starting from the straight-element guess; for straight elements the guess is already exact.
        """
        p = lam0 @ X_e[:4]
        lam = np.asarray(lam0, dtype=np.float64).copy()
        if self.order > 1:
            for _ in range(iterations):
                x = self.shape(lam)[0] @ X_e
                r = p - x
                if np.linalg.norm(r) <= 1e-14 * (1.0 + np.linalg.norm(p)):
                    break
                J = np.einsum("ai,aj->ij", X_e, self.shape_grad(lam)[0])
                d = np.linalg.solve(J, r)
                lam = lam + np.concatenate([[-d.sum()], d])
        return self.shape(lam)[0]


P1 = TetElement("P1", 1, energy_degree=1, mass_degree=2, load_degree=1, surface_degree=1)
P2 = TetElement("P2", 2, energy_degree=2, mass_degree=4, load_degree=2, surface_degree=4)
ELEMENTS = {"P1": P1, "P2": P2}


def element(spec) -> TetElement:
    """The element named ``spec`` ("P1" or "P2"), or ``spec`` itself if it is a :class:`TetElement`."""
    if isinstance(spec, TetElement):
        return spec
    try:
        return ELEMENTS[spec]
    except (KeyError, TypeError):
        raise ValueError(f"element must be one of {sorted(ELEMENTS)} or a TetElement, got {spec!r}") from None
