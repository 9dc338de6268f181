"""Equilibrium: agreement with scikit-fem, differentiability, indefinite-tangent fallback."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
from jax.test_util import check_grads

import softjax as sj
from softjax.linalg import NotPositiveDefinite, SparseSolver

from conftest import ROOT, box_mesh, hollow_cube

sys.path.insert(0, str(ROOT / "bench"))

MAT = sj.Material(1e5, 0.45, 1070.0)
G = np.array([0.0, 0.0, -9.81])


def cantilever(nx=21, ny=3, nz=3):
    mesh = box_mesh(nx, ny, nz)
    fixed = np.where(mesh.points[:, 0] < 1e-12)[0]
    return mesh, fixed, sj.FEModel(mesh, fixed_nodes=fixed)


def test_neo_hookean_cantilever_matches_scikit_fem():
    pytest.importorskip("skfem")
    from skfem_reference import solve_cantilever_skfem

    mesh, fixed, model = cantilever()
    res = sj.solve_equilibrium(model, MAT, None, G, rtol=1e-11)
    assert res.converged
    U = model.deformed_points(res.u) - mesh.points
    Us, its, _ = solve_cantilever_skfem(mesh.points, mesh.tets, fixed, *MAT, G, load_steps=4, rtol=1e-10)
    tip = mesh.points[:, 0] > 0.1 - 1e-9
    tip_z, tip_zs = U[tip, 2].mean(), Us[tip, 2].mean()
    assert tip_z < -0.01  # large deflection, truly nonlinear
    assert abs(tip_z - tip_zs) <= 1e-6 * abs(tip_zs)
    assert np.abs(U - Us).max() <= 1e-6 * np.abs(Us).max()


def test_equilibrium_gradient_check():
    """q0(E, nu, rho, z) by the implicit function theorem vs finite differences."""
    mesh = hollow_cube()
    model = sj.FEModel(mesh, fixed_nodes=mesh.group_nodes("bottom"), cavities={"c": "cavity"})
    u0 = sj.equilibrium_function(model, rtol=1e-12)
    w = jnp.asarray(np.random.default_rng(0).standard_normal(model.n))

    def f(e, nu, rho_k, zk):  # scaled parameters: E = 1e5 e, rho = 1e3 rho_k, z = 1e3 zk
        u = u0(sj.Material(1e5 * e, nu, 1e3 * rho_k), jnp.atleast_1d(1e3 * zk), jnp.asarray(G))
        return 1e3 * jnp.dot(w, u)

    check_grads(f, (1.0, 0.4, 1.07, 3.0), order=1, modes=("rev",), eps=1e-4, rtol=2e-4, atol=1e-7)
    # also under jit
    g1 = jax.grad(f)(1.0, 0.4, 1.07, 3.0)
    g2 = jax.jit(jax.grad(f))(1.0, 0.4, 1.07, 3.0)
    np.testing.assert_allclose(g1, g2, rtol=1e-9)


def test_stiffness_at_equilibrium_gradient_wrt_E():
    """d/dE of v^T K(q0(E), E) v passes through the equilibrium's custom VJP."""
    mesh, fixed, model = cantilever(9, 3, 3)
    u0 = sj.equilibrium_function(model, rtol=1e-12)
    v = jnp.asarray(np.random.default_rng(1).standard_normal(model.pattern.nnz))

    def f(e):
        mat = sj.Material(1e5 * e, 0.45, 1070.0)
        u = u0(mat, jnp.zeros(0), jnp.asarray(G))
        return 1e-5 * jnp.dot(v, model.tangent_values(u, mat, jnp.zeros(0)))

    check_grads(f, (1.0,), order=1, modes=("rev",), eps=1e-4, rtol=1e-4)


def test_factorization_falls_back_to_lu_on_indefinite_matrix():
    A = sp.csr_matrix(np.array([[2.0, 1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 0.0, 3.0]]))
    s = SparseSolver()
    if s.method == "cholmod":
        with pytest.raises(NotPositiveDefinite):
            s.factorize(A, positive_definite=True)
    f = s.factorize(A)
    assert f.method == "superlu"
    np.testing.assert_allclose(A @ f.solve(np.ones(3)), np.ones(3))


