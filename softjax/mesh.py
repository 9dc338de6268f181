"""Tetrahedral meshes: loading (any meshio format), validation, cavity surfaces, markers.

Everything is converted to metres on load. Validation fails loudly with the element
indices and locations of the problem; nothing is silently repaired.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import numpy as np

from .elements import P2, tet_rule
from .errors import MeshError

__all__ = [
    "MeshTet",
    "load_mesh",
    "signed_volumes",
    "oriented_cavity_surface",
    "enclosed_volume",
    "locate_points",
    "quadratic_mesh",
]

# local edges of a tet / triangle in VTK order (meshio's tetra10 / triangle6): edge node k sits on edge k
_TET_EDGES = np.array([[0, 1], [1, 2], [2, 0], [0, 3], [1, 3], [2, 3]])
_TRI_EDGES = np.array([[0, 1], [1, 2], [2, 0]])


@dataclasses.dataclass(frozen=True, eq=False)
class MeshTet:
    """Tetrahedral mesh with named groups, linear (4-node) or quadratic (10-node).

    points:    (N, 3) node coordinates in m; for a quadratic mesh the vertex nodes first, then the edge nodes
    tets:      (E, 4) vertex node indices, positively oriented (det[x1-x0, x2-x0, x3-x0] > 0)
    triangles: name -> (T, 3) vertex node indices of 2D physical groups (orientation as in the file)
    tet_groups: name -> indices into ``tets`` of 3D physical groups
    tets10:    (E, 10) quadratic connectivity in VTK order (vertices, then the nodes on edges (0,1), (1,2), (2,0),
               (0,3), (1,3), (2,3)), or None for a linear mesh. Build it from a linear mesh with
               :func:`quadratic_mesh` (straight edges) or read ``tetra10`` cells with :func:`load_mesh`.
    """

    points: np.ndarray
    tets: np.ndarray
    triangles: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    tet_groups: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    source: str = "<memory>"
    tets10: np.ndarray | None = None

    @property
    def order(self) -> int:
        """1 for 4-node, 2 for 10-node tetrahedra."""
        return 1 if self.tets10 is None else 2

    @property
    def element_nodes(self) -> np.ndarray:
        """(E, 4) or (E, 10) connectivity of the elements."""
        return self.tets if self.tets10 is None else self.tets10

    @functools.cached_property
    def _edge_table(self):
        n = np.int64(self.points.shape[0])
        a = self.tets[:, _TET_EDGES[:, 0]].ravel()
        b = self.tets[:, _TET_EDGES[:, 1]].ravel()
        keys = np.minimum(a, b).astype(np.int64) * n + np.maximum(a, b)
        keys, first = np.unique(keys, return_index=True)
        return keys, self.tets10[:, 4:].ravel()[first]

    def edge_nodes(self, a, b) -> np.ndarray:
        """Edge node of each vertex pair (a[i], b[i]) of a quadratic mesh (MeshError if a pair is no edge)."""
        keys, nodes = self._edge_table
        a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
        k = np.minimum(a, b) * np.int64(self.points.shape[0]) + np.maximum(a, b)
        pos = np.minimum(np.searchsorted(keys, k), len(keys) - 1)
        if np.any(keys[pos] != k):
            raise MeshError(f"{self.source}: a surface triangle has an edge that no tetrahedron has")
        return nodes[pos]

    def surface_nodes(self, tri: np.ndarray) -> np.ndarray:
        """(T, 3) vertex triangles -> their element nodes: themselves (linear) or (T, 6) with the edge nodes."""
        tri = np.asarray(tri, np.int64)
        if self.tets10 is None or len(tri) == 0:
            return tri if self.tets10 is None else np.zeros((0, 6), np.int64)
        mids = [self.edge_nodes(tri[:, i], tri[:, j]) for i, j in _TRI_EDGES]
        return np.column_stack([tri] + mids)

    @property
    def n_nodes(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_tets(self) -> int:
        return int(self.tets.shape[0])

    @property
    def volumes(self) -> np.ndarray:
        return signed_volumes(self.points, self.tets)

    @property
    def groups(self) -> list[str]:
        return sorted(set(self.triangles) | set(self.tet_groups))

    def group_nodes(self, name: str) -> np.ndarray:
        """Sorted unique node indices of a named group (triangles or tets)."""
        if name in self.triangles:
            return np.unique(self.surface_nodes(self.triangles[name]))
        if name in self.tet_groups:
            return np.unique(self.element_nodes[self.tet_groups[name]])
        raise MeshError(
            f"{self.source}: group {name!r} not found; available groups: {', '.join(self.groups) or 'none'}"
        )

    def boundary_faces(self) -> np.ndarray:
        """(F, 3) faces belonging to exactly one tet, oriented with outward normals."""
        faces, owner_count, _, oriented = _face_table(self.tets)
        return oriented[owner_count == 1]

    def validate(self, *, volume_rtol: float = 1e-10) -> None:
        _validate(self, volume_rtol)


def signed_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volume of each tet: det[x1-x0, x2-x0, x3-x0] / 6."""
    x = points[tets]
    d = x[:, 1:] - x[:, :1]
    return np.linalg.det(d) / 6.0


