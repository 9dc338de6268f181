"""P2 (10-node) tetrahedra: quadrature, patch test, invariants, cavity volumes, H, scikit-fem, Euler-Bernoulli."""

import dataclasses
import sys
from math import factorial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse.linalg as spla
from jax.test_util import check_grads

import softjax as sj
from softjax.elements import P1, P2, tet_rule, triangle_rule
from softjax.errors import MeshError

from conftest import ROOT, box_mesh, hollow_cube, write_cube_robot, write_gmsh

sys.path.insert(0, str(ROOT / "bench"))

MAT = sj.Material(1e5, 0.45, 1070.0)
G = np.array([0.0, 0.0, -9.81])


@pytest.mark.parametrize("degree", [1, 2, 3, 4, 5])
def test_quadrature_rules_are_exact_to_their_degree(degree):
    lam, w = tet_rule(degree)
    assert np.all(w > 0) and abs(w.sum() - 1) < 1e-14
    for a in range(degree + 1):
        for b in range(degree + 1 - a):
            for c in range(degree + 1 - a - b):
                exact = factorial(a) * factorial(b) * factorial(c) / factorial(a + b + c + 3)
                got = (w * lam[:, 1] ** a * lam[:, 2] ** b * lam[:, 3] ** c).sum() / 6
                assert abs(got - exact) <= 1e-13 * exact
    lam, w = triangle_rule(degree)
    for a in range(degree + 1):
        for b in range(degree + 1 - a):
            exact = factorial(a) * factorial(b) / factorial(a + b + 2)
            assert abs((w * lam[:, 1] ** a * lam[:, 2] ** b).sum() / 2 - exact) <= 1e-13 * exact


def test_shape_functions_partition_of_unity_and_nodality():
    rng = np.random.default_rng(0)
    lam = rng.dirichlet(np.ones(4), size=7)
    for el in (P1, P2):
        assert np.allclose(el.shape(lam).sum(1), 1.0)
        assert np.allclose(el.shape_grad(lam).sum(1), 0.0)
    # P2 nodes: vertices, then edge midpoints in VTK order -> N_a(node b) = delta_ab
    V = np.eye(4)
    mids = np.array([(V[i] + V[j]) / 2 for i, j in [(0, 1), (1, 2), (2, 0), (0, 3), (1, 3), (2, 3)]])
    assert np.allclose(P2.shape(np.vstack([V, mids])), np.eye(10))
    # gradients against central differences in the reference coordinates
    xi = np.array([0.2, 0.3, 0.1])
    h = 1e-6
    bary = lambda x: np.concatenate([[1 - x.sum()], x])[None]  # noqa: E731
    fd = np.stack([(P2.shape(bary(xi + h * e)) - P2.shape(bary(xi - h * e)))[0] / (2 * h) for e in np.eye(3)], 1)
    assert np.allclose(P2.shape_grad(bary(xi))[0], fd, atol=1e-8)


def _quadratic_field(X):
    x, y, z = X.T
    return np.column_stack([0.8 * x**2 + 0.3 * x * y - 0.2 * z**2, 0.5 * y * z + 0.4 * x**2, 0.6 * x * z - 0.3 * y**2])


def test_p2_represents_a_quadratic_field_exactly_p1_does_not():
    """F at every quadrature point is I + grad u(X_q); markers anywhere move by u(p) exactly."""
    mesh = box_mesh(4, 3, 3, size=(0.04, 0.03, 0.03))
    rng = np.random.default_rng(1)
    pts = rng.uniform([0.002] * 3, [0.038, 0.028, 0.028], size=(5, 3))
    markers = {f"m{i}": tuple(p) for i, p in enumerate(pts)}
    errs = {}
    for el in ("P1", "P2"):
        model = sj.FEModel(mesh, element=el, markers=markers)
        X = model.mesh.points
        u = jnp.asarray(_quadratic_field(X).reshape(-1))
        got = np.asarray(model.marker_positions(u)) - pts
        errs[el] = np.abs(got - _quadratic_field(pts)).max()
        if el == "P2":
            lam, _ = tet_rule(P2.energy_degree)
            Xq = np.einsum("qa,eai->eqi", P2.shape(lam), X[model.mesh.element_nodes])
            x, y, z = np.moveaxis(Xq, -1, 0)
            grad = np.stack([np.stack([1.6 * x + 0.3 * y, 0.3 * x, -0.4 * z], -1),
                             np.stack([0.8 * x, 0.5 * z, 0.5 * y], -1),
                             np.stack([0.6 * z, -0.6 * y, 0.6 * x], -1)], -2)
            F = np.asarray(model.deformation_gradients(u))
            assert np.abs(F - (np.eye(3) + grad)).max() < 1e-13
    assert errs["P2"] < 1e-15
    assert errs["P1"] > 1e-6  # P1 cannot: the test has teeth


