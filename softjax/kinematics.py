"""Measures of a deformed state: cross-section rotations (segment bend angles), principal stretches, cavity
volume change, tip displacement. Used by the calibration (scripts/calibrate_arm.py) and the report."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["section_rotations", "max_principal_stretch", "cavity_volume_change", "state_summary"]

#: z (m) of the shipped arm's segment boundaries: base | segment 1 | segment 2 | segment 3 (meshes/README.md)
ARM_SEGMENT_PLANES = (-0.01, -0.12, -0.23, -0.34)


def section_rotations(model, u, planes=ARM_SEGMENT_PLANES, *, slab: float = 2e-3, r_min: float = 0.010) -> list:
    """Rotation angle (deg) between the cross-sections at consecutive ``planes`` (z, m), one per segment: the
    best rigid rotation (Kabsch, scipy's ``Rotation.align_vectors``) of the nodes within ``slab`` of each plane and
    farther than ``r_min`` from the axis (at least the 12 nearest such nodes), relative to the section above."""
    from scipy.spatial.transform import Rotation

    X = np.asarray(model.mesh.points)
    x = np.asarray(model.deformed_points(u))
    r = np.hypot(X[:, 0], X[:, 1])
    rots = []
    for zp in planes:
        dz = np.where(r > r_min, np.abs(X[:, 2] - zp), np.inf)
        sel = dz < slab
        if sel.sum() < 12:  # coarse mesh: the 12 outer nodes nearest to the plane
            sel = np.zeros(len(X), bool)
            sel[np.argsort(dz)[:12]] = True
        a = X[sel] - X[sel].mean(0)
        b = x[sel] - x[sel].mean(0)
        rots.append(Rotation.align_vectors(b, a)[0])
    return [float(np.degrees((rots[k].inv() * rots[k + 1]).magnitude())) for k in range(len(rots) - 1)]


def max_principal_stretch(model, u) -> float:
    """Largest principal stretch sqrt(eig(F^T F)) over all elements and quadrature points."""
    F = np.asarray(model.deformation_gradients(jnp.asarray(u))).reshape(-1, 3, 3)
    return float(np.sqrt(np.linalg.eigvalsh(np.swapaxes(F, 1, 2) @ F).max()))


def cavity_volume_change(model, u) -> np.ndarray:
    """V_c(u) / V_c(rest) - 1 per cavity."""
    v0 = np.asarray(model.cavity_volumes(np.zeros(model.n)))
    return np.asarray(model.cavity_volumes(u)) / v0 - 1.0


def state_summary(model, u, u_ref, *, marker: str = "tip", planes=ARM_SEGMENT_PLANES) -> dict:
    """Marker displacement from ``u_ref`` (m), segment bends (deg), cavity volume changes, max stretch, min J."""
    i = model.marker_names.index(marker) if marker in model.marker_names else len(model.marker_names) - 1
    d = np.asarray(model.marker_positions(u))[i] - np.asarray(model.marker_positions(u_ref))[i]
    dv = cavity_volume_change(model, u)
    return {"tip_displacement_m": d.tolist(), "tip_distance_m": float(np.linalg.norm(d)),
            "segment_bend_deg": section_rotations(model, u, planes),
            "cavity_volume_change": {n: float(x) for n, x in zip(model.cavity_names, dv)},
            "max_volume_change": float(dv.max()) if len(dv) else 0.0,
            "max_principal_stretch": max_principal_stretch(model, u),
            "min_J": float(np.min(np.asarray(model.element_jacobians(u))))}