# local faces of a tet, ordered so the right-hand normal points out of the tet (for positive volume)
_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


def _face_table(tets: np.ndarray):
    """Unique faces of the tet mesh: (faces sorted, count, first owner tet, outward oriented copy)."""
    all_faces = tets[:, _TET_FACES].reshape(-1, 3)  # (4E, 3), outward oriented
    key = np.sort(all_faces, axis=1)
    uniq, first, inverse, counts = np.unique(key, axis=0, return_index=True, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    owner = first // 4
    return uniq, counts, owner, all_faces[first]


def _fmt_points(points: np.ndarray, limit: int = 3) -> str:
    pts = [f"({p[0]:.4g}, {p[1]:.4g}, {p[2]:.4g}) m" for p in points[:limit]]
    more = f" and {len(points) - limit} more" if len(points) > limit else ""
    return ", ".join(pts) + more


def _validate(mesh: MeshTet, volume_rtol: float) -> None:
    src = mesh.source
    pts, tets = mesh.points, mesh.tets
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 4:
        raise MeshError(f"{src}: expected (N>=4, 3) points, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        bad = np.where(~np.all(np.isfinite(pts), axis=1))[0]
        raise MeshError(f"{src}: {len(bad)} nodes have non-finite coordinates (first: node {bad[0]})")
    if tets.ndim != 2 or tets.shape[1] != 4 or tets.shape[0] == 0:
        raise MeshError(f"{src}: no linear tetrahedra found (got cells of shape {tets.shape})")
    if tets.min() < 0 or tets.max() >= pts.shape[0]:
        raise MeshError(f"{src}: tet node indices out of range [0, {pts.shape[0]})")
    # repeated nodes inside one tet
    s = np.sort(tets, axis=1)
    rep = np.where(np.any(s[:, 1:] == s[:, :-1], axis=1))[0]
    if len(rep):
        raise MeshError(f"{src}: {len(rep)} tets repeat a node (first: tet {rep[0]} = {tets[rep[0]].tolist()})")
    vol = signed_volumes(pts, tets)
    scale = np.mean(np.abs(vol))
    tol = volume_rtol * scale
    inverted = np.where(vol < -tol)[0]
    degenerate = np.where(np.abs(vol) <= tol)[0]
    if len(degenerate):
        c = pts[tets[degenerate]].mean(axis=1)
        raise MeshError(
            f"{src}: {len(degenerate)} degenerate tets (|volume| <= {tol:.3g} m^3), first indices "
            f"{degenerate[:5].tolist()} at {_fmt_points(c)}"
        )
    if len(inverted):
        c = pts[tets[inverted]].mean(axis=1)
        raise MeshError(
            f"{src}: {len(inverted)} inverted tets (negative volume), first indices {inverted[:5].tolist()} "
            f"at {_fmt_points(c)}; fix the node ordering in the mesh file"
        )
    # duplicated tets
    _, cnt = np.unique(s, axis=0, return_counts=True)
    if np.any(cnt > 1):
        raise MeshError(f"{src}: {int(np.sum(cnt > 1))} duplicated tetrahedra (same four nodes)")
    # non-manifold faces (shared by more than two tets)
    faces, counts, owner, _ = _face_table(tets)
    nm = np.where(counts > 2)[0]
    if len(nm):
        raise MeshError(
            f"{src}: {len(nm)} non-manifold faces shared by more than two tets, first at "
            f"{_fmt_points(pts[faces[nm]].mean(axis=1))}"
        )
    if mesh.tets10 is not None:
        _validate_quadratic(mesh)
    # isolated nodes
    used = np.zeros(pts.shape[0], bool)
    used[mesh.element_nodes.ravel()] = True
    iso = np.where(~used)[0]
    if len(iso):
        raise MeshError(
            f"{src}: {len(iso)} isolated nodes belong to no tetrahedron (first: node {iso[0]} at "
            f"{_fmt_points(pts[iso])}); remove them from the mesh"
        )
    # triangle groups: duplicated faces
    for name, tri in mesh.triangles.items():
        key = np.sort(tri, axis=1)
        _, c = np.unique(key, axis=0, return_counts=True)
        if np.any(c > 1):
            raise MeshError(f"{src}: group {name!r} has {int(np.sum(c > 1))} duplicated triangles")


def _validate_quadratic(mesh: MeshTet) -> None:
    """10-node tets: connectivity consistent with the vertex tets, one node per edge, det J > 0 at quadrature points."""
    src, pts, t10 = mesh.source, mesh.points, mesh.tets10
    if t10.ndim != 2 or t10.shape != (mesh.tets.shape[0], 10) or np.any(t10[:, :4] != mesh.tets):
        raise MeshError(f"{src}: 10-node connectivity {t10.shape} does not match the {mesh.tets.shape[0]} vertex tets")
    if t10.min() < 0 or t10.max() >= pts.shape[0]:
        raise MeshError(f"{src}: 10-node tet indices out of range [0, {pts.shape[0]})")
    if np.intersect1d(np.unique(t10[:, :4]), np.unique(t10[:, 4:])).size:
        raise MeshError(f"{src}: some nodes are both a tet vertex and an edge node")
    n = np.int64(pts.shape[0])
    a, b = mesh.tets[:, _TET_EDGES[:, 0]].ravel(), mesh.tets[:, _TET_EDGES[:, 1]].ravel()
    pair = np.unique(np.column_stack([np.minimum(a, b) * n + np.maximum(a, b), t10[:, 4:].ravel()]), axis=0)
    if len(np.unique(pair[:, 0])) != len(pair) or len(np.unique(pair[:, 1])) != len(pair):
        raise MeshError(f"{src}: the 10-node tets are not conforming: an edge has two different edge nodes, "
                        "or one edge node sits on two edges")
    for degree in sorted({P2.energy_degree, P2.mass_degree}):
        lam, _ = tet_rule(degree)
        dN = P2.shape_grad(lam)
        det = np.linalg.det(np.einsum("eai,qaj->eqij", pts[t10], dN))
        bad = np.where(~(det.min(axis=1) > 0))[0]
        if len(bad):
            c = pts[mesh.tets[bad]].mean(axis=1)
            raise MeshError(
                f"{src}: {len(bad)} curved 10-node tets have a non-positive Jacobian at a quadrature point (degree "
                f"{degree} rule), first indices {bad[:5].tolist()} at {_fmt_points(c)}; the edge nodes are too far "
                "off the edge midpoints"
            )


def quadratic_mesh(mesh: MeshTet) -> MeshTet:
    """The 10-node (P2) mesh of a linear mesh with straight edges: a node at each edge midpoint.

    Node order: the vertex nodes as in ``mesh`` (unchanged indices), then one node per unique edge, in the order
    of the sorted vertex pairs. Groups are unchanged (triangles keep their vertices; their edge nodes follow).
    """
    if mesh.tets10 is not None:
        return mesh
    n = np.int64(mesh.n_nodes)
    a, b = mesh.tets[:, _TET_EDGES[:, 0]], mesh.tets[:, _TET_EDGES[:, 1]]
    keys = np.minimum(a, b).astype(np.int64) * n + np.maximum(a, b)
    ukeys, inv = np.unique(keys.ravel(), return_inverse=True)
    lo, hi = ukeys // n, ukeys % n
    points = np.vstack([mesh.points, 0.5 * (mesh.points[lo] + mesh.points[hi])])
    tets10 = np.hstack([mesh.tets, n + inv.reshape(-1, 6)])
    return MeshTet(points, mesh.tets, dict(mesh.triangles), dict(mesh.tet_groups), mesh.source, tets10)


def _read_meshio(path: Path):
    try:
        import meshio
    except ImportError as exc:  # pragma: no cover - meshio is a dependency
        raise MeshError("meshio is required to read meshes") from exc
    if not path.is_file():
        raise MeshError(f"mesh file not found: {path}")
    # .msh is ambiguous to meshio (ansys, gmsh): it tries ansys first and prints the failure to stdout
    fmt = "gmsh" if path.suffix.lower() == ".msh" else None
    try:
        return meshio.read(path, file_format=fmt)
    except Exception as exc:  # meshio raises many kinds
        raise MeshError(f"{path}: meshio could not read the file ({type(exc).__name__}: {exc})") from None


def load_mesh(path: str | Path, units: str = "m", *, validate: bool = True) -> MeshTet:
    """Load a tetrahedral mesh with named groups from any meshio format and convert to metres.

    Groups come from ``cell_sets`` (gmsh physical names, VTU/XDMF cell sets). ``tetra10`` cells (with
    ``triangle6`` or ``triangle`` groups) give a quadratic mesh: nodes renumbered to the vertex nodes first (in
    file order), then the edge nodes (in file order). A file must hold one kind of tetrahedron.
    """
    path = Path(path)
    scale = {"m": 1.0, "mm": 1e-3}.get(units)
    if scale is None:
        raise MeshError(f"unknown mesh units {units!r}; use 'm' or 'mm'")
    m = _read_meshio(path)
    points = np.asarray(m.points, dtype=np.float64)
    if points.shape[1] == 2:
        raise MeshError(f"{path}: 2D points; a 3D tetrahedral mesh is required")
    points = points[:, :3] * scale

    kinds = {b.type for b in m.cells if b.type.startswith("tetra")}
    if kinds - {"tetra", "tetra10"}:
        raise MeshError(f"{path}: {', '.join(sorted(kinds - {'tetra', 'tetra10'}))} cells found; only 4-node "
                        "(tetra) and 10-node (tetra10) tetrahedra are supported")
    if len(kinds) > 1:
        raise MeshError(f"{path}: the file mixes 4-node and 10-node tetrahedra; use one kind")
    tet_type = kinds.pop() if kinds else "tetra"
    tri_types = ("triangle", "triangle6")
    tet_blocks, tet_offsets, off = [], {}, 0
    for bi, block in enumerate(m.cells):
        if block.type == tet_type:
            tet_offsets[bi] = off
            tet_blocks.append(np.asarray(block.data, dtype=np.int64))
            off += len(block.data)
    if not tet_blocks:
        types = sorted({b.type for b in m.cells})
        raise MeshError(f"{path}: no tetrahedra in the file (cell types: {', '.join(types) or 'none'})")
    tets = np.concatenate(tet_blocks)

    triangles: dict[str, list] = {}
    tet_groups: dict[str, list] = {}
    for name, per_block in (m.cell_sets or {}).items():
        if name.startswith("gmsh:"):
            continue
        for bi, idx in enumerate(per_block):
            if idx is None or len(idx) == 0:
                continue
            block = m.cells[bi]
            idx = np.asarray(idx, dtype=np.int64)
            if block.type in tri_types:
                triangles.setdefault(name, []).append(np.asarray(block.data, dtype=np.int64)[idx][:, :3])
            elif block.type == tet_type:
                tet_groups.setdefault(name, []).append(idx + tet_offsets[bi])
    # gmsh files: physical tags in cell_data + names in field_data (meshio does not always build cell_sets)
    phys = (m.cell_data or {}).get("gmsh:physical")
    if phys is not None and m.field_data:
        for name, (tag, dim) in ((k, tuple(np.asarray(v).ravel()[:2])) for k, v in m.field_data.items()):
            if name in triangles or name in tet_groups:
                continue
            for bi, block in enumerate(m.cells):
                sel = np.where(np.asarray(phys[bi]) == tag)[0]
                if not len(sel):
                    continue
                if block.type in tri_types and dim == 2:
                    triangles.setdefault(name, []).append(np.asarray(block.data, dtype=np.int64)[sel][:, :3])
                elif block.type == tet_type and dim == 3:
                    tet_groups.setdefault(name, []).append(sel + tet_offsets[bi])
    triangles = {k: np.concatenate(v) for k, v in triangles.items()}
    tet_groups = {k: np.concatenate(v) for k, v in tet_groups.items()}

    tets10 = None
    if tet_type == "tetra10":  # renumber: vertex nodes first (file order), then edge nodes (file order)
        corner = np.zeros(len(points), bool)
        corner[tets[:, :4].ravel()] = True
        used = np.zeros(len(points), bool)
        used[tets.ravel()] = True
        order = np.concatenate([np.where(corner)[0], np.where(used & ~corner)[0], np.where(~used)[0]])
        new = np.empty(len(points), np.int64)
        new[order] = np.arange(len(points))
        points, tets10 = points[order], new[tets]
        tets = tets10[:, :4].copy()
        triangles = {k: new[v] for k, v in triangles.items()}
    mesh = MeshTet(points=points, tets=tets, triangles=triangles, tet_groups=tet_groups, source=str(path),
                   tets10=tets10)
    if validate:
        mesh.validate()
    return mesh


def oriented_cavity_surface(mesh: MeshTet, name: str) -> np.ndarray:
    """Triangles of a cavity group, re-oriented so normals point out of the cavity (into the material).

    The orientation in the file is never trusted: each triangle must be a boundary face of
    exactly one tet; its normal is set to point into that tet (out of the void), so that the
    enclosed volume computed by :func:`enclosed_volume` is positive. Checks that the
    surface is closed (watertight) and manifold, and that it encloses a void, not material.
    """
    src = mesh.source
    if name not in mesh.triangles:
        avail = ", ".join(sorted(mesh.triangles)) or "none"
        raise MeshError(f"{src}: cavity surface group {name!r} not found (triangle groups: {avail})")
    tri = mesh.triangles[name]
    if len(tri) < 4:
        raise MeshError(f"{src}: cavity {name!r} has only {len(tri)} triangles; not a closed surface")
    key = np.sort(tri, axis=1)
    if len(np.unique(key, axis=0)) != len(key):
        raise MeshError(f"{src}: cavity {name!r} has duplicated triangles")
    # watertight + manifold: every edge used by exactly two triangles
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    uedges, ecount = np.unique(edges, axis=0, return_counts=True)
    open_e = uedges[ecount == 1]
    if len(open_e):
        mid = mesh.points[open_e].mean(axis=1)
        raise MeshError(
            f"{src}: cavity {name!r} is not closed: {len(open_e)} boundary edges (first near {_fmt_points(mid)})"
        )
    if np.any(ecount > 2):
        mid = mesh.points[uedges[ecount > 2]].mean(axis=1)
        raise MeshError(f"{src}: cavity {name!r} is non-manifold: edges shared by >2 triangles near {_fmt_points(mid)}")
    # orientation from the owning tet: boundary faces of the tet mesh, outward from the material
    faces, counts, owner, oriented = _face_table(mesh.tets)
    bkey = faces[counts == 1]
    border = oriented[counts == 1]
    # match cavity triangles to boundary faces
    lookup = {tuple(f): i for i, f in enumerate(map(tuple, bkey))}
    out = np.empty_like(tri)
    for i, k in enumerate(map(tuple, key)):
        j = lookup.get(k)
        if j is None:
            raise MeshError(
                f"{src}: triangle {i} of cavity {name!r} at {_fmt_points(mesh.points[tri[i]].mean(axis=0)[None])} "
                "is not a boundary face of the tet mesh (a cavity wall must bound a void)"
            )
        # outward from material == into the cavity; reverse so the normal points out of the cavity
        out[i] = border[j][::-1]
    vol = enclosed_volume(mesh.points, out)
    if vol <= 0:
        raise MeshError(
            f"{src}: surface {name!r} encloses material, not a void (volume {vol:.3g} m^3); "
            "is it the outer boundary?"
        )
    return out


def enclosed_volume(points: np.ndarray, triangles: np.ndarray) -> float:
    """Volume enclosed by a closed triangle surface whose normals point out of the enclosed region."""
    x = points[triangles]
    return float(np.einsum("ij,ij->i", x[:, 0], np.cross(x[:, 1], x[:, 2])).sum() / 6.0)


def locate_points(mesh: MeshTet, positions: np.ndarray, names=None, *, tol: float | None = None):
    """Containing tet and barycentric weights of each point (for marker interpolation).

    Points on the curved outer surface may lie slightly outside the faceted mesh: they are
    projected (clamped barycentrics) if within ``tol`` (default 1e-3 of the mesh size), else
    an error names the marker and its distance.
    """
    positions = np.atleast_2d(np.asarray(positions, dtype=np.float64))
    names = names if names is not None else [f"point {i}" for i in range(len(positions))]
    x = mesh.points[mesh.tets]  # (E,4,3)
    T = np.transpose(x[:, 1:] - x[:, :1], (0, 2, 1))  # (E,3,3) columns = edges
    Tinv = np.linalg.inv(T)
    diag = float(np.linalg.norm(mesh.points.max(0) - mesh.points.min(0)))
    tol = 1e-3 * diag if tol is None else tol
    tet_index = np.empty(len(positions), np.int64)
    weights = np.empty((len(positions), 4))
    for k, p in enumerate(positions):
        lam = np.einsum("eij,ej->ei", Tinv, p[None, :] - x[:, 0])
        bary = np.concatenate([1 - lam.sum(1, keepdims=True), lam], axis=1)
        e = int(np.argmax(bary.min(axis=1)))
        b = bary[e]
        if b.min() < -1e-9:
            bc = np.clip(b, 0, None)
            bc /= bc.sum()
            dist = float(np.linalg.norm(bc @ x[e] - p))
            if dist > tol:
                raise MeshError(
                    f"{mesh.source}: marker {names[k]!r} at ({p[0]:.4g}, {p[1]:.4g}, {p[2]:.4g}) m lies outside "
                    f"the mesh (about {dist * 1e3:.3g} mm from the nearest element; tolerance {tol * 1e3:.3g} mm). "
                    "Marker positions are in metres, model frame."
                )
            b = bc
        tet_index[k] = e
        weights[k] = b
    return tet_index, weights
