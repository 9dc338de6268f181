"""Neo-Hookean tetrahedral FEM (P1 or P2 elements) in JAX: energies, forces, stiffness, mass, cavity volumes.

Paper eq. (1)-(2): M v' = P - F(q) + H(q)^T z. Here everything derives from one total potential
on the free displacements u (node-major DOFs, fixed DOFs eliminated):

    Pi(u) = sum_e V_e Psi(F_e)  -  f_g . u  -  sum_c z_c V_c(X + u)

with Psi = mu/2 (I1 - 3) - mu ln J + lam/2 (ln J)^2 (compressible neo-Hookean), f_g the consistent
gravity load, V_c the enclosed volume of cavity c. The element (P1 4-node or P2 10-node tetrahedra, with their
quadrature rules) is a :class:`~softjax.elements.TetElement` strategy; integrals are sums over quadrature points. Hence F(q) - P - H^T z = grad Pi (``jax.grad``),
H = dV/dq (``jax.jacrev``), K = Hess Pi (autodiff element Hessians, including the pressure-load
stiffness -z_c d^2V_c/dq^2) assembled into a CSR pattern computed once.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from ._typing import Pressures, Vector
from .elements import TetElement, element as as_element, triangle_rule
from .errors import MeshError
from .mesh import MeshTet, load_mesh, locate_points, oriented_cavity_surface, quadratic_mesh
from .robot import tip_marker

__all__ = ["Material", "lame", "neo_hookean_density", "FEModel"]


class Material(NamedTuple):
    """Material parameters (a pytree, differentiable): E in Pa, nu, density in kg/m^3."""

    young_modulus: float
    poisson_ratio: float
    density: float


def lame(E, nu):
    """Lame parameters (mu, lambda) from Young's modulus and Poisson's ratio."""
    mu = E / (2.0 * (1.0 + nu))
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    return mu, lam


def _neo_hookean(I1, J, mu, lam):
    """Psi from the invariants I1 = tr(F^T F) and J = det F; +inf for J <= 0 (inverted). Elementwise."""
    ok = J > 0
    logJ = jnp.log(jnp.where(ok, J, 1.0))
    psi = 0.5 * mu * (I1 - 3.0) - mu * logJ + 0.5 * lam * logJ**2
    return jnp.where(ok, psi, jnp.inf)


def neo_hookean_density(F, mu, lam):
    """Psi(F) = mu/2 (I1 - 3) - mu ln J + lam/2 (ln J)^2; +inf for J <= 0 (inverted)."""
    return _neo_hookean(jnp.sum(F * F), jnp.linalg.det(F), mu, lam)


def _element_energy(xe, grads, wdet, mu, lam):
    """Energy of one element: sum_q w_q |J_q| Psi(F_q), F_q = sum_a x_a (x) dN_a/dX (q); xe is flat (3 nodes,).
    The P2 kernel (mapped over the elements) and the reference form of :func:`_element_energies` (P1's).

    Positions are taken relative to the first node (sum_a dN_a/dX = 0), which keeps F accurate to round-off."""
    x = xe.reshape(-1, 3)
    x = x - x[0]
    F = jnp.einsum("ai,qaj->qij", x, grads)
    return jnp.dot(wdet, jax.vmap(neo_hookean_density, in_axes=(0, None, None))(F, mu, lam))


def _element_energies(xT, gT, wT, mu, lam):
    """The energy of every element at once, (E,): sum_q w_q |J_q| Psi(F_q), laid out as structure of arrays.

    xT (3 nodes, E): element node positions, node-major rows; gT (Q, nodes, 3, E): dN_a/dX_j at the quadrature
    points; wT (Q, E): weights w_q |J_q|. Every scalar of F, J and Psi is one E-vector, so XLA's elementwise
    loops vectorize over the elements (arm_coarse on 2 cores: the element forces ~3x, the element Hessians ~2x
    faster than :func:`_element_energy` mapped over (E, 3, 3) blocks). The rows come from ``lax.split``, whose transpose is
    one concatenate (slices would transpose into one zero-padded array per row). Positions relative to the
    first node, as in :func:`_element_energy`. Used for P1: for P2 (10 nodes x 4 points) the unrolled
    expressions no longer fuse, and the mapped form is faster (arm_coarse: element Hessians 0.4 s vs 2.0 s)."""
    nodes = gT.shape[1]
    rows = jax.lax.split(xT, [1] * xT.shape[0], axis=0)
    x = [[rows[3 * a + i][0] - rows[i][0] for i in range(3)] for a in range(1, nodes)]
    g = [[[gT[q, a, j] for j in range(3)] for a in range(1, nodes)] for q in range(gT.shape[0])]
    total = 0.0
    for q in range(gT.shape[0]):
        F = [[sum(x[a][i] * g[q][a][j] for a in range(nodes - 1)) for j in range(3)] for i in range(3)]
        J = (F[0][0] * (F[1][1] * F[2][2] - F[1][2] * F[2][1]) - F[0][1] * (F[1][0] * F[2][2] - F[1][2] * F[2][0])
             + F[0][2] * (F[1][0] * F[2][1] - F[1][1] * F[2][0]))
        I1 = sum(F[i][j] * F[i][j] for i in range(3) for j in range(3))
        total = total + wT[q] * _neo_hookean(I1, J, mu, lam)
    return total


def _element_hessians(xT, gT, wT, mu, lam):
    """Per-element Hessians of :func:`_element_energies`, (E, 3 nodes, 3 nodes), symmetrized. The elements are
    decoupled in xT, so one forward-over-reverse product with direction e_k in every element gives column k of
    all of them (3 nodes products in all, each about the cost of one force evaluation)."""
    k, n_el = xT.shape
    grad = jax.grad(lambda x: jnp.sum(_element_energies(x, gT, wT, mu, lam)))
    cols = jax.vmap(lambda v: jax.jvp(grad, (xT,), (v,))[1])(jnp.broadcast_to(jnp.eye(k)[:, :, None], (k, k, n_el)))
    h = jnp.transpose(cols, (2, 1, 0))  # h[e, i, k] = d^2 Pi_e / dx_i dx_k
    return 0.5 * (h + jnp.swapaxes(h, 1, 2))


_tet_hessian = jax.vmap(jax.hessian(_element_energy), in_axes=(0, 0, 0, None, None))

# a model whose captured mesh arrays exceed this warns when JAX would copy them into each compiled program
_CAPTURED_WARN_BYTES = 100 * 2**20

def _hoists_constants() -> bool:
    """Whether JAX passes closed-over arrays to compiled programs as arguments (JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS)."""
    return bool(jax.config.values.get("jax_use_simplified_jaxpr_constants", True))


# element node counts whose kernels run as structure of arrays (P1); the others are mapped over the elements.
# Read when a model is built (benchmarks build a model with () here for the per-element baseline).
_SOA_NODES = (4,)


def _tri_volume(xt):
    """Signed volume contribution (1/6) x_a . (x_b x x_c) of one oriented triangle, flat (9,) input."""
    x = xt.reshape(3, 3)
    return jnp.dot(x[0], jnp.cross(x[1], x[2])) / 6.0


def _surface_volume_function(elem):
    """Volume contribution (1/3) int x . n dA of one oriented surface triangle of ``elem`` (divergence theorem)."""
    if elem.order == 1:
        return _tri_volume
    lam, w = triangle_rule(elem.surface_degree)
    N = jnp.asarray(elem.surface_shape(lam))  # (Q, 6)
    dN = jnp.asarray(elem.surface_shape_grad(lam))  # (Q, 6, 2)
    wq = jnp.asarray(w / 6.0)  # reference area 1/2 times the 1/3 of the divergence theorem

    def volume(xt):
        x = xt.reshape(-1, 3)
        xq = N @ x
        a = jnp.einsum("qa,ai->qi", dN[:, :, 0], x)
        b = jnp.einsum("qa,ai->qi", dN[:, :, 1], x)
        return jnp.dot(wq, jnp.einsum("qi,qi->q", xq, jnp.cross(a, b)))

    return volume


def _project_psd(h):
    w, v = jnp.linalg.eigh(h)
    return (v * jnp.maximum(w, 0.0)[..., None, :]) @ jnp.swapaxes(v, -1, -2)


@dataclasses.dataclass(frozen=True, eq=False)
class SparsityPattern:
    """CSR pattern of the free-free DOF couplings and the scatter maps from element blocks into it."""

    n: int
    indptr: np.ndarray
    indices: np.ndarray
    tet_scatter: np.ndarray  # (E*(3 nodes)^2,) position in data, or nnz for dropped (fixed) entries
    tri_scatter: np.ndarray  # (T*(3 surface nodes)^2,)

    @property
    def nnz(self) -> int:
        return int(self.indices.shape[0])

    def matrix(self, data) -> sp.csr_matrix:
        """scipy CSR matrix from values in this pattern."""
        return sp.csr_matrix((np.asarray(data), self.indices, self.indptr), shape=(self.n, self.n))

    def symmetric_csc(self, data) -> sp.csc_matrix:
        """The same matrix as CSC without a transpose (valid because the pattern and values are symmetric)."""
        return sp.csc_matrix((np.asarray(data), self.indices, self.indptr), shape=(self.n, self.n))


def _build_pattern(n, tet_free, tri_free) -> SparsityPattern:
    def pairs(dofs):
        k = dofs.shape[1]
        r = np.repeat(dofs, k, axis=1).ravel()
        c = np.tile(dofs, (1, k)).ravel()
        return r, c

    rt, ct = pairs(tet_free)
    valid = (rt >= 0) & (ct >= 0)
    keys = rt[valid].astype(np.int64) * n + ct[valid]
    ukeys, inv = np.unique(keys, return_inverse=True)
    nnz = len(ukeys)
    tet_scatter = np.full(rt.shape[0], nnz, dtype=np.int64)
    tet_scatter[valid] = inv.reshape(-1)
    rows = ukeys // n
    indices = (ukeys % n).astype(np.int64)
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.add.at(indptr, rows + 1, 1)
    indptr = np.cumsum(indptr)
    # triangles: every cavity triangle is a face of a tet, so its pairs are in the pattern
    tri_scatter = np.zeros(0, dtype=np.int64)
    if tri_free.size:
        rr, cc = pairs(tri_free)
        v = (rr >= 0) & (cc >= 0)
        tkeys = rr.astype(np.int64) * n + cc
        pos = np.searchsorted(ukeys, tkeys[v])
        if np.any(pos >= nnz) or np.any(ukeys[np.minimum(pos, nnz - 1)] != tkeys[v]):
            raise MeshError("cavity triangles couple DOFs that no tetrahedron couples")
        tri_scatter = np.full(rr.shape[0], nnz, dtype=np.int64)
        tri_scatter[v] = pos
    return SparsityPattern(n, indptr, indices, tet_scatter, tri_scatter)


class FEModel:
    """Discretised soft body: static mesh data plus jit-compiled energy, force and matrix functions.

    Build with :meth:`from_robot` or directly from a :class:`~softjax.mesh.MeshTet`. DOFs follow the
    contract: node-major over all nodes, ``free_dofs`` ascending, matrices restricted to free DOFs.
    ``element="P2"`` (or a :class:`~softjax.elements.TetElement`) uses 10-node tetrahedra: a linear mesh gets
    a node at each edge midpoint (:func:`~softjax.mesh.quadratic_mesh`; nodes: the vertex nodes, then the edge
    nodes), a mesh read from ``tetra10`` cells is used as it is. ``self.mesh`` is the mesh actually used.
    All functions take ``(u, material, z, g)``: free displacements (n,), :class:`Material`,
    cavity pressures (m,) in Pa, gravity vector (3,) in m/s^2.
    """

    def __init__(
        self,
        mesh: MeshTet,
        *,
        fixed_nodes=None,
        cavities: dict[str, str] | None = None,
        markers: dict[str, tuple] | None = None,
        mass: str = "consistent",
        cavity_gains=None,
        robot=None,
        element: str | TetElement = "P1",
    ):
        elem = as_element(element)
        if elem.order == 2 and mesh.order == 1:
            mesh = quadratic_mesh(mesh)
        elif elem.order == 1 and mesh.order == 2:
            raise MeshError(f"{mesh.source}: the mesh has 10-node tetrahedra; use element = 'P2' "
                            "([mesh] element in the robot file)")
        self.element = elem
        self.mesh = mesh
        self.robot = robot  # the Robot it was built from (material, gravity, damping), or None
        # compiled programs built on this model by other stages (e.g. the equilibrium solver), keyed by their
        # builder: they live and die with the model
        self.programs: dict = {}
        N = mesh.n_nodes
        fixed_nodes = np.unique(np.asarray([] if fixed_nodes is None else fixed_nodes, dtype=np.int64))
        fixed_mask = np.zeros(3 * N, bool)
        for k in range(3):
            fixed_mask[3 * fixed_nodes + k] = True
        self.fixed_nodes = fixed_nodes
        self.free_dofs = np.where(~fixed_mask)[0]
        self.n = int(self.free_dofs.size)
        dof_map = np.full(3 * N, -1, dtype=np.int64)
        dof_map[self.free_dofs] = np.arange(self.n)
        self.dof_map = dof_map
        if mass not in ("consistent", "lumped"):
            raise ValueError(f"mass must be 'consistent' or 'lumped', got {mass!r}")
        self.mass_kind = mass

        X = mesh.points
        tets = mesh.element_nodes  # (E, nodes per element)
        nen = elem.nodes
        X_e = X[tets]
        corners = mesh.tets
        Dm = np.transpose(X[corners[:, 1:]] - X[corners[:, :1]], (0, 2, 1))
        self.dm_inv = np.linalg.inv(Dm)  # of the vertex tet (P1: the element's own reference map)
        # per element and quadrature point: dN/dX and w |J| (m^3)
        self.shape_gradients, self.quadrature_weights, _ = elem.geometry(X_e)
        self.rest_volumes = self.quadrature_weights.sum(axis=1)
        tet_dofs = (3 * tets[:, :, None] + np.arange(3)[None, None, :]).reshape(-1, 3 * nen)
        tet_free = dof_map[tet_dofs]

        # cavities (normals computed, never trusted from the file)
        self.cavity_names = list((cavities or {}).keys())
        tris, owner = [], []
        self.cavity_triangles = {}
        for c, (name, group) in enumerate((cavities or {}).items()):
            t = oriented_cavity_surface(mesh, group)
            self.cavity_triangles[name] = t
            tris.append(t)
            owner.append(np.full(len(t), c))
        self.m = len(self.cavity_names)
        # pressure load of cavity c: cavity_gains[c] * z_c * dV_c/dq (1 for a geometrically faithful mesh; a mesh
        # surrogate's calibration otherwise, see meshes/README.md)
        gains = np.ones(self.m) if cavity_gains is None else np.asarray(cavity_gains, dtype=np.float64).reshape(-1)
        if gains.shape != (self.m,) or not np.all(np.isfinite(gains)) or np.any(gains <= 0):
            raise ValueError(f"cavity_gains must be {self.m} positive numbers, got {cavity_gains!r}")
        self.cavity_gains = gains
        tri = np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)
        tri = mesh.surface_nodes(tri)  # P2: (T, 6) with the edge nodes
        self._tri_owner = np.concatenate(owner) if owner else np.zeros(0, np.int64)
        ns = 3 * elem.surface_nodes
        tri_dofs = (3 * tri[:, :, None] + np.arange(3)[None, None, :]).reshape(-1, ns)
        tri_free = dof_map[tri_dofs] if len(tri) else np.zeros((0, ns), np.int64)
        self.pattern = _build_pattern(self.n, tet_free, tri_free)

        # markers: shape-function interpolation in the containing element (P1: barycentric weights)
        self.marker_names = list((markers or {}).keys())
        if markers:
            pos = np.array([markers[k] for k in self.marker_names], dtype=np.float64)
            self.marker_tets, bary = locate_points(mesh, pos, self.marker_names)
            self.marker_weights = np.array([elem.interpolation_weights(X_e[e], b)
                                            for e, b in zip(self.marker_tets, bary)]).reshape(-1, nen)
        else:
            self.marker_tets = np.zeros(0, np.int64)
            self.marker_weights = np.zeros((0, nen))
        self.marker_nodes = tets[self.marker_tets]  # (markers, nodes per element)
        self.marker_rest = np.einsum("kj,kjd->kd", self.marker_weights, X[self.marker_nodes])

        # nodal volume shares int N_a dV (consistent body load; P1: V_e/4 per node, P2: negative at the vertices)
        share = np.zeros(N)
        np.add.at(share, tets.ravel(), elem.load_shares(X_e).ravel())
        self._node_volume = share
        blocks = elem.mass_blocks(X_e)  # (E, nodes, nodes) int N_a N_b dV
        if mass == "lumped":  # HRZ: the consistent diagonal scaled to the element mass (P1: row sums, V_e/4)
            d = np.einsum("eaa->ea", blocks)
            d = d * (blocks.sum(axis=(1, 2)) / d.sum(axis=1))[:, None]
            blocks = d[:, :, None] * np.eye(nen)[None]
        self._mass_blocks = blocks

        self._build_jax(X, tets, tri, tet_dofs, tri_dofs)
        captured = self.captured_bytes
        if captured > _CAPTURED_WARN_BYTES and not _hoists_constants():
            warnings.warn(f"{mesh.source}: this model's compiled programs copy up to {captured / 1e6:.0f} MB of mesh "
                          "arrays each as constants; set JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=true before JAX is imported "
                          "(import softjax first does) to pass them as arguments", RuntimeWarning, stacklevel=3)

    @property
    def captured_bytes(self) -> int:
        """Bytes of the mesh arrays the model's jitted functions close over (as built by ``_build_jax``: element
        DOFs, shape gradients, weights, scatter indices, mass blocks, markers). JAX passes them to each compiled
        program as arguments when ``JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS`` is true (``import softjax`` defaults it
        so), else copies them into every program that uses them."""
        return int(sum(a.nbytes for a in {id(a): a for a in self._captured}.values()))

    @property
    def tip_index(self) -> int:
        """Index of the tracked marker ("tip", else the last one) in :attr:`marker_names`."""
        return self.marker_names.index(tip_marker(self.marker_names))

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_robot(cls, robot, mesh: MeshTet | None = None) -> "FEModel":
        """Model of a :class:`~softjax.robot.Robot`: loads the mesh, clamps ``fixed``, adds cavities and markers."""
        if mesh is None:
            mesh = load_mesh(robot.mesh_file, robot.mesh_units)
        if robot.element == "P2":
            mesh = quadratic_mesh(mesh)  # a 10-node mesh is kept as it is
        elif mesh.order == 2:
            raise MeshError(f"{mesh.source}: the mesh has 10-node tetrahedra but {robot.path or 'the robot'} asks "
                            "for [mesh] element = 'P1'; set element = 'P2'")
        if robot.fixed is not None:
            fixed = mesh.group_nodes(robot.fixed)
        else:
            fixed = None
        for a in robot.actuators:
            if a.surface not in mesh.triangles:
                raise MeshError(
                    f"{mesh.source}: actuator {a.name!r} names surface group {a.surface!r}, which is not in the "
                    f"mesh (triangle groups: {', '.join(sorted(mesh.triangles)) or 'none'})"
                )
        model = cls(
            mesh,
            fixed_nodes=fixed,
            cavities={a.name: a.surface for a in robot.actuators},
            markers={m.name: m.position for m in robot.markers},
            mass=robot.mass,
            cavity_gains=[a.pressure_gain for a in robot.actuators],
            robot=robot,
            element=robot.element,
        )
        return model

    def _build_jax(self, X, tets, tri, tet_dofs, tri_dofs):
        n, m = self.n, self.m
        X_full = jnp.asarray(X.reshape(-1))
        free = jnp.asarray(self.free_dofs)
        tet_dofs_j = jnp.asarray(tet_dofs)
        tri_dofs_j = jnp.asarray(tri_dofs)
        grads = jnp.asarray(self.shape_gradients)
        wdet = jnp.asarray(self.quadrature_weights)
        # P1: the element kernels as structure of arrays (arm_coarse on 2 cores: energy and force 1.5 vs 4.5 ms,
        # tangent 31 vs 53 ms): (Q, nodes, 3, E) gradients, (Q, E) weights, (3 nodes, E) DOFs. P2: mapped over
        # the elements.
        if tets.shape[1] in _SOA_NODES:
            grads_T = jnp.asarray(np.ascontiguousarray(np.transpose(self.shape_gradients, (1, 2, 3, 0))))
            wdet_T = jnp.asarray(np.ascontiguousarray(self.quadrature_weights.T))
            tet_dofs_T = jnp.asarray(np.ascontiguousarray(tet_dofs.T))

            def element_energies(u, mu, lam):
                return _element_energies(positions_flat(u)[tet_dofs_T], grads_T, wdet_T, mu, lam)

            def element_hessians(u, mu, lam):
                return _element_hessians(positions_flat(u)[tet_dofs_T], grads_T, wdet_T, mu, lam)
        else:
            def element_energies(u, mu, lam):
                return jax.vmap(_element_energy, in_axes=(0, 0, 0, None, None))(positions_flat(u)[tet_dofs_j], grads,
                                                                                wdet, mu, lam)

            def element_hessians(u, mu, lam):
                return _tet_hessian(positions_flat(u)[tet_dofs_j], grads, wdet, mu, lam)
        owner = jnp.asarray(self._tri_owner)
        gains = jnp.asarray(self.cavity_gains)
        node_vol = jnp.asarray(self._node_volume)
        nnz = self.pattern.nnz
        has_tri = tri.shape[0] > 0
        # the assembly's scatter indices (int32 when they fit: half the bytes), the tangent's element and surface
        # entries concatenated once here (in the program XLA would fold or copy 10-300 MB of indices)
        index = np.int32 if nnz < 2**31 - 1 else np.int64
        tet_scatter = jnp.asarray(self.pattern.tet_scatter.astype(index))
        hess_scatter = (jnp.asarray(np.concatenate([self.pattern.tet_scatter, self.pattern.tri_scatter]).astype(index))
                        if has_tri else tet_scatter)
        free_np = self.free_dofs
        n_el, nen = tets.shape
        mass_blocks = jnp.asarray(self._mass_blocks)
        eye3 = jnp.eye(3)
        tri_volume = _surface_volume_function(self.element)
        tri_hessian = jax.vmap(jax.hessian(tri_volume))

        def positions_flat(u):
            return X_full.at[free].add(u)

        def internal_energy(u, material):
            return jnp.sum(element_energies(u, *lame(material.young_modulus, material.poisson_ratio)))

        def gravity_force(material, g):
            f = (material.density * node_vol[:, None] * jnp.asarray(g)[None, :]).reshape(-1)
            return f[free]

        def cavity_volumes(u):
            if not has_tri:
                return jnp.zeros((0,))
            xt = positions_flat(u)[tri_dofs_j]
            v = jax.vmap(tri_volume)(xt)
            return jax.ops.segment_sum(v, owner, num_segments=m)

        def energy(u, material, z, g):
            e = internal_energy(u, material) - jnp.dot(gravity_force(material, g), u)
            if has_tri:
                e = e - jnp.dot(gains * jnp.asarray(z), cavity_volumes(u))
            return e

        def deformation_gradients(u):
            x = positions_flat(u)[tet_dofs_j].reshape(n_el, nen, 3)
            x = x - x[:, :1]
            return jnp.einsum("eai,eqaj->eqij", x, grads)

        def element_jacobians(u):
            return jnp.linalg.det(deformation_gradients(u)).reshape(-1)

        def _hess_values(u, material, z, project):
            mu, lam = lame(material.young_modulus, material.poisson_ratio)
            he = element_hessians(u, mu, lam)
            if project:
                he = _project_psd(he)
            vals = [he.reshape(-1)]
            if has_tri:
                xt = positions_flat(u)[tri_dofs_j]
                ht = -(gains * jnp.asarray(z))[owner][:, None, None] * tri_hessian(xt)
                if project:
                    ht = _project_psd(ht)
                vals.append(ht.reshape(-1))
            data = jax.ops.segment_sum(jnp.concatenate(vals), hess_scatter, num_segments=nnz + 1)
            return data[:nnz]

        def tangent_values(u, material, z):
            return _hess_values(u, material, z, False)

        def projected_tangent_values(u, material, z):
            return _hess_values(u, material, z, True)

        def mass_values(density):
            vals = density * jnp.einsum("eab,ij->eaibj", mass_blocks, eye3)
            data = jax.ops.segment_sum(vals.reshape(-1), tet_scatter, num_segments=nnz + 1)
            return data[:nnz]

        def residual(u, material, z, g):
            return jax.grad(energy)(u, material, z, g)

        def actuation_matrix(u):
            if not has_tri:
                return jnp.zeros((0, n))
            return gains[:, None] * jax.jacrev(cavity_volumes)(u)

        mt = jnp.asarray(self.marker_nodes) if len(self.marker_tets) else jnp.zeros((0, nen), jnp.int64)
        mw = jnp.asarray(self.marker_weights)

        def marker_positions(u):
            x = positions_flat(u).reshape(-1, 3)
            return jnp.einsum("kj,kjd->kd", mw, x[mt])

        def full_displacement(u):
            return jnp.zeros(X_full.shape[0]).at[free].set(u).reshape(-1, 3)

        self.positions_flat = jax.jit(positions_flat)
        self.internal_energy = jax.jit(internal_energy)
        self.energy = jax.jit(energy)
        self.residual = jax.jit(residual)
        # (energy, residual): the energy is +inf iff an element is inverted (J <= 0), a cheaper inversion test
        self.energy_and_residual = jax.jit(jax.value_and_grad(energy))
        self.gravity_force = jax.jit(gravity_force)
        self.cavity_volumes = jax.jit(cavity_volumes)
        self.actuation_matrix = jax.jit(actuation_matrix)
        self.tangent_values = jax.jit(tangent_values)
        # (E, 3 nodes, 3 nodes) elastic element Hessians at u, before assembly (the kernel K is made of)
        self.element_hessians = jax.jit(lambda u, material: element_hessians(
            u, *lame(material.young_modulus, material.poisson_ratio)))
        self.projected_tangent_values = jax.jit(projected_tangent_values)
        self.mass_values = jax.jit(mass_values)
        self.element_jacobians = jax.jit(element_jacobians)  # det F at every quadrature point, (E Q,)
        self.deformation_gradients = jax.jit(deformation_gradients)  # (E, Q, 3, 3)
        self.marker_positions = jax.jit(marker_positions)
        self.full_displacement = jax.jit(full_displacement)
        self._free_np = free_np
        # every device array the functions above close over (for captured_bytes)
        self._captured = [X_full, free, tet_dofs_j, tri_dofs_j, grads, wdet, owner, gains, node_vol, tet_scatter,
                          hess_scatter, mass_blocks, mt, mw]
        if tets.shape[1] in _SOA_NODES:
            self._captured += [grads_T, wdet_T, tet_dofs_T]

    # ------------------------------------------------------------------ convenience (host side)
    def zero(self) -> jnp.ndarray:
        return jnp.zeros(self.n)

    def stiffness(self, u: Vector, material: Material, z: Pressures | None = None) -> sp.csr_matrix:
        """K = Hess Pi at u (material + pressure-load stiffness), scipy CSR, free DOFs."""
        z = jnp.zeros(self.m) if z is None else jnp.asarray(z, dtype=jnp.float64)
        return self.pattern.matrix(self.tangent_values(jnp.asarray(u), material, z))

    def mass_matrix(self, density) -> sp.csr_matrix:
        """Consistent (or lumped, row-sum) mass matrix, scipy CSR, free DOFs."""
        return self.pattern.matrix(self.mass_values(jnp.asarray(density, dtype=jnp.float64)))

    def H(self, u: Vector) -> np.ndarray:
        """Actuation matrix H = dV/dq (m x n); nodal actuator force = H.T @ z."""
        return np.asarray(self.actuation_matrix(jnp.asarray(u)))

    def deformed_points(self, u: Vector) -> np.ndarray:
        """(N, 3) deformed node positions."""
        return np.asarray(self.positions_flat(jnp.asarray(u))).reshape(-1, 3)

    def total_mass(self, density) -> float:
        """Mass in kg of the body at ``density`` (kg/m^3)."""
        return float(density * self.rest_volumes.sum())

    def summary(self) -> dict:
        return {
            "nodes": self.mesh.n_nodes,
            "tets": self.mesh.n_tets,
            "element": self.element.name,
            "free_dofs": self.n,
            "actuators": self.m,
            "markers": len(self.marker_names),
            "nnz": self.pattern.nnz,
        }
