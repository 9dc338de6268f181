"""Mesh checks (numpy only): tetrahedron quality, closedness of triangle surfaces and the volume they enclose."""

from __future__ import annotations

import numpy as np

__all__ = ["tet_quality", "surface_edge_counts", "is_closed_surface", "unoriented_enclosed_volume"]


def tet_quality(points, tets) -> dict:
    """Quality of linear tetrahedra.

    Returns ``radius_ratio_min/mean`` (3 r_in / r_circ, 1 for the regular
    tetrahedron, 0 for a degenerate one), ``dihedral_min_deg/max_deg`` and
    ``volume_min`` (signed: negative means an inverted element) plus
    ``n_tets`` and ``n_radius_ratio_below_0.1``.
    """
    p = np.asarray(points, dtype=float)
    t = np.asarray(tets, dtype=np.int64)
    x0, x1, x2, x3 = (p[t[:, i]] for i in range(4))
    a, b, c = x1 - x0, x2 - x0, x3 - x0
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    vol = det / 6.0
    # circumradius
    num = (np.einsum("ij,ij->i", a, a)[:, None] * np.cross(b, c)
           + np.einsum("ij,ij->i", b, b)[:, None] * np.cross(c, a)
           + np.einsum("ij,ij->i", c, c)[:, None] * np.cross(a, b))
    with np.errstate(divide="ignore", invalid="ignore"):
        r_circ = np.linalg.norm(num, axis=1) / (2.0 * np.abs(det))
    # face normals (opposite vertex i) and areas
    faces = ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1))
    xs = (x0, x1, x2, x3)
    normals = []
    area = np.zeros(len(t))
    for f in faces:
        n = np.cross(xs[f[1]] - xs[f[0]], xs[f[2]] - xs[f[0]])
        nn = np.linalg.norm(n, axis=1)
        area += 0.5 * nn
        with np.errstate(divide="ignore", invalid="ignore"):
            normals.append(n / nn[:, None])
    with np.errstate(divide="ignore", invalid="ignore"):
        r_in = 3.0 * np.abs(vol) / area
        rr = np.nan_to_num(3.0 * r_in / r_circ, nan=0.0, posinf=0.0)
    # dihedral angle along the edge shared by faces i and j: pi - angle(n_i, n_j)
    # (normals are consistently outward for positive, inward for negative volume)
    dih = []
    for i in range(4):
        for j in range(i + 1, 4):
            cosang = np.clip(np.einsum("ij,ij->i", normals[i], normals[j]), -1.0, 1.0)
            dih.append(180.0 - np.degrees(np.arccos(cosang)))
    dih = np.nan_to_num(np.stack(dih, axis=1), nan=0.0)
    return {
        "n_tets": int(len(t)),
        "radius_ratio_min": float(rr.min()),
        "radius_ratio_mean": float(rr.mean()),
        "n_radius_ratio_below_0.1": int((rr < 0.1).sum()),
        "dihedral_min_deg": float(dih.min()),
        "dihedral_max_deg": float(dih.max()),
        "volume_min": float(vol.min()),
    }


def surface_edge_counts(tris) -> np.ndarray:
    """How many triangles share each distinct (undirected) edge."""
    t = np.asarray(tris, dtype=np.int64)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    e.sort(axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return counts


def is_closed_surface(tris) -> bool:
    """True when every triangle edge is shared by exactly two triangles."""
    return bool(np.all(surface_edge_counts(tris) == 2))


def _orient_consistently(tris) -> np.ndarray:
    """Flip triangles so that neighbours traverse shared edges oppositely."""
    t = np.array(tris, dtype=np.int64)
    n = len(t)
    edge_map: dict[tuple[int, int], list[int]] = {}
    for i, (a, b, c) in enumerate(t.tolist()):
        for u, v in ((a, b), (b, c), (c, a)):
            edge_map.setdefault((min(u, v), max(u, v)), []).append(i)
    done = np.zeros(n, dtype=bool)
    for seed in range(n):
        if done[seed]:
            continue
        done[seed] = True
        stack = [seed]
        while stack:
            i = stack.pop()
            tri = t[i].tolist()
            directed = {(tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])}
            for u, v in directed:
                for nb in edge_map[(min(u, v), max(u, v))]:
                    if nb == i or done[nb]:
                        continue
                    a, b, c = t[nb].tolist()
                    if (u, v) in {(a, b), (b, c), (c, a)}:  # same direction: flip
                        t[nb, [1, 2]] = t[nb, [2, 1]]
                    done[nb] = True
                    stack.append(nb)
    return t


def unoriented_enclosed_volume(points, tris) -> float:
    """Volume enclosed by a closed triangle surface of unknown orientation (divergence theorem, abs).

    Triangle orientations need not be consistent on input; they are made
    consistent per connected component first. (:func:`softjax.mesh.enclosed_volume`
    is the signed volume of a surface whose normals already point out of the enclosed region.)
    """
    p = np.asarray(points, dtype=float)
    t = _orient_consistently(tris)
    x0, x1, x2 = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
    return float(abs(np.einsum("ij,ij->i", x0, np.cross(x1, x2)).sum() / 6.0))
