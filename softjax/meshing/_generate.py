"""``generate_arm_mesh``: mesh the arm with gmsh, write the MSH file and summarize the mesh (counts, quality, cavity
volumes, markers, hash)."""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np

from ._geometry import ARM, ArmGeometry, faceted_cavity_volume, marker_positions
from ._gmsh import build_model
from ._presets import PRESETS
from ._quality import tet_quality, unoriented_enclosed_volume

__all__ = ["generate_arm_mesh"]


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _preset_settings(preset: str, size: float | None, overrides: dict | None) -> dict:
    """The settings of the (known) ``preset`` with ``overrides`` and the ``size`` override applied."""
    settings = dict(PRESETS[preset])
    settings.update(overrides or {})
    if size is not None:
        if settings.get("faceted"):
            settings["size_max"] = float(size)
        else:
            settings["size_wall"] = float(size)
            settings["size_core"] = max(settings["size_core"], float(size))
    return settings


def _mesh_summary(gmsh, info: dict, geometry: ArmGeometry) -> dict:
    """Counts, quality, cavity and body volumes and marker-node distances of the in-memory mesh."""
    g = gmsh.model
    tags, coords, _ = g.mesh.getNodes()
    order = np.argsort(tags)
    tags, pts = tags[order], coords.reshape(-1, 3)[order]

    def idx(node_tags):
        return np.searchsorted(tags, node_tags)

    et, _, en = g.mesh.getElements(3, info["volume"])
    tets = [idx(n.reshape(-1, 4)) for ty, n in zip(et, en) if ty == 4]
    tets = np.concatenate(tets)
    used = np.unique(tets)
    cav_vols = []
    n_tri = 0
    for n, surfs in info["cavities"].items():
        tris = []
        for s in surfs:
            st, _, sn = g.mesh.getElements(2, s)
            tris += [idx(x.reshape(-1, 3)) for ty, x in zip(st, sn) if ty == 2]
        tris = np.concatenate(tris)
        n_tri += len(tris)
        cav_vols.append(unoriented_enclosed_volume(pts, tris))
    st, _, sn = g.mesh.getElements(2, info["top"])
    n_tri += sum(len(x) // 3 for ty, x in zip(st, sn) if ty == 2)
    quality = tet_quality(pts, tets)
    if quality["volume_min"] <= 0.0:
        raise RuntimeError(f"mesh has degenerate/inverted tets: {quality}")
    p0, p1, p2, p3 = (pts[tets[:, i]] for i in range(4))
    body_volume = float(np.einsum("ij,ij->i", p1 - p0, np.cross(p2 - p0, p3 - p0)).sum() / 6.0)
    markers = {}
    for name, xyz in marker_positions(geometry).items():
        d = np.linalg.norm(pts[used] - np.asarray(xyz), axis=1)
        markers[name] = {"position": xyz, "node_distance": float(d.min())}
    return {"n_nodes": int(len(used)), "n_tets": int(len(tets)), "n_triangles": int(n_tri), "quality": quality,
            "cavity_volumes": cav_vols, "body_volume": body_volume, "markers": markers}


def generate_arm_mesh(
    path,
    *,
    preset: str = "coarse",
    size: float | None = None,
    geometry: ArmGeometry = ARM,
    verbose: bool = False,
    overrides: dict | None = None,
) -> dict:
    """Mesh the arm with gmsh and write ``path`` (MSH 4.1 ASCII, metres).

    Physical groups: ``base`` (top face z = 0, triangles), ``cavity_1`` ..
    ``cavity_12`` (closed cavity surfaces, triangles), ``body`` (tets). The
    four marker points are mesh nodes. ``size`` (m) overrides the preset's
    element size on the outer surface (``size_wall``, or ``size_max`` for the
    faceted presets, see :data:`PRESETS`); ``overrides`` updates the preset's
    settings dict (for experiments). The output is deterministic (single-threaded,
    fixed seed): rerunning with the same arguments and gmsh version gives a
    byte-identical file.

    Returns a summary dict: ``n_nodes``, ``n_tets``, ``n_triangles``,
    ``quality`` (see :func:`tet_quality`), ``cavity_volumes`` (m^3, list in
    cavity order, from the cavity triangles), ``cavity_volume_exact`` (CAD
    value of the curved design), ``cavity_volume_faceted`` (exact value of
    the faceted design, ``None`` for curved presets), ``body_volume``, ``markers``, ``sha256``, ``seconds``,
    ``gmsh_version``, ``settings``.
    """
    import gmsh

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    geometry.validate()
    settings = _preset_settings(preset, size, overrides)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    owns = not gmsh.isInitialized()
    if owns:
        gmsh.initialize([], readConfigFiles=False, run=False, interruptible=False)
    model_name = "softjax_arm"
    try:
        gmsh.model.add(model_name)
        info = build_model(gmsh, geometry, settings, verbose)
        gmsh.model.mesh.generate(3)
        gmsh.write(str(path))
        summary = _mesh_summary(gmsh, info, geometry)
        version = gmsh.__version__
    finally:
        gmsh.model.remove()
        if owns:
            gmsh.finalize()
    return {
        "path": str(path),
        "preset": preset,
        "settings": settings,
        "n_nodes": summary["n_nodes"],
        "n_tets": summary["n_tets"],
        "n_triangles": summary["n_triangles"],
        "quality": summary["quality"],
        "cavity_volumes": summary["cavity_volumes"],
        "cavity_volume_exact": geometry.cavity_volume,
        "cavity_volume_faceted": (faceted_cavity_volume(
            geometry, n_sides=settings["n_sides"], rib_outer_chords=settings["rib_outer_chords"],
            channel_sides=settings["channel_sides"]) if settings.get("faceted") else None),
        "body_volume": summary["body_volume"],
        "markers": summary["markers"],
        "sha256": _sha256(path),
        "seconds": time.perf_counter() - t0,
        "gmsh_version": version,
    }