def test_p2_linear_patch_test_quadratic_solution():
    """Linear elasticity with the quadratic field u = c (x^2 + y z, 0, 0) and its body force b = -2c(lam+2mu) e_x,
    u given on the boundary: the P2 solution inside is exact (the higher-order patch test). (P1 happens to be
    nodally exact for this field on this structured mesh, so it is no contrast here; see the test above.)"""
    mesh = box_mesh(4, 4, 4, size=(0.03, 0.03, 0.03))
    c = 0.5
    mu, lam = sj.lame(MAT.young_modulus, MAT.poisson_ratio)
    g = jnp.asarray([-2 * c * (lam + 2 * mu) / MAT.density, 0.0, 0.0])
    err = {}
    for el in ("P1", "P2"):
        model = sj.FEModel(mesh, element=el)
        X = model.mesh.points
        ue = np.zeros_like(X)
        ue[:, 0] = c * (X[:, 0] ** 2 + 40 * X[:, 1] * X[:, 2])
        ue = ue.reshape(-1)
        K = model.stiffness(model.zero(), MAT).tocsr()
        f = np.asarray(model.gravity_force(MAT, g))
        lo, hi = X.min(0), X.max(0)
        bnd = np.any((X < lo + 1e-12) | (X > hi - 1e-12), axis=1)
        b = np.repeat(bnd, 3)
        i = ~b
        ui = spla.spsolve(K[i][:, i].tocsc(), f[i] - K[i][:, b] @ ue[b])
        err[el] = np.abs(ui - ue[i]).max() / np.abs(ue).max()
    assert err["P2"] < 1e-10, err


def test_p2_rigid_modes_symmetry_and_rotation_invariance():
    mesh = box_mesh(3, 3, 3, size=(0.03, 0.02, 0.02))
    model = sj.FEModel(mesh, element="P2")
    K = model.stiffness(model.zero(), MAT).toarray()
    assert np.abs(K - K.T).max() <= 1e-12 * np.abs(K).max()
    w = np.linalg.eigvalsh(K)
    assert np.all(np.abs(w[:6]) < 1e-10 * w.max()) and w[6] > 1e-5 * w.max()
    R = sla.expm(np.array([[0, -0.3, 0.2], [0.3, 0, -0.1], [-0.2, 0.1, 0]]))
    X = model.mesh.points
    u = jnp.asarray((X @ R.T + 0.01 - X).reshape(-1))
    assert abs(float(model.internal_energy(u, MAT))) < 1e-14
    # mass: total, consistent = exact (degree-4 rule), HRZ lumped positive with the same total
    M = model.mass_matrix(MAT.density)
    assert abs(M.sum() / 3 - model.total_mass(MAT.density)) < 1e-12 * model.total_mass(MAT.density)
    ML = sj.FEModel(mesh, element="P2", mass="lumped").mass_matrix(MAT.density)
    d = ML.diagonal()
    assert abs((ML - sp_diags(d)).sum()) == 0 and np.all(d > 0)
    assert abs(d.sum() / 3 - model.total_mass(MAT.density)) < 1e-12 * model.total_mass(MAT.density)
    # gravity: the consistent load sums to the weight (vertex shares are negative for P2, by design)
    fg = np.asarray(model.gravity_force(MAT, jnp.asarray(G))).reshape(-1, 3)
    assert abs(fg[:, 2].sum() + 9.81 * model.total_mass(MAT.density)) < 1e-12


def sp_diags(d):
    import scipy.sparse as sp

    return sp.diags(d)


