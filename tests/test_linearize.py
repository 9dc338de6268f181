"""Linearization (eq. 9): export keys and round trip, state-space operators, modal damping."""

import numpy as np
import pytest
import scipy.io

import softjax as sj

from conftest import box_mesh, hollow_cube

MAT = sj.Material(1e5, 0.45, 1070.0)


def cube_model():
    mesh = hollow_cube()
    model = sj.FEModel(mesh, fixed_nodes=mesh.group_nodes("bottom"), cavities={"c": "cavity"},
                       markers={"top": (0.02, 0.02, 0.04), "side": (0.04, 0.02, 0.02)})
    eq = sj.solve_equilibrium(model, MAT, np.array([5e3]), np.array([0, 0, -9.81]))
    return model, eq, sj.linearize(model, eq.u, np.array([5e3]), MAT, alpha=0.5, beta=0.002)


@pytest.mark.parametrize("suffix", [".mat", ".npz"])
def test_export_roundtrip(tmp_path, suffix):
    model, eq, lin = cube_model()
    p = tmp_path / f"lin{suffix}"
    lin.save(p)
    if suffix == ".mat":
        keys = set(scipy.io.loadmat(p))
    else:
        keys = {k.split("_data")[0] if k.endswith("_data") else k for k in np.load(p).files}
    for k in ["M", "K", "D", "H", "C", "free_dofs", "q0", "rest", "z0", "alpha", "beta",
              "actuator_names", "marker_names"]:
        assert k in keys
    back = sj.load_linearization(p)
    for k in ["M", "K", "D", "H", "C"]:
        assert abs(getattr(back, k) - getattr(lin, k)).max() == 0
    assert back.actuator_names == ["c"] and back.marker_names == ["top", "side"]
    np.testing.assert_array_equal(back.free_dofs, model.free_dofs)
    np.testing.assert_allclose(back.q0, model.deformed_points(eq.u))
    assert back.alpha == 0.5 and back.beta == 0.002 and back.z0.tolist() == [5e3]


def test_matrices_and_operators():
    model, eq, lin = cube_model()
    n = model.n
    assert lin.C.shape == (6, 2 * n) and lin.H.shape == (1, n)
    # C reads marker displacements: C @ (0, d) == marker(q0 + d) - marker(q0) for a linear field
    d = np.random.default_rng(0).standard_normal(n) * 1e-5
    y = lin.C @ np.concatenate([np.zeros(n), d])
    dm = np.asarray(model.marker_positions(eq.u + d) - model.marker_positions(eq.u)).reshape(-1)
    np.testing.assert_allclose(y, dm, atol=1e-15)
    np.testing.assert_allclose(lin.markers_q0, np.asarray(model.marker_positions(eq.u)).reshape(-1))
    # D = alpha M + beta K
    assert abs(lin.D - (0.5 * lin.M + 0.002 * lin.K)).max() < 1e-12 * abs(lin.K).max()
    # operators agree with the dense state space
    A, B = lin.operators()
    Ad, Bd, Cd = lin.dense_state_space()
    x = np.random.default_rng(1).standard_normal(2 * n)
    np.testing.assert_allclose(A @ x, Ad @ x, rtol=1e-8, atol=1e-8 * np.abs(Ad @ x).max())
    np.testing.assert_allclose(A.rmatvec(x), Ad.T @ x, rtol=1e-8, atol=1e-8 * np.abs(Ad.T @ x).max())
    np.testing.assert_allclose(B @ np.ones(1), Bd @ np.ones(1), rtol=1e-10)


def test_modal_damping_of_state_matrix():
    """Eigenvalues of A: lambda = -zeta w +- i w sqrt(1 - zeta^2), zeta = alpha/(2w) + beta w/2."""
    mesh = box_mesh(6, 3, 3)
    model = sj.FEModel(mesh, fixed_nodes=np.where(mesh.points[:, 0] < 1e-12)[0])
    lin = sj.linearize(model, model.zero(), None, MAT, alpha=2.0, beta=1e-4)
    f, _ = sj.lowest_modes(lin.K, lin.M, 4)
    A, _, _ = lin.dense_state_space()
    lam = np.linalg.eigvals(A)
    lam = lam[np.imag(lam) > 0]
    lam = lam[np.argsort(np.abs(lam))][:4]
    w = np.abs(lam)
    zeta = -np.real(lam) / w
    np.testing.assert_allclose(w / (2 * np.pi), f, rtol=1e-8)
    np.testing.assert_allclose(zeta, sj.modal_damping_ratios(f, 2.0, 1e-4), rtol=1e-8)


def test_sparse_modes_match_dense():
    mesh = box_mesh(21, 4, 4, size=(0.1, 0.015, 0.015))
    model = sj.FEModel(mesh, fixed_nodes=np.where(mesh.points[:, 0] < 1e-12)[0])
    K, M = model.stiffness(model.zero(), MAT), model.mass_matrix(MAT.density)
    assert model.n > 400
    f, v = sj.lowest_modes(K, M, 5)
    import scipy.linalg as sla

    w = sla.eigh(K.toarray(), M.toarray(), eigvals_only=True)[:5]
    np.testing.assert_allclose(f, np.sqrt(w) / (2 * np.pi), rtol=1e-8)
    np.testing.assert_allclose(v.T @ (M @ v), np.eye(5), atol=1e-8)
    # Euler-Bernoulli first bending mode; coarse P1 tets are stiff in bending (ratio > 1, bounded)
    a, L = 0.015, 0.1
    f_eb = 1.8751**2 / (2 * np.pi) * np.sqrt(MAT.young_modulus * a**4 / 12 / (MAT.density * a**2 * L**4))
    assert 1.0 < f[0] / f_eb < 1.7