def test_factor_registry_is_bounded_by_memory_and_recomputes_evicted_factorizations():
    """The host-side factorization cache keeps 16 factorizations (128 value arrays) of a small model, and fewer of
    a large one (bounded by bytes); an evicted factorization is recomputed from its kept values, an expired token
    fails loudly."""
    from softjax.errors import SoftjaxError
    from softjax.linalg._callbacks import FactorRegistry

    _, _, model = cantilever(6, 3, 3)
    K0 = np.asarray(model.tangent_values(jnp.zeros(model.n), MAT, jnp.zeros(model.m)))
    big = FactorRegistry(model.pattern)
    assert (big.capacity, big.data_capacity) == (16, 128)
    vb = 8 * model.pattern.nnz
    reg = FactorRegistry(model.pattern, memory=4 * vb)  # room for 4 value arrays, less than one factorization
    assert (reg.capacity, reg.data_capacity) == (2, 4)
    toks = [int(reg.factorize(K0 * (1.0 + k))) for k in range(5)]
    assert len(reg._factors) == 2 and len(reg._data) == 4 and reg.factorizations == 5
    b = np.linspace(1.0, 2.0, model.n)
    x = reg.solve(toks[1], b)  # evicted factorization, kept values: recomputed
    assert reg.factorizations == 6 and len(reg._factors) == 2
    np.testing.assert_allclose(model.pattern.symmetric_csc(K0 * 2.0) @ x, b, rtol=1e-8)
    with pytest.raises(SoftjaxError, match="unknown or expired"):
        reg.solve(toks[0], b)


def test_newton_survives_indefinite_tangent():
    """A start far from equilibrium (compressed column) has an indefinite tangent: Newton must not fail."""
    mesh, fixed, model = cantilever(11, 3, 3)
    X = mesh.points
    # strongly compressed start (axial 50 %, with a kink): many indefinite element Hessians
    u_start = np.zeros_like(X)
    u_start[:, 0] = -0.5 * X[:, 0]
    u_start[:, 2] = 0.004 * np.sin(np.pi * X[:, 0] / 0.1)
    u_start = u_start.reshape(-1)[model.free_dofs]
    K = model.stiffness(u_start, MAT)
    assert np.linalg.eigvalsh(K.toarray()).min() < 0  # the tangent really is indefinite
    res = sj.solve_equilibrium(model, MAT, None, G, u0=u_start, rtol=1e-10)
    assert res.converged
    ref = sj.solve_equilibrium(model, MAT, None, G, rtol=1e-10)
    np.testing.assert_allclose(res.u, ref.u, atol=1e-8)
    assert res.solver_methods.get("projected", 0) + res.solver_methods.get("superlu", 0) > 0


def test_non_converging_newton_raises_clear_error():
    mesh, fixed, model = cantilever(11, 3, 3)
    with pytest.raises(sj.ConvergenceError, match="did not converge") as ei:
        sj.solve_equilibrium(model, MAT, None, 200 * G, max_iter=2, min_load_increment=0.25)
    assert ei.value.result is not None and not ei.value.result.converged


def test_extreme_pressure_reports_failure_without_nan():
    """Pressure far beyond what the walls can take: a clear error, the last good state kept (no NaN)."""
    mesh = hollow_cube()
    model = sj.FEModel(mesh, fixed_nodes=mesh.group_nodes("bottom"), cavities={"c": "cavity"})
    with pytest.raises(sj.ConvergenceError) as ei:
        sj.solve_equilibrium(model, MAT, np.array([1e9]), np.zeros(3), max_iter=8, min_load_increment=1e-3)
    res = ei.value.result
    assert np.all(np.isfinite(res.u)) and 0 <= res.load_factor < 1
    assert np.min(np.asarray(model.element_jacobians(res.u))) > 0
    assert "load factor" in str(ei.value)


def test_superlu_path_gives_the_same_equilibrium():
    mesh, fixed, model = cantilever(11, 3, 3)
    a = sj.solve_equilibrium(model, MAT, None, G, solver="superlu")
    b = sj.solve_equilibrium(model, MAT, None, G)
    assert a.converged and set(a.solver_methods) <= {"superlu", "projected"}
    np.testing.assert_allclose(a.u, b.u, atol=1e-9 * np.abs(b.u).max())