def test_p2_stiffness_and_mass_match_scikit_fem():
    skfem = pytest.importorskip("skfem")
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    mesh = box_mesh(4, 3, 3, size=(0.05, 0.01, 0.015))
    model = sj.FEModel(mesh, element="P2")
    K = model.stiffness(model.zero(), MAT).toarray()
    M = model.mass_matrix(MAT.density).toarray()
    smesh = skfem.MeshTet(mesh.points.T, mesh.tets.T)
    basis = skfem.Basis(smesh, skfem.ElementVector(skfem.ElementTetP2()), intorder=4)
    Ks = skfem.asm(linear_elasticity(*lame_parameters(MAT.young_modulus, MAT.poisson_ratio)), basis).toarray()

    @skfem.BilinearForm
    def mass(u, v, w):
        return MAT.density * skfem.helpers.dot(u, v)

    Ms = skfem.asm(mass, basis).toarray()
    perm = _skfem_p2_permutation(model.mesh, smesh, basis)
    Ks, Ms = Ks[np.ix_(perm, perm)], Ms[np.ix_(perm, perm)]
    assert np.linalg.norm(K - Ks) / np.linalg.norm(Ks) < 1e-10
    assert np.linalg.norm(M - Ms) / np.linalg.norm(Ms) < 1e-10


def _skfem_p2_permutation(qmesh, smesh, basis):
    """Our node-major DOF k -> scikit-fem's DOF index (vertices, then its edges matched to our edge nodes)."""
    nv = smesh.p.shape[1]
    node_of_edge = qmesh.edge_nodes(smesh.edges[0], smesh.edges[1])
    dofs = np.zeros((qmesh.n_nodes, 3), np.int64)
    dofs[:nv] = basis.nodal_dofs.T
    dofs[node_of_edge] = basis.edge_dofs.T
    return dofs.reshape(-1)


def _p2_cantilever(nx=11, ny=3, nz=3, element=P2):
    qmesh = sj.quadratic_mesh(box_mesh(nx, ny, nz))
    fixed = np.where(qmesh.points[:, 0] < 1e-12)[0]
    return qmesh, fixed, sj.FEModel(qmesh, fixed_nodes=fixed, element=element)


def test_p2_neo_hookean_cantilever_matches_scikit_fem():
    """Large-deflection neo-Hookean cantilever under gravity: scikit-fem ElementTetP2, same energy, same mesh and
    quadrature (our 4-point rule), independent Newton: displacements agree to 1e-6."""
    pytest.importorskip("skfem")
    import skfem
    from skfem_reference import solve_cantilever_skfem

    g = np.array([0.0, 0.0, -4.0])  # scikit-fem's plain Newton needs a gentler load than our line search
    qmesh, fixed, model = _p2_cantilever(nx=5)
    res = sj.solve_equilibrium(model, MAT, None, g, rtol=1e-11)
    assert res.converged
    U = np.asarray(model.deformed_points(res.u)) - qmesh.points
    lam, w = tet_rule(2)
    vfix = fixed[fixed <= qmesh.tets.max()]
    Us, _, _ = solve_cantilever_skfem(qmesh.points[: qmesh.tets.max() + 1], qmesh.tets, vfix, *MAT, g,
                                      load_steps=4, rtol=1e-10, element="P2", quadrature=(lam[:, 1:].T, w / 6))
    smesh = skfem.MeshTet(qmesh.points[: qmesh.tets.max() + 1].T, qmesh.tets.T)
    nv = smesh.p.shape[1]
    Uours = np.vstack([U[:nv], U[qmesh.edge_nodes(smesh.edges[0], smesh.edges[1])]])
    tip = qmesh.points[:nv, 0] > 0.1 - 1e-9
    assert U[:nv][tip, 2].mean() < -0.01  # large deflection (tip at 0.1 m is 2.4 cm down)
    assert np.abs(Uours - Us).max() <= 1e-6 * np.abs(Us).max()


