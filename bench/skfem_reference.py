"""Independent reference: compressible neo-Hookean cantilever solved with scikit-fem (hand-written forms).

Psi = mu/2 (I1 - 3) - mu ln J + lam/2 (ln J)^2,  P = mu (F - F^-T) + lam ln J F^-T,
dP[dF] = mu dF + (mu - lam ln J) F^-T dF^T F^-T + lam tr(F^-1 dF) F^-T.
Used by tests (small mesh) and bench/bench_core.py (12k tets, side by side with softjax).
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse.linalg as spla


def solve_cantilever_skfem(points, tets, fixed_nodes, E, nu, rho, g, *, load_steps=10, rtol=1e-10, max_iter=30,
                           element="P1", quadrature=None):
    """Returns (u (N,3), newton iterations, seconds). Same convergence test as softjax: ||r|| <= rtol ||f_ext||.

    ``element="P2"``: scikit-fem's ElementTetP2 on the same vertex mesh; u then has one row per vertex, then one per
    edge of ``skfem.MeshTet(points.T, tets.T).edges`` (columns: vertex pairs), and ``fixed_nodes`` (vertices) also
    fixes the edges between two fixed vertices. ``quadrature``: (points (3, Q) on the reference tet, weights (Q,)
    summing to 1/6), default the lowest order exact for the element's stiffness."""
    import skfem
    from skfem.helpers import ddot, dot, grad

    t0 = time.perf_counter()
    mesh = skfem.MeshTet(np.asarray(points).T, np.asarray(tets).T)
    elem = {"P1": skfem.ElementTetP1, "P2": skfem.ElementTetP2}[element]()
    if quadrature is not None:
        basis = skfem.Basis(mesh, skfem.ElementVector(elem), quadrature=quadrature)
    else:
        basis = skfem.Basis(mesh, skfem.ElementVector(elem), intorder=1 if element == "P1" else 2)
    mu = E / (2 * (1 + nu))
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    I = np.eye(3)[:, :, None, None]

    def kin(w):
        F = I + grad(w["prev"])
        Fm = np.moveaxis(F, (0, 1), (-2, -1))
        Finv = np.moveaxis(np.linalg.inv(Fm), (-2, -1), (0, 1))
        J = np.linalg.det(Fm)
        FinvT = np.einsum("ij...->ji...", Finv)
        return F, Finv, FinvT, J

    @skfem.LinearForm
    def internal(v, w):
        F, Finv, FinvT, J = kin(w)
        P = mu * (F - FinvT) + lam * np.log(J) * FinvT
        return ddot(P, grad(v))

    gvec = np.asarray(g, dtype=float)[:, None, None]

    @skfem.LinearForm
    def weight(v, w):
        return rho * dot(gvec * np.ones_like(v[0]), v)

    @skfem.BilinearForm
    def tangent(du, v, w):
        F, Finv, FinvT, J = kin(w)
        dF = grad(du)
        dFT = np.einsum("ij...->ji...", dF)
        t1 = np.einsum("ik...,kl...,lj...->ij...", FinvT, dFT, FinvT)
        tr = np.einsum("ik...,ki...->...", Finv, dF)
        dP = mu * dF + (mu - lam * np.log(J)) * t1 + lam * tr * FinvT
        return ddot(dP, grad(v))

    fixed = basis.nodal_dofs[:, np.asarray(fixed_nodes)].ravel()
    if element == "P2":
        on = np.isin(mesh.edges, np.asarray(fixed_nodes)).all(axis=0)
        fixed = np.concatenate([fixed, basis.edge_dofs[:, on].ravel()])
    free = np.setdiff1d(np.arange(basis.N), fixed)
    u = np.zeros(basis.N)
    fg = skfem.asm(weight, basis)
    its = 0
    for step in range(1, load_steps + 1):
        lf = step / load_steps
        last = np.inf
        for _ in range(max_iter):
            prev = basis.interpolate(u)
            r = skfem.asm(internal, basis, prev=prev) - lf * fg
            rel = np.linalg.norm(r[free]) / np.linalg.norm(lf * fg[free])
            # same test as softjax: rtol, or the round-off floor (within 1e3 rtol, no longer halving)
            if rel <= rtol or (rel <= 1e3 * rtol and rel > 0.5 * last):
                break
            last = rel
            K = skfem.asm(tangent, basis, prev=prev)
            du = spla.spsolve(K[free][:, free].tocsc(), -r[free])
            u[free] += du
            its += 1
        else:
            raise RuntimeError("scikit-fem reference Newton did not converge")
    U = u[basis.nodal_dofs.T]  # (N, 3)
    if element == "P2":
        U = np.vstack([U, u[basis.edge_dofs.T]])
    return U, its, time.perf_counter() - t0
