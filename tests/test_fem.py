"""FEM invariants and comparison with an independent implementation (scikit-fem)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla
from jax.test_util import check_grads

import softjax as sj
from softjax.io import element_stress

from conftest import box_mesh, hollow_cube

MAT = sj.Material(1e5, 0.45, 1070.0)


def test_patch_test_affine_deformation():
    """Affine x = F X: every element has exactly F, interior nodes carry zero force, exact Cauchy stress."""
    mesh = box_mesh(5, 4, 4, size=(0.04, 0.03, 0.03))
    model = sj.FEModel(mesh)
    Fa = np.array([[1.1, 0.05, 0.0], [0.02, 0.95, 0.03], [0.0, -0.04, 1.05]])
    X = mesh.points
    u = jnp.asarray(((X @ Fa.T) - X).reshape(-1))
    r = np.asarray(model.residual(u, MAT, jnp.zeros(0), jnp.zeros(3))).reshape(-1, 3)
    lo, hi = X.min(0), X.max(0)
    interior = np.all((X > lo + 1e-9) & (X < hi - 1e-9), axis=1)
    assert interior.sum() > 5
    scale = np.abs(r).max()
    assert np.abs(r[interior]).max() < 1e-10 * scale
    assert np.abs(r.sum(axis=0)).max() < 1e-10 * scale  # self-equilibrated
    F, J, sigma = element_stress(model, u, MAT)
    np.testing.assert_allclose(F, np.broadcast_to(Fa, F.shape), atol=1e-13)
    mu, lam = sj.lame(MAT.young_modulus, MAT.poisson_ratio)
    Jd = np.linalg.det(Fa)
    sig = mu / Jd * (Fa @ Fa.T - np.eye(3)) + lam * np.log(Jd) / Jd * np.eye(3)
    np.testing.assert_allclose(sigma, np.broadcast_to(sig, sigma.shape), rtol=1e-12, atol=1e-9)


def test_rigid_body_modes_and_symmetry():
    mesh = box_mesh(4, 3, 3, size=(0.03, 0.02, 0.02))
    model = sj.FEModel(mesh)
    K = model.stiffness(model.zero(), MAT).toarray()
    assert np.abs(K - K.T).max() <= 1e-12 * np.abs(K).max()
    w = np.linalg.eigvalsh(K)
    wmax = w.max()
    assert np.all(np.abs(w[:6]) < 1e-10 * wmax)
    assert w[6] > 1e-4 * wmax
    # energy invariant under a finite rigid rotation
    R = sla.expm(np.array([[0, -0.3, 0.2], [0.3, 0, -0.1], [-0.2, 0.1, 0]]))
    u = jnp.asarray((mesh.points @ R.T + 0.01 - mesh.points).reshape(-1))
    assert abs(float(model.internal_energy(u, MAT))) < 1e-14


def test_stiffness_and_mass_match_scikit_fem():
    skfem = pytest.importorskip("skfem")
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    mesh = box_mesh(6, 3, 4, size=(0.05, 0.01, 0.015))
    model = sj.FEModel(mesh)
    K = model.stiffness(model.zero(), MAT).toarray()
    M = model.mass_matrix(MAT.density).toarray()
    smesh = skfem.MeshTet(mesh.points.T, mesh.tets.T)
    basis = skfem.Basis(smesh, skfem.ElementVector(skfem.ElementTetP1()), intorder=2)
    Ks = skfem.asm(linear_elasticity(*lame_parameters(MAT.young_modulus, MAT.poisson_ratio)), basis).toarray()

    @skfem.BilinearForm
    def mass(u, v, w):
        return MAT.density * skfem.helpers.dot(u, v)

    Ms = skfem.asm(mass, basis).toarray()
    perm = basis.nodal_dofs.T.reshape(-1)  # our node-major DOF k -> scikit-fem DOF
    Ks, Ms = Ks[np.ix_(perm, perm)], Ms[np.ix_(perm, perm)]
    assert np.linalg.norm(K - Ks) / np.linalg.norm(Ks) < 1e-10
    assert np.linalg.norm(M - Ms) / np.linalg.norm(Ms) < 1e-10


def test_gravity_force_equals_weight():
    mesh = box_mesh(5, 3, 3)
    model = sj.FEModel(mesh)
    g = jnp.asarray([0.0, 0.0, -9.81])
    f = np.asarray(model.gravity_force(MAT, g)).reshape(-1, 3).sum(axis=0)
    W = MAT.density * 0.1 * 0.01 * 0.01 * 9.81
    np.testing.assert_allclose(f, [0, 0, -W], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(model.total_mass(MAT.density), W / 9.81, rtol=1e-12)
    # lumped mass has the same total
    lumped = sj.FEModel(mesh, mass="lumped").mass_matrix(MAT.density)
    np.testing.assert_allclose(lumped.sum() / 3, W / 9.81, rtol=1e-12)


def test_cavity_volume_orientation_and_H_by_finite_differences():
    mesh = hollow_cube()
    fixed = mesh.group_nodes("bottom")
    model = sj.FEModel(mesh, fixed_nodes=fixed, cavities={"c": "cavity"})
    V0 = float(model.cavity_volumes(model.zero())[0])
    np.testing.assert_allclose(V0, 0.02**3, rtol=1e-12)  # orientation computed, file's reversed
    rng = np.random.default_rng(0)
    u = jnp.asarray(1e-4 * rng.standard_normal(model.n))
    H = model.H(u)[0]
    h = 1e-7
    idx = np.where(np.abs(H) > 0)[0][:25]
    for i in idx:
        e = jnp.zeros(model.n).at[i].set(h)
        fd = (float(model.cavity_volumes(u + e)[0]) - float(model.cavity_volumes(u - e)[0])) / (2 * h)
        assert abs(fd - H[i]) <= 1e-7 * np.abs(H).max()
    # pressure pushes the walls out of the cavity: the inflated cavity grows
    res = sj.solve_equilibrium(model, MAT, np.array([5e3]), np.zeros(3))
    assert float(model.cavity_volumes(res.u)[0]) > V0


def test_pressure_load_stiffness_is_hessian_of_potential():
    """K (assembled, with -z d2V/dq2) equals the Jacobian of the residual by finite differences."""
    mesh = hollow_cube()
    model = sj.FEModel(mesh, fixed_nodes=mesh.group_nodes("bottom"), cavities={"c": "cavity"})
    z = jnp.asarray([2e4])
    rng = np.random.default_rng(1)
    u = jnp.asarray(2e-4 * rng.standard_normal(model.n))
    g = jnp.zeros(3)
    K = model.stiffness(u, MAT, z)
    v = jnp.asarray(rng.standard_normal(model.n))
    h = 1e-7
    fd = (model.residual(u + h * v, MAT, z, g) - model.residual(u - h * v, MAT, z, g)) / (2 * h)
    np.testing.assert_allclose(K @ np.asarray(v), np.asarray(fd), rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    Kz = model.stiffness(u, MAT, jnp.zeros(1))
    assert np.abs((K - Kz).toarray()).max() > 0  # pressure stiffness is present
    assert np.abs((K - K.T).toarray()).max() <= 1e-12 * np.abs(K.toarray()).max()


def test_energy_gradient_consistency():
    mesh = box_mesh(4, 3, 3)
    model = sj.FEModel(mesh, fixed_nodes=np.where(mesh.points[:, 0] < 1e-12)[0])
    rng = np.random.default_rng(2)
    u = jnp.asarray(1e-4 * rng.standard_normal(model.n))
    z, g = jnp.zeros(0), jnp.asarray([0.0, 0.0, -9.81])
    check_grads(lambda uu: model.energy(uu, MAT, z, g), (u,), order=1, modes=("rev",), eps=1e-8, atol=1e-7, rtol=1e-6)


def test_stiffness_gradient_wrt_young_modulus():
    mesh = box_mesh(4, 3, 3)
    model = sj.FEModel(mesh, fixed_nodes=np.where(mesh.points[:, 0] < 1e-12)[0])
    rng = np.random.default_rng(3)
    u = jnp.asarray(1e-3 * rng.standard_normal(model.n))
    v = jnp.asarray(rng.standard_normal(model.pattern.nnz))

    def f(e, nu):  # E = 1e5 * e
        return jnp.dot(v, model.tangent_values(u, sj.Material(1e5 * e, nu, 1070.0), jnp.zeros(0))) * 1e-5

    check_grads(f, (1.0, 0.45), order=1, modes=("rev", "fwd"), eps=1e-5)


def test_cavity_gain_scales_the_pressure_load_consistently():
    """cavity_gains (TOML pressure_gain): H, the pressure energy and the pressure-load stiffness all scale by the
    gain (the same as the pressure times the gain), and K stays the derivative of the residual."""
    mesh = hollow_cube()
    fixed = mesh.group_nodes("bottom")
    one = sj.FEModel(mesh, fixed_nodes=fixed, cavities={"c": "cavity"})
    two = sj.FEModel(mesh, fixed_nodes=fixed, cavities={"c": "cavity"}, cavity_gains=[2.0])
    mat = sj.Material(1e5, 0.45, 1070.0)
    rng = np.random.default_rng(1)
    u = 1e-4 * rng.standard_normal(one.n)
    g = np.zeros(3)
    np.testing.assert_allclose(np.asarray(two.actuation_matrix(u)), 2 * np.asarray(one.actuation_matrix(u)))
    np.testing.assert_allclose(np.asarray(two.residual(u, mat, np.array([5e3]), g)),
                               np.asarray(one.residual(u, mat, np.array([10e3]), g)), rtol=1e-12, atol=1e-12)
    K2 = two.stiffness(u, mat, np.array([5e3]))
    K1 = one.stiffness(u, mat, np.array([10e3]))
    assert abs(K2 - K1).max() <= 1e-9 * abs(K1).max()
    with pytest.raises(ValueError, match="cavity_gains"):
        sj.FEModel(mesh, fixed_nodes=fixed, cavities={"c": "cavity"}, cavity_gains=[0.0])


def test_vectorized_element_kernels_match_the_one_element_form():
    """P1's structure-of-arrays energies and Hessians (all elements at once) equal the one-element reference form
    (matrices, ``jax.hessian``; P2's kernel) at a large random deformation, and an inverted element gets +inf
    energy and zero force in both."""
    from softjax.fem import _element_energies, _element_energy, _element_hessians

    model = sj.FEModel(box_mesh(3, 2, 2, size=(0.03, 0.02, 0.02)))
    rng = np.random.default_rng(5)
    u = jnp.asarray(2e-3 * rng.standard_normal(model.n))
    cells = model.mesh.element_nodes
    dofs = (3 * cells[:, :, None] + np.arange(3)).reshape(len(cells), -1)
    xe = model.positions_flat(u)[jnp.asarray(dofs)]
    xe = xe.at[0].set(xe[0].reshape(-1, 3)[jnp.asarray([1, 0] + list(range(2, cells.shape[1])))].reshape(-1))
    grads, wdet = jnp.asarray(model.shape_gradients), jnp.asarray(model.quadrature_weights)
    gT, wT = jnp.transpose(grads, (1, 2, 3, 0)), wdet.T
    mu, lam = sj.lame(MAT.young_modulus, MAT.poisson_ratio)
    ref = jax.vmap(_element_energy, in_axes=(0, 0, 0, None, None))(xe, grads, wdet, mu, lam)
    got = _element_energies(xe.T, gT, wT, mu, lam)
    assert np.isinf(ref[0]) and np.isinf(got[0])  # the first element swapped two nodes: inverted
    np.testing.assert_allclose(got[1:], ref[1:], rtol=1e-12)
    f_ref = jax.vmap(jax.grad(_element_energy), in_axes=(0, 0, 0, None, None))(xe, grads, wdet, mu, lam)
    f_got = jax.grad(lambda x: jnp.sum(_element_energies(x, gT, wT, mu, lam)[1:]))(xe.T).T
    np.testing.assert_allclose(f_got[1:], f_ref[1:], rtol=1e-10, atol=1e-12 * float(jnp.abs(f_ref[1:]).max()))
    assert not np.any(jax.grad(lambda x: _element_energies(x, gT, wT, mu, lam)[0])(xe.T))  # where's branch: 0
    h_ref = jax.vmap(jax.hessian(_element_energy), in_axes=(0, 0, 0, None, None))(xe, grads, wdet, mu, lam)
    h_got = _element_hessians(xe.T, gT, wT, mu, lam)
    scale = float(jnp.abs(h_ref[1:]).max())
    np.testing.assert_allclose(h_got[1:], h_ref[1:], rtol=1e-9, atol=1e-12 * scale)
    assert np.array_equal(h_got, np.swapaxes(h_got, 1, 2))  # symmetric to the bit


def test_large_captured_mesh_arrays_warn_without_arguments_hoisting(monkeypatch):
    """``captured_bytes`` counts the device arrays the kernels close over (at least the element DOFs, gradients and
    scatter indices); a model above the threshold warns only when JAX would copy them into each program."""
    import warnings

    from softjax import fem

    mesh = hollow_cube()
    fixed = mesh.group_nodes("bottom")
    model = sj.FEModel(mesh, fixed_nodes=fixed, cavities={"c": "cavity"})
    least = model.shape_gradients.nbytes + 4 * (model.pattern.tet_scatter.size + model.pattern.tri_scatter.size)
    assert model.captured_bytes >= least
    monkeypatch.setattr(fem, "_CAPTURED_WARN_BYTES", 0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # hoisting on (the suite imports softjax first): no warning
        sj.FEModel(mesh, fixed_nodes=fixed, cavities={"c": "cavity"})
    monkeypatch.setattr(fem, "_hoists_constants", lambda: False)
    with pytest.warns(RuntimeWarning, match="JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=true"):
        sj.FEModel(mesh, fixed_nodes=fixed, cavities={"c": "cavity"})