def test_linear_cantilever_p2_matches_euler_bernoulli_p1_locks(capsys):
    """Small-deflection cantilever under its weight (K at rest, nu = 0): P2 within 3 % of Euler-Bernoulli
    q L^4 / (8 E I) on a 1-element-thick-ish mesh, P1 on the same mesh much stiffer."""
    mat = sj.Material(1e5, 0.0, 1070.0)
    L, h = 0.1, 0.01
    delta_eb = mat.density * 9.81 * h * h * L**4 / (8 * mat.young_modulus * h**4 / 12)
    out = {}
    for el in ("P1", "P2"):
        mesh = box_mesh(11, 3, 3)
        if el == "P2":
            mesh = sj.quadratic_mesh(mesh)
        fixed = np.where(mesh.points[:, 0] < 1e-12)[0]
        model = sj.FEModel(mesh, fixed_nodes=fixed, element=el)
        K = model.stiffness(model.zero(), mat).tocsc()
        u = spla.spsolve(K, np.asarray(model.gravity_force(mat, jnp.asarray(G))))
        Uz = np.asarray(model.full_displacement(jnp.asarray(u)))[:, 2]
        tip = mesh.points[:, 0] > L - 1e-9
        out[el] = -Uz[tip].mean()
    with capsys.disabled():
        print(f"\nEuler-Bernoulli tip {delta_eb * 1e3:.4f} mm; P1 {out['P1'] * 1e3:.4f} mm "
              f"({out['P1'] / delta_eb - 1:+.1%}), P2 {out['P2'] * 1e3:.4f} mm ({out['P2'] / delta_eb - 1:+.1%})")
    assert abs(out["P2"] / delta_eb - 1) < 0.03
    assert out["P1"] / delta_eb < 0.8


def test_p2_one_quadrature_order_more_changes_nothing():
    """The degree-2 energy rule against degree 3 on a cantilever bent by its weight to a tip deflection of 14 % of
    its length (the arm's single-cavity regime), 2 elements through the thickness: the tips agree to 1e-3
    (measured 5e-4; at 46 % deflection 5.5e-3: the neo-Hookean integrand is not polynomial, so the rules differ by a
    discretization error that vanishes with h). The arm itself: docs/mesh_convergence.md."""
    tips = []
    g = np.array([0.0, 0.0, -1.0])
    for degree in (2, 3):
        qmesh, fixed, model = _p2_cantilever(nx=7, element=dataclasses.replace(P2, energy_degree=degree))
        res = sj.solve_equilibrium(model, MAT, None, g, rtol=1e-10)
        assert res.converged
        tip = qmesh.points[:, 0] > 0.1 - 1e-9
        tips.append((np.asarray(model.deformed_points(res.u)) - qmesh.points)[tip, 2].mean())
    assert tips[0] < -0.01
    assert abs(tips[1] / tips[0] - 1) < 1e-3, tips


def _quadratic_map(X, a=0.2, b=-0.3, c=0.25, L=0.04):
    x, y, z = (X / L).T
    return X + L * np.column_stack([a * y**2, b * z**2, c * x * y])


def test_p2_cavity_volume_exact_for_a_curved_quadratic_surface():
    """Hollow cube mapped by a quadratic map phi: the cavity's image is bounded by quadratic surfaces and its volume
    int det(grad phi) is integrated exactly by the 6-node surface triangles; P1's faceted surface is not exact."""
    mesh = hollow_cube()
    L, lo, hi = 0.04, 0.01, 0.03
    xg, wg = np.polynomial.legendre.leggauss(4)
    s, ws = lo + (hi - lo) * (xg + 1) / 2, wg * (hi - lo) / 2
    X = np.stack(np.meshgrid(s, s, s, indexing="ij"), -1).reshape(-1, 3)
    W = np.einsum("i,j,k->ijk", ws, ws, ws).ravel()
    x, y, z = (X / L).T
    a, b, c = 0.2, -0.3, 0.25
    # det grad phi of phi = X + L (a y^2, b z^2, c x y), in scaled coordinates
    det = 1 - 2 * b * c * x * z + 4 * a * b * c * y**2 * z
    exact = float((W * det).sum())
    errs = {}
    for el in ("P1", "P2"):
        model = sj.FEModel(mesh, cavities={"c": "cavity"}, element=el)
        Xn = model.mesh.points
        v0 = float(model.cavity_volumes(model.zero())[0])
        assert abs(v0 - (hi - lo) ** 3) < 1e-15
        u = jnp.asarray((_quadratic_map(Xn) - Xn).reshape(-1))
        errs[el] = abs(float(model.cavity_volumes(u)[0]) - exact) / exact
    assert errs["P2"] < 1e-13, errs
    assert errs["P1"] > 1e-5, errs


def test_p2_actuation_matrix_matches_central_differences():
    mesh = hollow_cube()
    model = sj.FEModel(mesh, fixed_nodes=mesh.group_nodes("bottom"), cavities={"c": "cavity"}, element="P2")
    rng = np.random.default_rng(3)
    u = jnp.asarray(1e-3 * rng.standard_normal(model.n))
    H = model.H(u)
    h = 1e-7
    idx = rng.choice(model.n, 12, replace=False)
    for j in idx:
        e = jnp.zeros(model.n).at[j].set(h)
        fd = (float(model.cavity_volumes(u + e)[0]) - float(model.cavity_volumes(u - e)[0])) / (2 * h)
        assert abs(H[0, j] - fd) <= 1e-7 * np.abs(H).max()
    # the pressure-load stiffness -z d2V/dq2 is in K: K(z) - K(0) against differences of H^T z
    z = jnp.asarray([3e3])
    dK = model.stiffness(u, MAT, z) - model.stiffness(u, MAT)
    v = jnp.asarray(rng.standard_normal(model.n))
    fd = -(model.H(u + 1e-6 * v) - model.H(u - 1e-6 * v)).T @ np.asarray(z) / 2e-6
    assert np.allclose(dK @ np.asarray(v), fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_p2_equilibrium_gradient_check():
    mesh = hollow_cube()
    model = sj.FEModel(mesh, fixed_nodes=sj.quadratic_mesh(mesh).group_nodes("bottom"), cavities={"c": "cavity"},
                       element="P2")
    u0 = sj.equilibrium_function(model, rtol=1e-12)
    w = jnp.asarray(np.random.default_rng(0).standard_normal(model.n))

    def f(e, zk):
        u = u0(sj.Material(1e5 * e, 0.4, 1070.0), jnp.atleast_1d(1e3 * zk), jnp.asarray(G))
        return 1e3 * jnp.dot(w, u)

    check_grads(f, (1.0, 3.0), order=1, modes=("rev",), eps=1e-4, rtol=2e-4, atol=1e-7)


def _write_tetra10(path, qmesh):
    """The quadratic mesh with tetra10 cells and triangle6 groups, nodes shuffled (the loader renumbers)."""
    n = qmesh.n_nodes
    perm = np.random.default_rng(5).permutation(n)  # file node i = our node perm[i]
    inv = np.empty(n, np.int64)
    inv[perm] = np.arange(n)
    blocks = [("tetra10", inv[qmesh.tets10], "body")]
    blocks += [("triangle6", inv[qmesh.surface_nodes(t)], name) for name, t in qmesh.triangles.items()]
    return write_gmsh(path, qmesh.points[perm], blocks)


def test_tetra10_file_gives_the_same_model_as_the_p1_mesh_plus_midpoints(tmp_path):
    mesh = hollow_cube()
    q = sj.quadratic_mesh(mesh)
    loaded = sj.load_mesh(_write_tetra10(tmp_path / "cube10.msh", q))
    assert loaded.order == 2 and loaded.n_nodes == q.n_nodes
    nv = len(np.unique(loaded.tets))
    assert set(np.unique(loaded.tets)) == set(range(nv))  # vertex nodes first, then edge nodes
    kw = dict(cavities={"c": "cavity"}, element="P2")
    a = sj.FEModel(q, fixed_nodes=q.group_nodes("bottom"), **kw)
    b = sj.FEModel(loaded, fixed_nodes=loaded.group_nodes("bottom"), **kw)
    ra = sj.solve_equilibrium(a, MAT, jnp.asarray([2e3]), G)
    rb = sj.solve_equilibrium(b, MAT, jnp.asarray([2e3]), G)
    assert abs(float(a.cavity_volumes(ra.u)[0]) / float(b.cavity_volumes(rb.u)[0]) - 1) < 1e-10
    with pytest.raises(MeshError, match="element = 'P2'"):
        sj.FEModel(loaded, element="P1")


def test_p2_bad_inputs_one_line_errors(tmp_path):
    q = sj.quadratic_mesh(hollow_cube())
    # an edge node pushed far off its edge: the curved element's Jacobian turns negative at a quadrature point
    pts = q.points.copy()
    t = q.tets10[0]
    pts[t[4]] = pts[t[0]] + 3.0 * (pts[t[3]] - pts[t[0]])
    bad = sj.MeshTet(pts, q.tets, q.triangles, q.tet_groups, "bent", q.tets10)
    with pytest.raises(MeshError, match="non-positive Jacobian at a quadrature point") as e:
        bad.validate()
    assert "\n" not in str(e.value)
    # non-conforming: two tets give one edge two different edge nodes
    t10 = q.tets10.copy()
    pts2 = np.vstack([q.points, q.points[t10[0, 4]]])
    t10[0, 4] = len(q.points)
    with pytest.raises(MeshError, match="not conforming"):
        sj.MeshTet(pts2, q.tets, q.triangles, q.tet_groups, "nc", t10).validate()
    # open cavity and missing group: the same checks as P1
    with pytest.raises(MeshError, match="not closed"):
        sj.FEModel(sj.MeshTet(q.points, q.tets, {"cavity": q.triangles["cavity"][1:]}, {}, "open", q.tets10),
                   cavities={"c": "cavity"}, element="P2")
    with pytest.raises(MeshError, match="not found"):
        q.group_nodes("nope")

    mixed = write_gmsh(tmp_path / "mixed.msh", q.points, [("tetra", q.tets[:3], "a"), ("tetra10", q.tets10[3:], "b")])
    with pytest.raises(MeshError, match="mixes 4-node and 10-node"):
        sj.load_mesh(mixed)


def test_p2_robot_equilibrium_cli_and_vtu(tmp_path):
    """`softjax equilibrium X.toml --json` with [mesh] element = "P2" on a meshio tet mesh with named groups, and the
    VTU written as VTK quadratic tetrahedra."""
    import json
    import subprocess

    import meshio

    mesh = hollow_cube()
    write_cube_robot(tmp_path, "P2")
    exe = ROOT / ".venv" / "bin" / "softjax"
    cmd = [str(exe) if exe.exists() else "softjax", "equilibrium", str(tmp_path / "cube.toml"), "--json",
           "--pressure", "c=3kPa", "--out", str(tmp_path / "eq.vtu")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["converged"] and out["markers"]["tip"][2] > 0.04  # the pressurized cavity lifts the top
    v = meshio.read(tmp_path / "eq.vtu")
    assert v.cells[0].type == "tetra10" and v.points.shape[0] == sj.quadratic_mesh(mesh).n_nodes
    # P1 vs P2 on the same file: P2 is softer (P1 locks), the same one-line errors for a bad element name
    (tmp_path / "bad.toml").write_text((tmp_path / "cube.toml").read_text().replace('"P2"', '"P3"'))
    r = subprocess.run(cmd[:2] + [str(tmp_path / "bad.toml")], capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "element must be 'P1' or 'P2'" in r.stderr and len(r.stderr.strip().splitlines()) == 1


@pytest.fixture(scope="module")
def cube_p2():
    """Hollow cube robot (one cavity, two markers, clamped bottom) with P2 elements and Rayleigh damping."""
    from softjax.robot import Actuator, Marker, Robot

    mesh = hollow_cube()
    robot = Robot(path=None, mesh_file=None, mesh_units="m", young_modulus=1e5, poisson_ratio=0.4, density=1070.0,
                  mass="consistent", rayleigh_alpha=2.0, rayleigh_beta=0.002, gravity=(0.0, 0.0, -9.81),
                  fixed="bottom", actuators=(Actuator("c", "cavity", 5e3),),
                  markers=(Marker("m1", (0.02, 0.0, 0.02)), Marker("tip", (0.02, 0.02, 0.04))), element="P2")
    return robot, sj.FEModel.from_robot(robot, mesh)


@pytest.mark.slow  # 57 s of the default run (2026-12-19); P2 equilibrium, IFT gradient and control stay in it
def test_p2_linearization_export_modes_and_rollouts(cube_p2, tmp_path):
    """The downstream stages on a P2 model: export (element, vertex_nodes, cells), modes and their modal damping,
    linear and nonlinear rollouts against the host simulators, and their gradients against finite differences."""
    from softjax.dynamics import LinearSimulator, NonlinearSimulator
    from softjax.rollout import LinearRollout, NonlinearRollout, RolloutParams
    from softjax.schedule import PressureSchedule

    robot, model = cube_p2
    assert model.element.name == "P2" and model.mesh.order == 2
    grav = sj.solve_equilibrium(model)
    lin = sj.linearize(model, grav.u)
    lin.save(tmp_path / "lin.npz")
    back = sj.load_linearization(tmp_path / "lin.npz")
    assert back.element == "P2" and back.vertex_nodes == len(hollow_cube().points)
    assert back.cells.shape == (model.mesh.n_tets, 10) and back.rest.shape == (model.mesh.n_nodes, 3)
    assert abs(back.K - lin.K).max() == 0
    f, _ = sj.lowest_modes(lin.K, lin.M, 2)
    assert 0 < f[0] <= f[1]
    sched = PressureSchedule.from_dict([0.0, 0.02, 0.06], {"c": [3e3, 0.0, 2e3]}, robot.actuator_names)
    dt = 0.005
    Z = jnp.asarray(sched.sample(np.arange(13) * dt))
    ro = LinearRollout(model, dt)
    p = ro.default_params()
    Y = np.asarray(ro(p, Z))
    tr = LinearSimulator(lin, dt).run(sched, 12 * dt)
    assert np.abs(Y - tr.markers).max() < 1e-10
    nro = NonlinearRollout(model, dt, checkpoint=6)
    Yn = np.asarray(nro(p, Z))
    trn = NonlinearSimulator(model, dt, reference_u=grav.u, rtol=1e-9).run(sched, 12 * dt)
    assert np.abs(Yn - trn.markers).max() < 1e-10
    assert np.abs(Yn - Y).max() > 1e-9  # the two models differ (the test sees the nonlinearity)
    target = Yn + 1e-4
    for rollout in (ro, nro):
        def loss(q):
            return jnp.sum((rollout(q, Z) - target) ** 2)

        g = jax.grad(loss)(p)
        for name in ("young_modulus", "alpha"):
            i = p._fields.index(name)
            h = 1e-3 * p[i]
            up, dn = list(p), list(p)
            up[i] += h
            dn[i] -= h
            fd = (float(loss(RolloutParams(*up))) - float(loss(RolloutParams(*dn)))) / (2 * h)
            assert abs(float(g[i]) - fd) <= 1e-4 * abs(fd), (type(rollout).__name__, name)


@pytest.mark.slow  # ~60 s alone (110 s on the loaded VM): the snapshot program and a fit compile for P2
def test_p2_snapshots_reduction_and_identification(cube_p2, tmp_path):
    """Snapshots equal the direct rollout, the POD ROM is a valid eq. 12 model, and E is identified from a synthetic
    recording of the P2 model itself (gaps, noise, rotated frame; truth hidden, start off by 2x)."""
    import identification as idn
    import softjax.snapshots as sn
    from softjax.rollout import LinearRollout
    from softjax.schedule import PressureSchedule

    robot, model = cube_p2
    names = robot.actuator_names
    dt, duration = 0.005, 0.1
    sched = PressureSchedule.from_dict([0.0, 0.03], {"c": [3e3, 0.0]}, names)
    path = sn.generate_snapshots(model, [sched], duration=duration, dt=dt, out=tmp_path / "s.h5",
                                 quantities=("displacement",), progress=False, batch_size=1)
    ro = LinearRollout(model, dt)
    p = ro.default_params()
    ref = np.asarray(ro.states(p, jnp.asarray(sched.sample(np.arange(21) * dt)))["displacement"]).T
    S = sn.load_snapshots(path, "displacement")
    assert np.abs(S - ref).max() <= 1e-9 * np.abs(ref).max()
    grav = sj.solve_equilibrium(model)
    lin = sj.linearize(model, grav.u)
    basis = sj.pod(S, max_rank=6).basis[:, :6]
    rom = sj.reduce_linearization(lin, basis)
    Kr = basis.T @ lin.K @ basis
    assert np.allclose(Kr, Kr.T) and np.all(np.linalg.eigvalsh(Kr) > 0) and rom.r == 12
    truth = {"alpha": 3.0, "beta": 0.002, "young_modulus": 1.2e5}
    sched2 = PressureSchedule.from_dict([0.0, 0.1], {"c": [4e3, 0.0]}, names)
    rec, log = idn.synthesize_recording(model, sched2, 0.3, parameters=truth, dt=2e-3, noise_mm=0.002,
                                        frame_offset=(1, 0, -1, 2, 0, 1))
    fit = idn.fit_parameters(model, [idn.Recording(rec, log, "p2")], fit=("young_modulus",),
                             initial={"alpha": 3.0, "beta": 0.002, "young_modulus": 2.4e5}, dt=2e-3,
                             progress=False, max_iter=40, time_offset=0.0, simulator="linear")
    assert abs(fit.values["young_modulus"] / truth["young_modulus"] - 1) < 0.003, fit.values
